#![no_main]
//! Fuzz target `run_record`: `agdo_core::inputs::targets::run_record`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| agdo_core::inputs::targets::run_record(data));
