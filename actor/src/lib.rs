//! The delayrl actor.
//!
//! This crate will own the actor process: it runs M vectorised delayed
//! environments from `delayrl-common`, keeps each env's action history, runs
//! policy inference on the augmented input, tags every record with the
//! `policy_version` it acted under, streams the records to the learner over
//! shared memory or gRPC, and hot-swaps policy weights between steps.
//!
//! What an actor sends is only what a deployed agent could know: the actions it
//! issued and the packets that arrived. The true state never leaves it.
//!
//! Nothing runs here yet; the `delayrl-actor` binary arrives with the
//! distributed runtime.

pub use delayrl_common::env::{Env, make};
