//! The training configuration: a TOML file (every key optional, unknown keys
//! rejected) plus `--set KEY=VALUE` overrides, validated once. Five tables, each
//! defined beside the code it configures and derived into component configs here
//! (`TrainConfig::agent`, `TrainConfig::replay_config`, `TrainConfig::resolved`):
//!
//! ```toml
//! [env]                        # the environment spec (delayrl_common::spec::EnvSpec)
//! id = "HalfCheetah-v4"
//! delay = { kind = "fixed", max = 0 }
//! action_delay = 0
//! obs_noise = 0.0
//! noisy_action = 0.0
//! sticky_action = 0.0
//! start = "repeat-first"
//!
//! [agent]                      # crate::agent::AgentSettings
//! method = "augmented-mlp"     # vanilla | reconciled-critic | augmented-mlp | augmented-rnn |
//!                              # augmented-transformer | prediction | prediction-detached |
//!                              # encoding | encoding-detached | symmetric | rnn-baseline | delay-aware
//! algo = "sac"                 # sac | td3 | ddpg
//! hidden = [256, 256]
//! activation = "relu"         # relu | tanh (the paper's official code: tanh)
//! batch_size = 256
//! # history = T + T_a          # H, actions in the augmented input
//! # window = max(H, 1)         # W, steps the sequence methods read (e.g. 64 with batch_size = 32)
//! gamma = 0.99
//! tau = 0.005
//! actor_lr = 0.001
//! critic_lr = 0.001
//! alpha_lr = 0.0003
//! init_alpha = 1.0
//! aux_weight = 0.1             # prediction / encoding loss weight
//! exploration_noise = 0.1      # TD3 / DDPG
//! target_noise = 0.2           # TD3
//! noise_clip = 0.5             # TD3
//! policy_delay = 2             # TD3
//! device = "auto"              # auto | cpu | cuda | cuda:N  (auto: cuda:0 if usable, else cpu)
//! precision = "auto"           # auto | f32 | bf16  (auto: bf16 on CUDA and on CPUs with AMX or
//!                              # AVX-512 BF16, f32 elsewhere); bf16 = mixed precision, f32 masters
//!
//! [replay]                     # crate::replay::ReplaySettings
//! capacity = 1000000
//!
//! [run]                        # crate::train::RunSettings
//! seed = 0                     # every random stream derives from it (delayrl_common::seed)
//! total_steps = 1000000        # env steps, all envs together
//! warmup_steps = 10000         # uniform random actions first
//! update_ratio = 1.0           # gradient updates per inserted env step
//! eval_every = 5000
//! eval_episodes = 10           # deterministic episodes, same delay
//! # checkpoint_every = N       # env steps; default: with every evaluation
//! learner_threads = "auto"     # or a number: the update's threads on the CPU fast path
//!                              # (auto: every core), libtorch's on the autograd path (auto:
//!                              # the cores less one per local actor process); 1 on a GPU.
//!                              # Old name: torch_threads.
//! num_envs = 1                 # M: envs per actor (per actor process in distributed runs)
//! in_process = false           # a one-process run (`train --in-process` sets it)
//!
//! [distributed]                # crate::serve::DistributedSettings
//! actors = 0                   # actor processes the launcher starts; 0: one per core
//! actor_batch = 32             # records per batch an actor sends
//! publish_every = 100          # gradient updates between policy snapshots
//! max_policy_lag = 50          # versions; older records are dropped (counted)
//! rate_slack = 256             # updates the trainer may owe before actors must wait
//! max_act_sessions = 64        # Act streams served at once (more: RESOURCE_EXHAUSTED)
//! actor_timeout_s = 60         # an actor silent this long: its open episodes are freed
//! max_connections = 256        # gRPC connections at once (more: closed, counted)
//! call_timeout_s = 30          # a gRPC call's deadline until its answer starts
//! actor_in_flight = 8          # batches a gRPC actor may have unacknowledged
//! ```

use std::path::Path;

