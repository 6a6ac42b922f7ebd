#![no_main]
//! Fuzz target `settings`: `agdo_robots::readers::targets::settings`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| agdo_robots::readers::targets::settings(data));
