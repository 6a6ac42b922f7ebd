#![no_main]
//! Fuzz target `scripted`: `agdo_core::readers::targets::scripted`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| agdo_core::readers::targets::scripted(data));