use delayrl_common::spec::EnvSpec;
use serde::{Deserialize, Serialize};

use crate::agent::{AgentConfig, AgentSettings};
use crate::hardware::{DeviceChoice, HardwareError, PrecisionChoice, ThreadsChoice};
use crate::params::Precision;
use crate::replay::{ReplayConfig, ReplaySettings};
use crate::serve::DistributedSettings;
use crate::train::RunSettings;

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
    /// The method, algorithm, networks, optimisers and hardware.
    pub agent: AgentSettings,
    /// The replay buffer.
    pub replay: ReplaySettings,
    /// How long, how often, seeded how.
    pub run: RunSettings,
    /// Actor processes and the service's rules.
    pub distributed: DistributedSettings,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            env: EnvSpec::plain("HalfCheetah-v4").expect("invariant: a registered id"),
            agent: AgentSettings::default(),
            replay: ReplaySettings::default(),
            run: RunSettings::default(),
            distributed: DistributedSettings::default(),
        }
    }
}

/// Keys that may be set although their default is "absent".
const OPTIONAL_KEYS: [&str; 4] = [
    "agent.history",
    "agent.window",
    "run.checkpoint_every",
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

/// Every leaf of `table` (a value that is not a table) with its dotted key, in order.
pub(crate) fn leaves<'a>(
    prefix: &str,
    table: &'a toml::Table,
    out: &mut Vec<(String, &'a toml::Value)>,
) {
    for (k, v) in table {
        let key = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match v {
            toml::Value::Table(t) => leaves(&key, t, out),
            v => out.push((key, v)),
        }
    }
}

/// Levenshtein distance (for "did you mean").
fn distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut prev = row[0];
        row[0] = i + 1;
        for (j, cb) in b.iter().enumerate() {
            let cur = row[j + 1];
            row[j + 1] = (prev + usize::from(ca != *cb)).min(row[j] + 1).min(cur + 1);
            prev = cur;
        }
    }
    row[b.len()]
}

