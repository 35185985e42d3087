#![no_main]
//! `prefill_input`: see tests/src/fuzz.rs.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| fastslow_tests::fuzz::prefill_input(data));
