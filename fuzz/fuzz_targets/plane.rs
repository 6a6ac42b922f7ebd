#![no_main]
//! Fuzz target `plane`: `agdo_robots::readers::targets::plane`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| agdo_robots::readers::targets::plane(data));
