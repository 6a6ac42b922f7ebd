#![no_main]
//! Fuzz target `dataset`: `agdo_core::inputs::targets::dataset`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| agdo_core::inputs::targets::dataset(data));
