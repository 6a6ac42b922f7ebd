#![no_main]
//! Fuzz target `camera_frame`: `agdo_robots::readers::targets::camera_frame`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| agdo_robots::readers::targets::camera_frame(data));
