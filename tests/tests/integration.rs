//! delayrl's integration tests: one binary, one module per area.

mod env_check;
mod parity;
