//! The training configuration: a TOML file (every key optional, unknown keys
//! rejected) plus `--set KEY=VALUE` overrides, validated once.
//!
//! Keys and defaults (the paper's official code where it has one):
//!
//! ```toml
//! method = "augmented-mlp"   # vanilla | reconciled-critic | augmented-mlp | augmented-rnn |
//!                            # augmented-transformer | prediction | prediction-detached |
//!                            # encoding | encoding-detached | symmetric | rnn-baseline | delay-aware
//! algo = "sac"               # sac | td3 | ddpg
//! seed = 0
//! total_steps = 1000000      # env steps, all envs together
//! warmup_steps = 10000       # uniform random actions first
//! eval_every = 5000
//! eval_episodes = 10         # deterministic episodes, same delay
//! # history = T + T_a        # H, actions in the augmented input
//! # window = max(H, 1)       # W, steps the sequence methods read (e.g. 64 with batch_size = 32)
//! update_ratio = 1.0         # gradient updates per inserted env step
//! batch_size = 256
//! replay_capacity = 1000000
//! hidden = [256, 256]
//! gamma = 0.99
//! tau = 0.005
//! actor_lr = 0.001
//! critic_lr = 0.001
//! alpha_lr = 0.0003
//! init_alpha = 1.0
//! aux_weight = 0.1           # prediction / encoding loss weight
//! exploration_noise = 0.1    # TD3 / DDPG
//! target_noise = 0.2         # TD3
//! noise_clip = 0.5           # TD3
//! policy_delay = 2           # TD3
//! device = "auto"           # auto | cpu | cuda | cuda:N  (auto: cuda:0 if usable, else cpu)
//! precision = "auto"         # auto | f32 | bf16  (auto: bf16 on CUDA and on CPUs with AMX or
//!                            # AVX-512 BF16, f32 elsewhere); bf16 = mixed precision, f32 masters
//! torch_threads = "auto"     # or a number; auto: 1 on the CPU fast path and on GPUs, else the
//!                            # cores less one per local actor process
//! # checkpoint_every = eval_every
//! num_envs = 1               # M: envs per actor (per actor process in distributed runs)
//! # Distributed runs (`delayrl-learner train` with actor processes, `serve`):
//! actors = 0                 # actor processes the launcher starts; 0: one per core
//! actor_batch = 32           # records per batch an actor sends
//! publish_every = 100        # gradient updates between policy snapshots
//! max_policy_lag = 50        # versions; older records are dropped (counted)
//! rate_slack = 256           # updates the trainer may owe before actors must wait
//!
//! [env]                      # the environment spec (see delayrl_common::spec)
//! id = "HalfCheetah-v4"
//! delay = { kind = "fixed", max = 0 }
//! action_delay = 0
//! obs_noise = 0.0
//! noisy_action = 0.0
//! sticky_action = 0.0
//! start = "repeat-first"
//! ```

use std::path::Path;

use delayrl_common::spec::EnvSpec;
use serde::{Deserialize, Serialize};

use crate::agent::AgentConfig;
use crate::hardware::{DeviceChoice, HardwareError, PrecisionChoice, ThreadsChoice};
use crate::method::{Algo, Method};
use crate::params::Precision;

/// A configuration error: the key and what is wrong with it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{key}: {reason}")]
pub struct ConfigError {
    /// The key (dotted), or the file.
    pub key: String,
    /// What is wrong.
    pub reason: String,
}

fn err(key: &str, reason: impl Into<String>) -> ConfigError {
    ConfigError {
        key: key.to_owned(),
        reason: reason.into(),
    }
}

