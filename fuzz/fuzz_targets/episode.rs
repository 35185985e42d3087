#![no_main]
//! `episode`: see tests/src/fuzz.rs.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| fastslow_tests::fuzz::episode(data));
