//! delayrl's integration tests: one binary, one module per area.

mod delay;
mod env_check;
mod fuzz_corpus;
mod k8s;
mod parity;
mod reconcile;
mod training;
