#![no_main]
//! Fuzz target `safetensors`: `agdo_core::readers::targets::safetensors`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| agdo_core::readers::targets::safetensors(data));
