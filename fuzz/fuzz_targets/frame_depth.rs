#![no_main]
//! Fuzz target `frame_depth`: `agdo_core::inputs::targets::frame_depth`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| agdo_core::inputs::targets::frame_depth(data));
