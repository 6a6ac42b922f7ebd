#![no_main]
//! Fuzz target `frame_rgb`: `agdo_core::inputs::targets::frame_rgb`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| agdo_core::inputs::targets::frame_rgb(data));
