#![no_main]
//! Fuzz target `calibration`: `agdo_core::readers::targets::calibration`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| agdo_core::readers::targets::calibration(data));
