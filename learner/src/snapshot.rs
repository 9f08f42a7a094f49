//! Policy snapshots: the learner's actor network as a `delayrl.v1.PolicySnapshot`
//! (tensors by name, f32 little-endian, with the input spec and the run's config), and
//! [`SnapshotPolicy`], the policy an actor process or an `Act` session rebuilds from
//! one and swaps newer weights into.

use std::collections::HashMap;

use delayrl_actor::run::{ActorSetup, SnapshotLoader};
use delayrl_actor::{Policy, PolicyInputs};
use delayrl_common::env::BoxSpace;
use delayrl_proto::v1;
use tch::Tensor;

use crate::agent::Agent;
use crate::config::TrainConfig;
use crate::hardware::{DeviceChoice, PrecisionChoice};
use crate::train::build_agent;

/// A snapshot that cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SnapshotError {
    /// A field is missing or wrong.
    #[error("policy snapshot: {0}")]
    Invalid(String),
    /// The embedded configuration does not parse.
    #[error("policy snapshot: input.config_toml: {0}")]
    Config(String),
}

/// What a snapshot is made of beyond the agent.
#[derive(Debug, Clone, Copy)]
pub struct SnapshotMeta<'a> {
    /// The run id.
    pub run_id: &'a str,
    /// The publication number.
    pub version: u64,
    /// Env steps inserted so far.
    pub env_steps: u64,
    /// Still warming up (actors act at random).
    pub warmup: bool,
    /// The env's action space.
    pub action_space: &'a BoxSpace,
    /// Observation width.
    pub obs_dim: usize,
}

/// The snapshot of `agent`'s policy.
pub fn snapshot(agent: &Agent, cfg: &TrainConfig, meta: SnapshotMeta<'_>) -> v1::PolicySnapshot {
    let mut vars: Vec<(String, Tensor)> = agent.policy_variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    let tensors = vars
        .into_iter()
        .map(|(name, t)| {
            let shape = t.size();
            let flat: Vec<f32> = Vec::<f32>::try_from(t.detach().flatten(0, -1))
                .expect("invariant: policy variables are f32");
            let mut data = Vec::with_capacity(flat.len() * 4);
            for v in flat {
                data.extend_from_slice(&v.to_le_bytes());
            }
            v1::Tensor {
                name,
                shape,
                dtype: v1::DType::DtypeF32 as i32,
                data,
            }
        })
        .collect();
    v1::PolicySnapshot {
        run_id: meta.run_id.to_owned(),
        version: meta.version,
        input: Some(v1::InputSpec {
            obs_dim: meta.obs_dim as u32,
            action_dim: meta.action_space.dim() as u32,
            history: cfg.history_len() as u32,
            window: cfg.window_len() as u32,
            method: cfg.agent.method.to_string(),
            algo: cfg.agent.algo.to_string(),
            env: Some((&cfg.env).into()),
            action_low: meta.action_space.low().to_vec(),
            action_high: meta.action_space.high().to_vec(),
            config_toml: cfg.to_toml(),
        }),
        tensors,
        learner_env_steps: meta.env_steps,
        warmup: meta.warmup,
        run_finished: false,
    }
}

fn tensors_of(s: &v1::PolicySnapshot) -> Result<HashMap<String, Tensor>, SnapshotError> {
    let bad = |m: String| SnapshotError::Invalid(m);
    let mut out = HashMap::new();
    for (i, t) in s.tensors.iter().enumerate() {
        if t.dtype != v1::DType::DtypeF32 as i32 {
            return Err(bad(format!("tensors[{i}] ({}): dtype must be F32", t.name)));
        }
        if t.shape.iter().any(|d| *d < 0) {
            return Err(bad(format!("tensors[{i}] ({}): negative shape", t.name)));
        }
        let n: i64 = t.shape.iter().product();
        if t.data.len() as i64 != 4 * n {
            return Err(bad(format!(
                "tensors[{i}] ({}): {} bytes for shape {:?} (needs {})",
                t.name,
                t.data.len(),
                t.shape,
                4 * n
            )));
        }
        let values: Vec<f32> = t
            .data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        if let Some(j) = values.iter().position(|v| !v.is_finite()) {
            return Err(bad(format!(
                "tensors[{i}] ({}): value {j} is not finite",
                t.name
            )));
        }
        out.insert(
            t.name.clone(),
            Tensor::from_slice(&values).view(t.shape.as_slice()),
        );
    }
    Ok(out)
}

