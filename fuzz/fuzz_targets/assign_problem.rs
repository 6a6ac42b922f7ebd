#![no_main]
//! Fuzz target `assign_problem`: `agdo_core::inputs::targets::assign_problem`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| agdo_core::inputs::targets::assign_problem(data));
