//! The delayrl learner.
//!
//! - [`reconcile`]: time reconciliation of actor records into true-state steps (pure).
//! - [`replay`]: ring storage of reconciled steps; augmented inputs rebuilt at sampling (pure).
//! - [`agent`]: every method row as a configuration of one actor-critic trainer (SAC,
//!   TD3, DDPG) on tch around the actor crate's policy network; batched twin critics, a
//!   CPU fast path. [`method`], [`nets`], [`params`] are `delayrl-nn`'s (shared with the
//!   actors): the method rows, the networks, parameters in flat buffers with fused Adam
//!   and bf16 compute copies.
//! - [`hardware`]: the `device`, `precision` and `torch_threads` keys and their `auto`.
//! - [`trainer`]: the training core both drivers share (agent, reconciler, replay, run log,
//!   evaluation, checkpoints; the rate limiter and the policy-lag filter).
//! - [`config`], [`train`]: the training run (config file + `--set` overrides, run directory,
//!   metrics, checkpoints) and the one-process driver, with [`tensorboard`] event files and
//!   the [`plot`] of the curve.
//! - [`serve`], [`launch`]: the learner as a service (transports feeding the trainer,
//!   policy publication, `Act` sessions, status, `/metrics`) and the local launcher of
//!   actor processes; [`snapshot`]: the agent's policy as a `delayrl.v1` snapshot.
//! - [`cli`]: the `delayrl-learner` tool (its `actor` subcommand is the actor crate's).

pub mod agent;
pub mod cli;
pub mod client;
pub mod config;
pub mod export;
pub mod hardware;
pub mod launch;
pub mod plot;
pub mod provenance;
pub mod reconcile;
pub mod replay;
pub mod report;
pub mod serve;
pub mod snapshot;
pub mod sweep;
pub mod tensorboard;
pub mod train;
pub mod trainer;

// The networks live in delayrl-nn (shared with the actors); the learner's paths to them.
pub(crate) use delayrl_nn::{blas, kernels};
pub use delayrl_nn::{method, nets, params};

/// What the linked libtorch offers: the version tch was built for, whether CUDA is
/// usable, and the number of intra-op threads.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TorchInfo {
    /// `cuda` when at least one CUDA device is usable, `cpu` otherwise.
    pub device: &'static str,
    /// libtorch's intra-op thread count.
    pub threads: i32,
}

/// Probes the linked libtorch.
pub fn torch_info() -> TorchInfo {
    let device = if tch::Cuda::is_available() {
        "cuda"
    } else {
        "cpu"
    };
    TorchInfo {
        device,
        threads: tch::get_num_threads(),
    }
}

#[cfg(test)]
mod tests {
    use tch::{Kind, Tensor};

    #[test]
    fn libtorch_links_and_computes() {
        let a = Tensor::from_slice(&[1.0f64, 2.0, 3.0]);
        let b = Tensor::from_slice(&[4.0f64, 5.0, 6.0]);
        let dot = a.dot(&b).to_kind(Kind::Double).double_value(&[]);
        assert_eq!(dot, 32.0);
        assert!(super::torch_info().threads >= 1);
    }
}
