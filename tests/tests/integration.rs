//! delayrl's integration tests: one binary, one module per area.

mod delay;
mod reconcile;
mod env_check;
mod parity;
