#![no_main]
//! Fuzz target `strategy`: `agdo_core::inputs::targets::strategy`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| agdo_core::inputs::targets::strategy(data));
