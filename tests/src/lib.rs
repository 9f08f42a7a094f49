//! Helpers of delayrl's integration tests (the tests live in `tests/tests/`).
//!
//! [`oracle`] runs Gymnasium through `tests/gym_oracle.py` in the project's Python
//! environment, so tests can compare delayrl against the reference implementation.

pub mod oracle;
