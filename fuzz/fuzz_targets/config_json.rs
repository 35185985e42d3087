#![no_main]
//! `config_json`: see tests/src/fuzz.rs.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| fastslow_tests::fuzz::config_json(data));