/// A policy rebuilt from snapshots.
#[derive(Debug)]
pub struct SnapshotPolicy {
    agent: Agent,
    cfg: TrainConfig,
    version: u64,
    warmup: bool,
    run_id: String,
}

impl SnapshotPolicy {
    /// Builds the network the snapshot's config describes and loads its weights;
    /// `seed` drives the policy's sampling noise.
    pub fn from_snapshot(s: &v1::PolicySnapshot, seed: u64) -> Result<Self, SnapshotError> {
        let input = s
            .input
            .as_ref()
            .ok_or_else(|| SnapshotError::Invalid("input is missing".into()))?;
        let mut cfg = TrainConfig::from_toml(&input.config_toml)
            .map_err(|e| SnapshotError::Config(e.to_string()))?;
        // Actors and `Act` sessions run on the CPU in f32, whatever the learner uses.
        cfg.run.seed = seed;
        cfg.agent.device = DeviceChoice::Cpu;
        cfg.agent.precision = PrecisionChoice::F32;
        let agent = build_agent(&cfg).map_err(|e| SnapshotError::Invalid(e.to_string()))?;
        let mut policy = Self {
            agent,
            cfg,
            version: 0,
            warmup: true,
            run_id: s.run_id.clone(),
        };
        policy.swap(s)?;
        Ok(policy)
    }

    /// Swaps in a newer snapshot's weights (same network); on an error the old
    /// weights stay.
    pub fn swap(&mut self, s: &v1::PolicySnapshot) -> Result<(), SnapshotError> {
        let tensors = tensors_of(s)?;
        self.agent
            .load_policy(&tensors)
            .map_err(|e| SnapshotError::Invalid(e.to_string()))?;
        self.version = s.version;
        self.warmup = s.warmup;
        self.run_id.clone_from(&s.run_id);
        Ok(())
    }

    /// The run's configuration (from the snapshot).
    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// True while the learner warms up (act uniformly at random instead).
    pub fn warmup(&self) -> bool {
        self.warmup
    }

    /// The run the weights belong to.
    pub fn run_id(&self) -> &str {
        &self.run_id
    }
}

impl Policy for SnapshotPolicy {
    fn act(&mut self, inputs: &PolicyInputs, deterministic: bool) -> Vec<f64> {
        self.agent.act(inputs, deterministic)
    }

    fn version(&self) -> u64 {
        self.version
    }
}

/// Builds [`SnapshotPolicy`]s for the actor process loop.
#[derive(Debug, Default)]
pub struct Loader;

/// The seed of actor `actor_id` in a run seeded `seed`.
pub fn actor_seed(seed: u64, actor_id: u32) -> u64 {
    delayrl_common::seed::derive(seed, delayrl_common::seed::Stream::Actor(actor_id))
}

impl SnapshotLoader for Loader {
    type Policy = SnapshotPolicy;

    fn build(
        &mut self,
        s: &v1::PolicySnapshot,
        actor_id: u32,
        seed: Option<u64>,
    ) -> Result<(SnapshotPolicy, ActorSetup), String> {
        let input = s.input.as_ref().ok_or("input is missing")?;
        let cfg = TrainConfig::from_toml(&input.config_toml).map_err(|e| e.to_string())?;
        let seed = seed.unwrap_or_else(|| actor_seed(cfg.run.seed, actor_id));
        let policy = SnapshotPolicy::from_snapshot(s, seed).map_err(|e| e.to_string())?;
        let setup = ActorSetup {
            env: cfg.env.clone(),
            num_envs: cfg.run.num_envs as usize,
            history: cfg.history_len(),
            window: cfg.window_len(),
            batch: cfg.distributed.actor_batch as usize,
            seed,
        };
        Ok((policy, setup))
    }

