#![no_main]
//! Fuzz target `safetensors`: `agdo_core::inputs::targets::safetensors`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| agdo_core::inputs::targets::safetensors(data));
