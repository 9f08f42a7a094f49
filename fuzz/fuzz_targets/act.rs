//! Fuzz target: see `delayrl_tests::fuzz::act`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| delayrl_tests::fuzz::act(data));
