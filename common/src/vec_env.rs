//! M stacked delayed envs stepped together, so an actor makes one policy call per step.
//!
//! Env `i` (its `env_id`) is built from the spec with wrapper seed `base_seed + i` and
//! first reset with seed `base_seed + i` (Gymnasium's per-env seeding); later episodes
//! continue each env's own random stream.
//!
//! **Autoreset is same-step**: when an env's episode ends at a step, that step's
//! [`EnvStep`] carries the final [`DelayedStep`] (with every in-flight packet) *and*,
//! in `reset`, the first [`DelayedStep`] of the env's next episode, whose `obs` is what
//! the agent acts on next. The episode id then increases by one and the step counter
//! restarts at 0. No step is ever spent on a reset, and no action is ignored.

use crate::delay::{Delayed, DelayedStep};
use crate::env::{Env, EnvError};
use crate::spec::EnvSpec;

/// One env of the vector and its counters.
#[derive(Debug)]
struct Slot {
    env: Delayed<Box<dyn Env>>,
    episode_id: u64,
}

/// What one env did in a [`VecEnv::step`].
#[derive(Debug, Clone, PartialEq)]
pub struct EnvStep {
    /// Position of the env in the vector.
    pub env_id: u32,
    /// The episode this step belongs to.
    pub episode_id: u64,
    /// Step number within the episode (1 for the first step after a reset).
    pub step: u64,
    /// What the step returned.
    pub result: DelayedStep,
    /// When the episode ended: the start of the next one (episode `episode_id + 1`).
    pub reset: Option<DelayedStep>,
}

/// M delayed envs of one spec.
#[derive(Debug)]
pub struct VecEnv {
    slots: Vec<Slot>,
    action_dim: usize,
    obs_dim: usize,
    base_seed: u64,
    started: bool,
}

impl VecEnv {
    /// Builds `num_envs` envs from `spec`.
    pub fn new(spec: &EnvSpec, num_envs: usize, base_seed: u64) -> Result<Self, EnvError> {
        let slots = (0..num_envs as u64)
            .map(|i| {
                Ok(Slot {
                    env: spec.build(crate::seed::derive(base_seed, crate::seed::Stream::Env(i)))?,
                    episode_id: 0,
                })
            })
            .collect::<Result<Vec<_>, EnvError>>()?;
        let first = slots.first().map(|s| &s.env);
        Ok(Self {
            action_dim: first.map_or(0, |e| e.action_space().dim()),
            obs_dim: first.map_or(0, |e| e.observation_space().dim()),
            slots,
            base_seed,
            started: false,
        })
    }

    /// Number of envs.
    pub fn len(&self) -> usize {
        self.slots.len()
    }

    /// Whether the vector is empty.
    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    /// Action dimension of every env.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Observation dimension of every env.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Env `env_id`, for inspection.
    pub fn env(&self, env_id: usize) -> Option<&Delayed<Box<dyn Env>>> {
        self.slots.get(env_id).map(|s| &s.env)
    }

    /// Resets every env (env `i` with seed `base_seed + i`); episode ids start at 0.
    pub fn reset(&mut self) -> Result<Vec<DelayedStep>, EnvError> {
        let base = self.base_seed;
        let out = self
            .slots
            .iter_mut()
            .zip(0u64..)
            .map(|(slot, i)| {
                slot.episode_id = 0;
                slot.env
                    .reset(Some(crate::seed::derive(base, crate::seed::Stream::Env(i))))
            })
            .collect::<Result<Vec<_>, _>>()?;
        self.started = true;
        Ok(out)
    }

    /// Steps every env; `actions` holds `len() × action_dim()` values, env by env.
    pub fn step(&mut self, actions: &[f64]) -> Result<Vec<EnvStep>, EnvError> {
        if !self.started {
            return Err(EnvError::NeedsReset("VecEnv::step before VecEnv::reset"));
        }
        let expected = self.slots.len() * self.action_dim;
        if actions.len() != expected {
            return Err(EnvError::ActionWidth {
                id: format!("a vector of {} envs", self.slots.len()),
                expected,
                got: actions.len(),
            });
        }
        // Validate everything before stepping anything: a bad action leaves every env
        // where it was.
        if let Some(index) = actions.iter().position(|v| !v.is_finite()) {
            return Err(EnvError::NonFiniteAction {
                index,
                value: actions[index],
            });
        }
        let dim = self.action_dim.max(1);
        self.slots
            .iter_mut()
            .zip(actions.chunks(dim))
            .zip(0u32..)
            .map(|((slot, action), env_id)| {
                let result = slot.env.step(action)?;
                let step = slot.env.elapsed_steps();
                let episode_id = slot.episode_id;
                let reset = if result.done() {
                    slot.episode_id += 1;
                    Some(slot.env.reset(None)?)
                } else {
                    None
                };
                Ok(EnvStep {
                    env_id,
                    episode_id,
                    step,
                    result,
                    reset,
                })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn autoreset_is_same_step_and_counts_episodes() {
        let spec = EnvSpec::from_toml(
            "id = \"InvertedPendulum-v4\"\ndelay = { kind = \"fixed\", max = 2 }",
        )
        .expect("spec");
        let mut envs = VecEnv::new(&spec, 3, 10).expect("envs");
        assert!(envs.step(&[0.0; 3]).is_err(), "step before reset");
        let first = envs.reset().expect("reset");
        assert_eq!(first.len(), 3);
        assert_ne!(
            first[0].diagnostic().true_obs,
            first[1].diagnostic().true_obs
        );
        let mut episodes = [0u64; 3];
        let mut steps = [0u64; 3];
        for _ in 0..200 {
            // Push hard one way: the pole falls within a few dozen steps.
            for s in envs.step(&[3.0, -3.0, 3.0]).expect("step") {
                let i = s.env_id as usize;
                assert_eq!(s.episode_id, episodes[i]);
                steps[i] += 1;
                assert_eq!(s.step, steps[i]);
                if s.result.done() {
                    let next = s.reset.as_ref().expect("same-step autoreset");
                    assert_eq!(next.delay, 2);
                    assert!(
                        next.packets.is_empty(),
                        "with T = 2 nothing arrives at t = 0"
                    );
                    assert_eq!(next.obs, next.diagnostic().true_obs, "repeat-first");
                    episodes[i] += 1;
                    steps[i] = 0;
                } else {
                    assert!(s.reset.is_none());
                }
            }
        }
        assert!(episodes.iter().all(|&e| e >= 2), "episodes {episodes:?}");
        assert!(envs.step(&[0.0; 2]).is_err(), "wrong width");
        assert!(envs.step(&[0.0, f64::NAN, 0.0]).is_err(), "NaN");
    }

    #[test]
    fn same_seed_same_vector() {
        let spec = EnvSpec::from_toml(
            "id = \"Hopper-v4\"\ndelay = { kind = \"unfixed\", max = 3 }\nobs_noise = 0.1",
        )
        .expect("spec");
        let run = || {
            let mut envs = VecEnv::new(&spec, 2, 5).expect("envs");
            envs.reset().expect("reset");
            (0..60)
                .map(|i| {
                    let a = f64::from(i % 7) / 7.0 - 0.5;
                    envs.step(&[a, -a, a, a, a, -a])
                        .expect("step")
                        .into_iter()
                        .map(|s| (s.result.obs, s.result.delay))
                        .collect::<Vec<_>>()
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(run(), run());
    }
}
