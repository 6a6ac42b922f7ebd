#![no_main]
//! Fuzz target `strategy`: `agdo_core::readers::targets::strategy`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| agdo_core::readers::targets::strategy(data));