    fn swap(&mut self, policy: &mut SnapshotPolicy, s: &v1::PolicySnapshot) -> Result<(), String> {
        policy.swap(s).map_err(|e| e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::method::{Algo, Method};
    use delayrl_actor::Actor;

    fn cfg(method: Method, algo: Algo) -> TrainConfig {
        let mut cfg = TrainConfig::from_toml(
            "[agent]\nhidden = [16, 16]\nwindow = 3\n[env]\nid = \"InvertedPendulum-v4\"\ndelay = { kind = \"fixed\", max = 2 }\n",
        )
        .expect("config");
        cfg.agent.method = method;
        cfg.agent.algo = algo;
        cfg
    }

    fn snap_of(agent: &Agent, cfg: &TrainConfig, version: u64) -> v1::PolicySnapshot {
        let env = cfg.env.build(0).expect("env");
        snapshot(
            agent,
            cfg,
            SnapshotMeta {
                run_id: "t",
                version,
                env_steps: 0,
                warmup: false,
                action_space: env.action_space(),
                obs_dim: env.observation_space().dim(),
            },
        )
    }

    #[test]
    fn every_method_acts_the_same_from_its_snapshot() {
        for method in Method::ALL {
            for algo in [Algo::Sac, Algo::Td3] {
                let c = cfg(method, algo);
                let mut learner = build_agent(&c).expect("agent");
                let snap = snap_of(&learner, &c, 3);
                // Another seed: other initial weights, until the snapshot's are swapped in.
                let mut remote = SnapshotPolicy::from_snapshot(&snap, 99).expect("policy");
                assert_eq!(remote.version(), 3);
                let mut actor =
                    Actor::new(0, &c.env, 2, 5, c.history_len(), c.window_len()).expect("actor");
                for t in 0..20 {
                    let inputs = actor.inputs();
                    let want = learner.act(&inputs, true);
                    let got = remote.act(&inputs, true);
                    assert_eq!(got, want, "{method} {algo} at step {t}");
                    actor.step(&want, 3).expect("step");
                }
            }
        }
    }

    #[test]
    fn a_bad_snapshot_is_refused_and_the_old_weights_stay() {
        let c = cfg(Method::AugmentedMlp, Algo::Sac);
        let agent = build_agent(&c).expect("agent");
        let good = snap_of(&agent, &c, 1);
        let mut policy = SnapshotPolicy::from_snapshot(&good, 1).expect("policy");
        let actor = Actor::new(0, &c.env, 1, 5, c.history_len(), 0).expect("actor");
        let before = policy.act(&actor.inputs(), true);
        let mut cases: Vec<(v1::PolicySnapshot, &str)> = Vec::new();
        let mut missing = snap_of(&agent, &c, 2);
        let name = missing.tensors.remove(0).name;
        cases.push((missing, "no tensor"));
        let mut shape = snap_of(&agent, &c, 2);
        shape.tensors[0].shape.push(1);
        cases.push((shape, "shape"));
        let mut nan = snap_of(&agent, &c, 2);
        nan.tensors[1].data[..4].copy_from_slice(&f32::NAN.to_le_bytes());
        cases.push((nan, "not finite"));
        let mut short = snap_of(&agent, &c, 2);
        short.tensors[0].data.pop();
        cases.push((short, "bytes"));
        for (bad, needle) in cases {
            let e = policy.swap(&bad).expect_err(needle).to_string();
            assert!(e.contains(needle), "{e} ({name})");
            assert_eq!(policy.version(), 1);
            assert_eq!(policy.act(&actor.inputs(), true), before);
        }
    }
}
