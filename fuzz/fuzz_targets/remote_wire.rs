#![no_main]
//! Fuzz target `remote_wire`: `agdo_robots::readers::targets::remote_wire`.

libfuzzer_sys::fuzz_target!(|data: &[u8]| agdo_robots::readers::targets::remote_wire(data));
