//! Code shared by the delayrl actor and learner.
//!
//! - [`env`]: the [`env::Env`] trait in Gymnasium's shape, the `TimeLimit` wrapper,
//!   the task registry ([`env::make`]) and the MuJoCo `v4` tasks reimplemented on
//!   mujoco-rs with step-by-step parity to Gymnasium, plus an env checker.
//! - [`rollout`]: scripted rollouts as JSON lines (the `delayrl-env rollout` contract)
//!   and the action / initial-state file formats they read.
//! - [`cli`]: the `delayrl-env` tool (`list`, `rollout`, `bench`, `report`); [`process`]:
//!   what every delayrl binary does at its start (logging, signals, the bearer token).
//!
//! - [`delay`], [`spec`], [`vec_env`]: the delayed-observation MDP, the env spec, M envs.
//! - [`record`]: what an actor sends; [`wire`]: its conversion to and from `delayrl.v1`.
//! - [`seed`]: every random stream's seed, derived in one place.
//!
//! - [`transport`]: the actor/learner transport traits (by concept: addresses, the trait
//!   pair, ingest checks, the hub, the policy store) and their in-process, iceoryx2
//!   shared-memory (feature `shm`) and gRPC (feature `grpc`) implementations; both
//!   features are on by default.

pub mod cli;
pub mod delay;
pub mod env;
pub mod process;
pub mod record;
pub mod rollout;
pub mod seed;
pub mod spec;
pub mod transport;
pub mod vec_env;
pub mod wire;
