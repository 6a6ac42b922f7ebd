#![no_main]
//! Fuzz target `intrinsics`: `agdo_core::inputs::targets::intrinsics`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| agdo_core::inputs::targets::intrinsics(data));