/// Everything a training run needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// The environment spec.
    pub env: EnvSpec,
    /// The method row.
    pub method: Method,
    /// The algorithm.
    pub algo: Algo,
    /// Seed of everything (envs `seed + env_id`, networks, sampling).
    pub seed: u64,
    /// Env steps to train for, all envs together.
    pub total_steps: u64,
    /// Env steps of uniform random actions before learning starts.
    pub warmup_steps: u64,
    /// Env steps between evaluations.
    pub eval_every: u64,
    /// Deterministic episodes per evaluation.
    pub eval_episodes: u32,
    /// `H`; default `T + T_a`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub history: Option<u32>,
    /// `W`, steps of the `(õ_i, a_{i−1})` window of the sequence methods; default `max(H, 1)`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub window: Option<u32>,
    /// Envs stepped together.
    pub num_envs: u32,
    /// Gradient updates per inserted env step.
    pub update_ratio: f64,
    /// Batch size.
    pub batch_size: u32,
    /// Replay capacity in steps.
    pub replay_capacity: u64,
    /// Hidden layers.
    pub hidden: Vec<i64>,
    /// Discount.
    pub gamma: f64,
    /// Target smoothing.
    pub tau: f64,
    /// Actor learning rate.
    pub actor_lr: f64,
    /// Critic learning rate.
    pub critic_lr: f64,
    /// α learning rate.
    pub alpha_lr: f64,
    /// Initial α.
    pub init_alpha: f64,
    /// Prediction / encoding loss weight.
    pub aux_weight: f64,
    /// TD3 / DDPG exploration noise.
    pub exploration_noise: f64,
    /// TD3 target smoothing noise.
    pub target_noise: f64,
    /// TD3 smoothing noise clip.
    pub noise_clip: f64,
    /// TD3 policy delay.
    pub policy_delay: u64,
    /// Where the learner trains (networks, optimiser state, batches, losses).
    pub device: DeviceChoice,
    /// The matmuls' arithmetic.
    pub precision: PrecisionChoice,
    /// libtorch intra-op threads of the learner.
    pub torch_threads: ThreadsChoice,
    /// Env steps between checkpoints; default `eval_every`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub checkpoint_every: Option<u64>,
    /// Distributed runs: actor processes the launcher starts (0: one per core).
    pub actors: u32,
    /// Distributed runs: records an actor sends per batch.
    pub actor_batch: u32,
    /// Distributed runs: gradient updates between published policy snapshots.
    pub publish_every: u64,
    /// Distributed runs: records chosen by a policy more than this many versions older
    /// than the newest published are dropped (with the rest of their episode), counted.
    pub max_policy_lag: u64,
    /// Distributed runs: how many updates the trainer may owe (update ratio × inserted
    /// steps − updates done) before it stops taking records, so actors wait for it.
    pub rate_slack: u64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            env: EnvSpec::plain("HalfCheetah-v4").expect("invariant: a registered id"),
            method: Method::AugmentedMlp,
            algo: Algo::Sac,
            seed: 0,
            total_steps: 1_000_000,
            warmup_steps: 10_000,
            eval_every: 5_000,
            eval_episodes: 10,
            history: None,
            window: None,
            num_envs: 1,
            update_ratio: 1.0,
            batch_size: 256,
            replay_capacity: 1_000_000,
            hidden: vec![256, 256],
            gamma: 0.99,
            tau: 0.005,
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            alpha_lr: 3e-4,
            init_alpha: 1.0,
            aux_weight: 0.1,
            exploration_noise: 0.1,
            target_noise: 0.2,
            noise_clip: 0.5,
            policy_delay: 2,
            device: DeviceChoice::Auto,
            precision: PrecisionChoice::Auto,
            torch_threads: ThreadsChoice::Auto,
            checkpoint_every: None,
            actors: 0,
            actor_batch: 32,
            publish_every: 100,
            max_policy_lag: 50,
            rate_slack: 256,
        }
    }
}

/// Keys that may be set although their default is "absent".
const OPTIONAL_KEYS: [&str; 4] = [
    "history",
    "window",
    "checkpoint_every",
    "env.default_action",
];

