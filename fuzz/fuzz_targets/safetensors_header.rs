#![no_main]
//! `safetensors_header`: see tests/src/fuzz.rs.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| fastslow_tests::fuzz::safetensors_header(data));
