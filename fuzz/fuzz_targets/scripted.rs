#![no_main]
//! Fuzz target `scripted`: `agdo_core::inputs::targets::scripted`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| agdo_core::inputs::targets::scripted(data));
