//! Fuzz target: see `delayrl_tests::fuzz::config`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| delayrl_tests::fuzz::config(data));