/// Parses one `--set` value as TOML (number, bool, array, quoted string), or else as
/// a bare string.
fn parse_value(text: &str) -> toml::Value {
    let doc = format!("v = {text}");
    match toml::from_str::<toml::Table>(&doc) {
        Ok(mut t) => t
            .remove("v")
            .unwrap_or(toml::Value::String(text.to_owned())),
        Err(_) => toml::Value::String(text.to_owned()),
    }
}

fn leaf_keys(prefix: &str, table: &toml::Table, out: &mut Vec<String>) {
    for (k, v) in table {
        let key = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match v {
            toml::Value::Table(t) => leaf_keys(&key, t, out),
            _ => out.push(key),
        }
    }
}

impl TrainConfig {
    /// Reads a config file (TOML), then applies the `KEY=VALUE` overrides.
    pub fn load(file: Option<&Path>, overrides: &[String]) -> Result<Self, ConfigError> {
        let base = match file {
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .map_err(|e| err(&path.display().to_string(), format!("cannot read: {e}")))?;
                Self::from_toml(&text).map_err(|e| ConfigError {
                    key: format!("{}: {}", path.display(), e.key),
                    reason: e.reason,
                })?
            }
            None => Self::default(),
        };
        base.with_overrides(overrides)
    }

    /// Parses and validates a TOML config.
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let cfg: Self = toml::from_str(text).map_err(|e| {
            let message = e.message().trim().to_owned();
            // Spec errors come as "field: reason"; unknown keys name themselves.
            match message.split_once(": ") {
                Some((field, reason)) if !field.contains(' ') => {
                    err(&format!("env.{field}"), reason)
                }
                _ => err("config", message),
            }
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Applies `KEY=VALUE` overrides (dotted keys, e.g. `env.delay.max=4`); an error
    /// names the first override that makes the config invalid.
    pub fn with_overrides(self, overrides: &[String]) -> Result<Self, ConfigError> {
        let base = toml::Table::try_from(&self)
            .map_err(|e| err("config", format!("cannot serialise: {e}")))?;
        let mut known = Vec::new();
        leaf_keys("", &base, &mut known);
        known.extend(OPTIONAL_KEYS.iter().map(|k| k.to_string()));
        known.sort();
        let mut table = base;
        let mut cfg = self;
        for item in overrides {
            let (key, value) = item
                .split_once('=')
                .ok_or_else(|| err(item, "expected KEY=VALUE"))?;
            let key = key.trim();
            if !known.iter().any(|k| k == key) {
                return Err(err(
                    key,
                    format!("unknown key (known: {})", known.join(", ")),
                ));
            }
            let mut slot = &mut table;
            let parts: Vec<&str> = key.split('.').collect();
            for part in &parts[..parts.len() - 1] {
                slot = slot
                    .entry(part.to_string())
                    .or_insert_with(|| toml::Value::Table(toml::Table::new()))
                    .as_table_mut()
                    .ok_or_else(|| err(key, "is not a table"))?;
            }
            slot.insert(parts[parts.len() - 1].to_owned(), parse_value(value.trim()));
            let text = toml::to_string(&table).map_err(|e| err("config", e.to_string()))?;
            cfg =
                Self::from_toml(&text).map_err(|e| err(&format!("--set {item}"), e.to_string()))?;
        }
        Ok(cfg)
    }

    /// Checks every value once.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let positive = |key: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(err(key, format!("must be a finite number > 0, got {v}")))
            }
        };
        if self.total_steps == 0 {
            return Err(err("total_steps", "must be > 0"));
        }
        if self.eval_every == 0 {
            return Err(err("eval_every", "must be > 0"));
        }
        if self.eval_episodes == 0 {
            return Err(err("eval_episodes", "must be > 0"));
        }
        if self.num_envs == 0 {
            return Err(err("num_envs", "must be > 0"));
        }
        if self.batch_size == 0 {
            return Err(err("batch_size", "must be > 0"));
        }
        if self.replay_capacity < 2 {
            return Err(err("replay_capacity", "must be ≥ 2"));
        }
        if !(self.update_ratio.is_finite() && self.update_ratio >= 0.0) {
            return Err(err(
                "update_ratio",
                format!("must be ≥ 0, got {}", self.update_ratio),
            ));
        }
        if self.hidden.is_empty() || self.hidden.iter().any(|h| *h <= 0) {
            return Err(err("hidden", "must be a non-empty list of positive sizes"));
        }
        if !(self.gamma > 0.0 && self.gamma <= 1.0) {
            return Err(err(
                "gamma",
                format!("must be in (0, 1], got {}", self.gamma),
            ));
        }
        if !(self.tau > 0.0 && self.tau <= 1.0) {
            return Err(err("tau", format!("must be in (0, 1], got {}", self.tau)));
        }
        positive("actor_lr", self.actor_lr)?;
        positive("critic_lr", self.critic_lr)?;
        positive("alpha_lr", self.alpha_lr)?;
        positive("init_alpha", self.init_alpha)?;
        for (key, v) in [
            ("aux_weight", self.aux_weight),
            ("exploration_noise", self.exploration_noise),
            ("target_noise", self.target_noise),
            ("noise_clip", self.noise_clip),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(err(key, format!("must be ≥ 0, got {v}")));
            }
        }
        if self.policy_delay == 0 {
            return Err(err("policy_delay", "must be > 0"));
        }
        if self.actor_batch == 0 || self.actor_batch > 65_536 {
            return Err(err("actor_batch", "must be between 1 and 65536"));
        }
        if self.publish_every == 0 {
            return Err(err("publish_every", "must be > 0"));
        }
        if self.actors > 1024 {
            return Err(err("actors", "must be ≤ 1024"));
        }
        if self.checkpoint_every == Some(0) {
            return Err(err("checkpoint_every", "must be > 0"));
        }
        if self.history.is_some_and(|h| h > 1000) {
            return Err(err("history", "must be ≤ 1000"));
        }
        if self.window.is_some_and(|w| w == 0 || w > 1000) {
            return Err(err("window", "must be between 1 and 1000"));
        }
        Ok(())
    }

    /// `H`: the configured history, or `T + T_a`.
    pub fn history_len(&self) -> usize {
        self.history
            .map_or(self.env.delay.max + self.env.action_delay, |h| h) as usize
    }

    /// `W`: the window of the sequence methods (configured, or `max(H, 1)`), 0 for
    /// the others.
    pub fn window_len(&self) -> usize {
        if self.method.sequence_model().is_some() {
            self.window
                .map_or(self.history_len().max(1), |w| w as usize)
        } else {
            0
        }
    }

    /// The same config with `device`, `precision` and `torch_threads` made concrete for
    /// this machine (`local_actors`: actor processes sharing the host with the
    /// learner); an error when a CUDA device is asked for and missing.
    pub fn resolved(&self, local_actors: usize) -> Result<Self, HardwareError> {
        let device = self.device.resolve()?;
        Ok(Self {
            device: DeviceChoice::of(device),
            precision: PrecisionChoice::of(self.precision.resolve(device)),
            torch_threads: ThreadsChoice::Fixed(self.torch_threads.resolve(
                device,
                local_actors,
                self.fast_path(device),
            )),
            ..self.clone()
        })
    }

    /// Whether the agent would train on the CPU fast path on `device`.
    fn fast_path(&self, device: tch::Device) -> bool {
        device == tch::Device::Cpu
            && self.method.sequence_model().is_none()
            && crate::blas::Blas::get().is_some()
    }

    /// The learner's intra-op threads (`auto` resolved for a learner alone on its host).
    pub fn threads(&self) -> i32 {
        let device = self.device.resolve().unwrap_or(tch::Device::Cpu);
        self.torch_threads
            .resolve(device, 0, self.fast_path(device))
    }

    /// The agent's part, on `device` in `precision`.
    pub fn agent(&self, device: tch::Device, precision: Precision) -> AgentConfig {
        AgentConfig {
            method: self.method,
            algo: self.algo,
            hidden: self.hidden.clone(),
            gamma: self.gamma,
            tau: self.tau,
            actor_lr: self.actor_lr,
            critic_lr: self.critic_lr,
            alpha_lr: self.alpha_lr,
            init_alpha: self.init_alpha,
            aux_weight: self.aux_weight,
            exploration_noise: self.exploration_noise,
            target_noise: self.target_noise,
            noise_clip: self.noise_clip,
            policy_delay: self.policy_delay,
            max_delay: self.env.delay.max,
            device,
            precision,
        }
    }

    /// The resolved config as TOML (what a run directory records).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("invariant: the config serialises")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use delayrl_common::delay::DelayKind;

    fn set(items: &[&str]) -> Result<TrainConfig, ConfigError> {
        TrainConfig::default()
            .with_overrides(&items.iter().map(|s| s.to_string()).collect::<Vec<_>>())
    }

    #[test]
    fn the_documented_keys_can_be_set_without_a_file() {
        let cfg = set(&[
            "env.id=Hopper-v4",
            "env.delay.kind=unfixed",
            "env.delay.max=4",
            "env.action_delay=1",
            "env.start=zeros",
            "env.obs_noise=0.1",
            "env.noisy_action=0.2",
            "env.sticky_action=0.3",
            "method=delay-aware",
            "algo=td3",
            "seed=7",
            "total_steps=5000",
            "warmup_steps=100",
            "eval_every=1000",
            "eval_episodes=3",
            "history=6",
            "window=8",
        ])
        .expect("valid overrides");
        assert_eq!(cfg.env.id, "Hopper-v4");
        assert_eq!(
            (cfg.env.delay.kind, cfg.env.delay.max),
            (DelayKind::Unfixed, 4)
        );
        assert_eq!(
            (cfg.method, cfg.algo, cfg.seed),
            (Method::DelayAware, Algo::Td3, 7)
        );
        assert_eq!(cfg.history_len(), 6);
        assert_eq!(cfg.window_len(), 0, "delay-aware reads no window");
        assert_eq!(
            set(&["method=augmented-rnn", "window=64"])
                .expect("ok")
                .window_len(),
            64
        );
        assert_eq!(
            set(&["method=augmented-rnn", "env.delay.max=3"])
                .expect("ok")
                .window_len(),
            3
        );
        assert_eq!(
            set(&["env.delay.max=3", "env.action_delay=2"])
                .expect("ok")
                .history_len(),
            5
        );
        // The resolved config reads back to itself.
        assert_eq!(
            TrainConfig::from_toml(&cfg.to_toml()).expect("round trip"),
            cfg
        );
    }

    #[test]
    fn bad_config_names_the_key() {
        let e = set(&["seeds=1"]).expect_err("unknown key");
        assert_eq!(e.key, "seeds");
        let e = set(&["seed=abc"]).expect_err("bad type");
        assert!(e.key.contains("seed=abc"), "{e}");
        let e = set(&["env.delay.max=-2"]).expect_err("negative delay");
        assert!(e.to_string().contains("delay.max"), "{e}");
        let e = set(&["method=magic"]).expect_err("unknown method");
        assert!(e.to_string().contains("method=magic"), "{e}");
        let e = set(&["gamma=1.5"]).expect_err("gamma");
        assert_eq!(e.key, "--set gamma=1.5");
        let e = TrainConfig::from_toml("total_steps = 10\nbogus = 1").expect_err("unknown key");
        assert!(e.to_string().contains("unknown field `bogus`"), "{e}");
        let e = set(&["noequals"]).expect_err("syntax");
        assert!(e.reason.contains("KEY=VALUE"));
    }
}
