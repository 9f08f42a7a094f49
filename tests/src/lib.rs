//! Helpers of delayrl's integration tests (the tests live in `tests/tests/`).
//!
//! [`fuzz`] holds the fuzz targets' bodies (`fuzz/`), so their corpus replays here.
//! [`oracle`] runs Gymnasium through `tests/gym_oracle.py` in the project's Python
//! environment, so tests can compare delayrl against the reference implementation.

pub mod fuzz;
pub mod oracle;
