#![no_main]
//! Fuzz target `calibration`: `agdo_core::inputs::targets::calibration`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| agdo_core::inputs::targets::calibration(data));