/// The known key nearest to an unknown one: the same last part in another table (a
/// key of the old flat layout: `method` → `agent.method`), else the closest spelling.
fn nearest<'a>(key: &str, known: &'a [String]) -> Option<&'a str> {
    let last = key.rsplit('.').next().unwrap_or(key);
    known
        .iter()
        .find(|k| k.rsplit('.').next() == Some(last))
        .or_else(|| {
            known
                .iter()
                .map(|k| (distance(key, k), k))
                .filter(|(d, k)| *d <= 3.max(k.len() / 4))
                .min_by_key(|(d, _)| *d)
                .map(|(_, k)| k)
        })
        .map(String::as_str)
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
        let mut cfg = cfg;
        if let Some(old) = cfg.run.torch_threads.take() {
            tracing::info!(
                "run.torch_threads is the old name of run.learner_threads: read as learner_threads = {}",
                toml::Value::try_from(old).map_or_else(|_| "?".into(), |v| v.to_string())
            );
            cfg.run.learner_threads = old;
        }
        cfg.validate()?;
        Ok(cfg)
    }

    /// Every key that can be set, dotted, sorted.
    pub fn known_keys(&self) -> Vec<String> {
        let base = toml::Table::try_from(self).expect("invariant: the config serialises");
        let mut known = Vec::new();
        let mut leaf = Vec::new();
        leaves("", &base, &mut leaf);
        known.extend(leaf.into_iter().map(|(k, _)| k));
        known.extend(OPTIONAL_KEYS.iter().map(|k| k.to_string()));
        known.sort();
        known.dedup();
        known
    }

    /// Applies `KEY=VALUE` overrides (dotted keys, e.g. `env.delay.max=4`,
    /// `agent.method=vanilla`); an error names the first override that makes the
    /// config invalid, and an unknown key the nearest known one.
    pub fn with_overrides(self, overrides: &[String]) -> Result<Self, ConfigError> {
        let known = self.known_keys();
        let mut table = toml::Table::try_from(&self)
            .map_err(|e| err("config", format!("cannot serialise: {e}")))?;
        let mut cfg = self;
        for item in overrides {
            let (key, value) = item
                .split_once('=')
                .ok_or_else(|| err(item, "expected KEY=VALUE"))?;
            // The old name of the key, set as the new one.
            let key = match key.trim() {
                "run.torch_threads" => "run.learner_threads",
                k => k,
            };
            if !known.iter().any(|k| k == key) {
                return Err(err(
                    key,
                    match nearest(key, &known) {
                        Some(k) => format!("unknown key; did you mean {k}?"),
                        None => format!("unknown key (known: {})", known.join(", ")),
                    },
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
        let (a, r, d) = (&self.agent, &self.run, &self.distributed);
        if r.total_steps == 0 {
            return Err(err("run.total_steps", "must be > 0"));
        }
        if r.eval_every == 0 {
            return Err(err("run.eval_every", "must be > 0"));
        }
        if r.eval_episodes == 0 {
            return Err(err("run.eval_episodes", "must be > 0"));
        }
        if r.num_envs == 0 {
            return Err(err("run.num_envs", "must be > 0"));
        }
        if !(r.update_ratio.is_finite() && r.update_ratio >= 0.0) {
            return Err(err(
                "run.update_ratio",
                format!("must be ≥ 0, got {}", r.update_ratio),
            ));
        }
        if r.checkpoint_every == Some(0) {
            return Err(err("run.checkpoint_every", "must be > 0"));
        }
        if a.batch_size == 0 {
            return Err(err("agent.batch_size", "must be > 0"));
        }
        if self.replay.capacity < 2 {
            return Err(err("replay.capacity", "must be ≥ 2"));
        }
        if a.hidden.is_empty() || a.hidden.iter().any(|h| *h <= 0) {
            return Err(err(
                "agent.hidden",
                "must be a non-empty list of positive sizes",
            ));
        }
        if !(a.gamma > 0.0 && a.gamma <= 1.0) {
            return Err(err(
                "agent.gamma",
                format!("must be in (0, 1], got {}", a.gamma),
            ));
        }
        if !(a.tau > 0.0 && a.tau <= 1.0) {
            return Err(err(
                "agent.tau",
                format!("must be in (0, 1], got {}", a.tau),
            ));
        }
        positive("agent.actor_lr", a.actor_lr)?;
        positive("agent.critic_lr", a.critic_lr)?;
        positive("agent.alpha_lr", a.alpha_lr)?;
        positive("agent.init_alpha", a.init_alpha)?;
        for (key, v) in [
            ("agent.aux_weight", a.aux_weight),
            ("agent.exploration_noise", a.exploration_noise),
            ("agent.target_noise", a.target_noise),
            ("agent.noise_clip", a.noise_clip),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(err(key, format!("must be ≥ 0, got {v}")));
            }
        }
        if a.policy_delay == 0 {
            return Err(err("agent.policy_delay", "must be > 0"));
        }
        if a.history.is_some_and(|h| h > 1000) {
            return Err(err("agent.history", "must be ≤ 1000"));
        }
        if a.window.is_some_and(|w| w == 0 || w > 1000) {
            return Err(err("agent.window", "must be between 1 and 1000"));
        }
        if d.actor_batch == 0 || d.actor_batch > 65_536 {
            return Err(err(
                "distributed.actor_batch",
                "must be between 1 and 65536",
            ));
        }
        if d.max_act_sessions == 0 {
            return Err(err("distributed.max_act_sessions", "must be > 0"));
        }
        if d.actor_timeout_s == 0 {
            return Err(err("distributed.actor_timeout_s", "must be > 0"));
        }
        if d.max_connections == 0 {
            return Err(err("distributed.max_connections", "must be > 0"));
        }
        if d.call_timeout_s == 0 {
            return Err(err("distributed.call_timeout_s", "must be > 0"));
        }
        if d.actor_in_flight == 0 || d.actor_in_flight > 1024 {
            return Err(err(
                "distributed.actor_in_flight",
                "must be between 1 and 1024",
            ));
        }
        if d.publish_every == 0 {
            return Err(err("distributed.publish_every", "must be > 0"));
        }
        if d.actors > 1024 {
            return Err(err("distributed.actors", "must be ≤ 1024"));
        }
        Ok(())
    }

    /// `H`: the configured history, or `T + T_a`.
    pub fn history_len(&self) -> usize {
        self.agent
            .history
            .map_or(self.env.delay.max + self.env.action_delay, |h| h) as usize
    }

    /// `W`: the window of the sequence methods (configured, or `max(H, 1)`), 0 for
    /// the others.
    pub fn window_len(&self) -> usize {
        if self.agent.method.sequence_model().is_some() {
            self.agent
                .window
                .map_or(self.history_len().max(1), |w| w as usize)
        } else {
            0
        }
    }

    /// The same config with `device`, `precision` and `learner_threads` made concrete for
    /// this machine (`local_actors`: actor processes sharing the host with the
    /// learner); an error when a CUDA device is asked for and missing.
    pub fn resolved(&self, local_actors: usize) -> Result<Self, HardwareError> {
        let device = self.agent.device.resolve()?;
        let mut out = self.clone();
        out.agent.device = DeviceChoice::of(device);
        out.agent.precision = PrecisionChoice::of(self.agent.precision.resolve(device));
        out.run.learner_threads = ThreadsChoice::Fixed(self.run.learner_threads.resolve(
            device,
            local_actors,
            self.fast_path(device),
        ));
        Ok(out)
    }

    /// Whether the agent would train on the CPU fast path on `device`.
    fn fast_path(&self, device: tch::Device) -> bool {
        device == tch::Device::Cpu
            && self.agent.method.sequence_model().is_none()
            && crate::blas::Blas::get().is_some()
    }

    /// The learner's threads (`auto` resolved for a learner alone on its host).
    pub fn learner_threads(&self) -> i32 {
        let device = self.agent.device.resolve().unwrap_or(tch::Device::Cpu);
        self.run
            .learner_threads
            .resolve(device, 0, self.fast_path(device))
    }

    /// libtorch's intra-op threads: 1 on the CPU fast path (its own threads split the
    /// update; MKL's products run one thread each), else the learner's threads.
    pub fn torch_threads(&self) -> i32 {
        let device = self.agent.device.resolve().unwrap_or(tch::Device::Cpu);
        if self.fast_path(device) {
            1
        } else {
            self.learner_threads()
        }
    }

    /// The agent as it is built, on `device` in `precision`.
    pub fn agent(&self, device: tch::Device, precision: Precision) -> AgentConfig {
        let a = &self.agent;
        AgentConfig {
            method: a.method,
            algo: a.algo,
            hidden: a.hidden.clone(),
            activation: a.activation,
            start: self.env.start,
            gamma: a.gamma,
            tau: a.tau,
            actor_lr: a.actor_lr,
            critic_lr: a.critic_lr,
            alpha_lr: a.alpha_lr,
            init_alpha: a.init_alpha,
            aux_weight: a.aux_weight,
            exploration_noise: a.exploration_noise,
            target_noise: a.target_noise,
            noise_clip: a.noise_clip,
            policy_delay: a.policy_delay,
            max_delay: self.env.delay.max,
            device,
            precision,
            threads: self.learner_threads().max(1) as usize,
        }
    }

    /// The replay buffer a run fills (capacity: at most the run's steps).
    pub fn replay_config(&self, obs_dim: usize, action_dim: usize) -> ReplayConfig {
        ReplayConfig {
            capacity: self.replay.capacity.min(self.run.total_steps + 1024) as usize,
            obs_dim,
            action_dim,
            history: self.history_len(),
            action_delay: self.env.action_delay as usize,
            window: self.window_len(),
            start: self.env.start,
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
    use crate::method::{Algo, Method};
    use delayrl_common::delay::DelayKind;

    fn set(items: &[&str]) -> Result<TrainConfig, ConfigError> {
        TrainConfig::default()
            .with_overrides(&items.iter().map(|s| s.to_string()).collect::<Vec<_>>())
    }

    #[test]
    fn the_old_name_of_learner_threads_still_loads_and_sets_it() {
        use crate::hardware::ThreadsChoice;
        let old = TrainConfig::from_toml("[run]\ntorch_threads = 1\n").expect("old key");
        assert_eq!(old.run.learner_threads, ThreadsChoice::Fixed(1));
        let text = old.to_toml();
        assert!(text.contains("learner_threads = 1"), "{text}");
        assert!(!text.contains("torch_threads"), "never written: {text}");
        assert_eq!(TrainConfig::from_toml(&text).expect("again"), old);
        let set = set(&["run.torch_threads=3"]).expect("old key by --set");
        assert_eq!(set.run.learner_threads, ThreadsChoice::Fixed(3));
        let later = set_then(&set, &["run.learner_threads=2"]);
        assert_eq!(later.run.learner_threads, ThreadsChoice::Fixed(2));
        assert_eq!(
            TrainConfig::default().run.learner_threads,
            ThreadsChoice::Auto
        );
        let e = TrainConfig::from_toml("[run]\nlearner_threads = 0\n").expect_err("0");
        assert!(e.to_string().contains("learner_threads"), "{e}");
        // Every run of the committed grids loads: those that say `torch_threads = 1`
        // (every run before the key's rename) as `learner_threads = 1`, later ones with
        // their own `learner_threads`. (The older folders of docs/results predate the
        // nested layout.)
        let results = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/results");
        let mut loaded = 0;
        for group in ["table1", "relu-control", "budget1m"] {
            for run in std::fs::read_dir(results.join(group))
                .into_iter()
                .flatten()
                .flatten()
            {
                let path = run.path().join("config.toml");
                if let Ok(text) = std::fs::read_to_string(&path) {
                    let cfg = TrainConfig::from_toml(&text)
                        .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                    let written = text
                        .lines()
                        .find_map(|l| {
                            l.strip_prefix("torch_threads = ")
                                .or_else(|| l.strip_prefix("learner_threads = "))
                        })
                        .and_then(|v| v.trim().parse::<i32>().ok())
                        .unwrap_or_else(|| panic!("{}: no thread count", path.display()));
                    assert_eq!(
                        cfg.run.learner_threads,
                        ThreadsChoice::Fixed(written),
                        "{}",
                        path.display()
                    );
                    loaded += 1;
                }
            }
        }
        assert!(loaded >= 168, "{loaded} committed configs");
    }

    fn set_then(cfg: &TrainConfig, items: &[&str]) -> TrainConfig {
        cfg.clone()
            .with_overrides(&items.iter().map(|s| s.to_string()).collect::<Vec<_>>())
            .expect("overrides")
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
            "agent.method=delay-aware",
            "agent.algo=td3",
            "run.seed=7",
            "run.total_steps=5000",
            "run.warmup_steps=100",
            "run.eval_every=1000",
            "run.eval_episodes=3",
            "agent.history=6",
            "agent.window=8",
        ])
        .expect("valid overrides");
        assert_eq!(cfg.env.id, "Hopper-v4");
        assert_eq!(
            (cfg.env.delay.kind, cfg.env.delay.max),
            (DelayKind::Unfixed, 4)
        );
        assert_eq!(
            (cfg.agent.method, cfg.agent.algo, cfg.run.seed),
            (Method::DelayAware, Algo::Td3, 7)
        );
        assert_eq!(cfg.history_len(), 6);
        assert_eq!(cfg.window_len(), 0, "delay-aware reads no window");
        assert_eq!(
            set(&["agent.method=augmented-rnn", "agent.window=64"])
                .expect("ok")
                .window_len(),
            64
        );
        assert_eq!(
            set(&["agent.method=augmented-rnn", "env.delay.max=3"])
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
        let e = set(&["run.seed=abc"]).expect_err("bad type");
        assert!(e.key.contains("run.seed=abc"), "{e}");
        let e = set(&["env.delay.max=-2"]).expect_err("negative delay");
        assert!(e.to_string().contains("delay.max"), "{e}");
        let e = set(&["agent.method=magic"]).expect_err("unknown method");
        assert!(e.to_string().contains("agent.method=magic"), "{e}");
        let e = set(&["agent.gamma=1.5"]).expect_err("gamma");
        assert_eq!(e.key, "--set agent.gamma=1.5");
        let e =
            TrainConfig::from_toml("[run]\ntotal_steps = 10\nbogus = 1").expect_err("unknown key");
        assert!(e.to_string().contains("unknown field `bogus`"), "{e}");
        let e = TrainConfig::from_toml("total_steps = 10").expect_err("a flat key");
        assert!(e.to_string().contains("unknown field `total_steps`"), "{e}");
        let e = set(&["noequals"]).expect_err("syntax");
        assert!(e.reason.contains("KEY=VALUE"));
        for key in [
            "distributed.actor_timeout_s",
            "distributed.max_connections",
            "distributed.call_timeout_s",
        ] {
            let e = set(&[&format!("{key}=0")]).expect_err("zero");
            assert!(e.to_string().contains(key), "{e}");
        }
        let cfg = set(&[
            "distributed.max_connections=8",
            "distributed.call_timeout_s=5",
        ])
        .expect("the limits are keys");
        assert_eq!(
            (
                cfg.distributed.max_connections,
                cfg.distributed.call_timeout_s
            ),
            (8, 5)
        );
    }

    #[test]
    fn an_unknown_key_names_the_nearest_known_one() {
        // A key of the old flat layout: the same name in its table.
        let e = set(&["method=vanilla"]).expect_err("flat");
        assert!(e.reason.contains("did you mean agent.method?"), "{e}");
        let e = set(&["max_policy_lag=3"]).expect_err("flat");
        assert!(
            e.reason
                .contains("did you mean distributed.max_policy_lag?"),
            "{e}"
        );
        // A misspelling.
        let e = set(&["agent.methd=vanilla"]).expect_err("typo");
        assert!(e.reason.contains("did you mean agent.method?"), "{e}");
        let e = set(&["run.total_step=3"]).expect_err("typo");
        assert!(e.reason.contains("did you mean run.total_steps?"), "{e}");
        // Nothing near: the known keys are listed.
        let e = set(&["zzzzzzzzzzzzzzzzzzzz=1"]).expect_err("far");
        assert!(
            e.reason.contains("known: ") && e.reason.contains("agent.method"),
            "{e}"
        );
    }

    #[test]
    fn the_config_has_five_tables_and_derives_its_components() {
        let cfg = set(&[
            "replay.capacity=5000",
            "run.total_steps=2000",
            "agent.batch_size=64",
            "distributed.actor_batch=16",
            "run.in_process=true",
        ])
        .expect("valid");
        let text = cfg.to_toml();
        for table in ["[env]", "[agent]", "[replay]", "[run]", "[distributed]"] {
            assert!(text.contains(table), "{table} in\n{text}");
        }
        assert!(cfg.run.in_process);
        // The replay holds at most the run's steps (+ slack).
        assert_eq!(cfg.replay_config(17, 6).capacity, 3024);
        assert_eq!(
            set(&["replay.capacity=100"])
                .expect("ok")
                .replay_config(3, 1)
                .capacity,
            100
        );
        let a = cfg.agent(tch::Device::Cpu, Precision::F32);
        assert_eq!(
            (a.method, a.max_delay),
            (cfg.agent.method, cfg.env.delay.max)
        );
        let keys = cfg.known_keys();
        assert!(
            keys.iter().all(|k| k.contains('.')),
            "every key lives in a table: {keys:?}"
        );
    }
}
