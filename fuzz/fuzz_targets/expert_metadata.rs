#![no_main]
//! `expert_metadata`: see tests/src/fuzz.rs.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| fastslow_tests::fuzz::expert_metadata(data));
