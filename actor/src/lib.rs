//! The delayrl actor.
//!
//! An [`Actor`] runs M vectorised delayed environments from `delayrl-common`, keeps
//! each env's action history, builds the policy's inputs (the delayed observation
//! `õ_t`, its delay `δ_t` and the last `H` actions: the augmented input `s̄_t`), and turns
//! every decision into a [`StepRecord`] for the learner: the action issued, the packets
//! that arrived, the delay it acted under, the end flags, the policy version.
//!
//! What an actor sends is only what a deployed agent could know; the true state never
//! leaves it. The policy itself is behind the [`Policy`] trait, so this crate needs no
//! tch: the learner implements it with its networks.
//!
//! [`run`] is the actor process's loop (connect to a learner, take the env spec and
//! weights from its snapshots, step, batch and send records, swap policies, reconnect);
//! the `delayrl-actor` binary (in `delayrl-learner`, which owns the networks) drives it.

use std::collections::VecDeque;

use delayrl_common::delay::{DelayedStep, Packet, StartPolicy};
use delayrl_common::env::EnvError;
use delayrl_common::record::{EpisodeKey, StepRecord};
use delayrl_common::spec::EnvSpec;
use delayrl_common::vec_env::VecEnv;

pub mod run;

pub use delayrl_common::env::{Env, make};

/// The policy inputs of all M envs, env by env.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PolicyInputs {
    /// Number of envs.
    pub num_envs: usize,
    /// `õ_t` of every env: `num_envs × obs_dim`.
    pub obs: Vec<f64>,
    /// `δ_t` of every env.
    pub delay: Vec<u32>,
    /// The last `H` actions of every env, oldest first, zeros before the episode
    /// started: `num_envs × H × action_dim`.
    pub history: Vec<f64>,
    /// The last `W` delayed observations `õ_{t−W+1..t}` of every env, padded before the
    /// episode's start with the start policy's view: `num_envs × W × obs_dim`.
    pub window_seen: Vec<f64>,
    /// The action before each of them, `a_{t−W..t−1}` (zeros before the start):
    /// `num_envs × W × action_dim`.
    pub window_actions: Vec<f64>,
}

/// Something that maps policy inputs to actions.
pub trait Policy {
    /// Actions for every env (`num_envs × action_dim`); `deterministic` for evaluation.
    fn act(&mut self, inputs: &PolicyInputs, deterministic: bool) -> Vec<f64>;
    /// The version of the weights in use.
    fn version(&self) -> u64;
}

/// An episode an actor finished.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeStats {
    /// Which episode.
    pub key: EpisodeKey,
    /// Sum of the rewards its packets carried.
    pub ret: f64,
    /// Steps taken.
    pub length: u64,
}

/// What one [`Actor::step`] produced.
#[derive(Debug, Clone, Default)]
pub struct ActorStep {
    /// Records in the order they happened, per env: the decision at `t`, then (when
    /// the episode ended) its final record.
    pub records: Vec<StepRecord>,
    /// Episodes that ended at this step.
    pub finished: Vec<EpisodeStats>,
    /// Diagnostic only, and only when [`Actor::record_truth`] is on: the true state of
    /// every step reached, `(episode, step, s_step)`. Never sent anywhere.
    pub truth: Vec<(EpisodeKey, u64, Vec<f64>)>,
}

/// What one env's agent holds between steps.
#[derive(Debug)]
struct View {
    episode_id: u64,
    t: u64,
    obs: Vec<f64>,
    delay: u32,
    /// Arrived at `t`, not yet reported.
    packets: Vec<Packet>,
    /// The last `max(H, W)` actions, oldest first.
    history: VecDeque<Vec<f64>>,
    /// The last `W` delayed observations, oldest first.
    seen_window: VecDeque<Vec<f64>>,
    ret: f64,
    /// `s_0` of the episode (diagnostic, for [`Actor::record_truth`]).
    start_truth: Vec<f64>,
}

impl View {
    fn start(step: DelayedStep, episode_id: u64, lens: Lens, action_dim: usize) -> Self {
        // Before the start the agent "saw" its start view: õ_0 is it (zeros, or s_0
        // under repeat-first, which õ_0 always equals).
        let pad = match lens.start {
            StartPolicy::Zeros => vec![0.0; step.obs.len()],
            StartPolicy::RepeatFirst => step.obs.clone(),
        };
        let mut view = View {
            episode_id,
            t: 0,
            obs: Vec::new(),
            delay: 0,
            packets: Vec::new(),
            history: std::iter::repeat_n(vec![0.0; action_dim], lens.history.max(lens.window))
                .collect(),
            seen_window: std::iter::repeat_n(pad, lens.window.saturating_sub(1)).collect(),
            ret: 0.0,
            start_truth: step.diagnostic().true_obs.clone(),
        };
        view.absorb(step, lens.window);
        view
    }

    fn absorb(&mut self, step: DelayedStep, window: usize) {
        self.ret += step.packets.iter().map(|p| p.reward).sum::<f64>();
        if window > 0 {
            if self.seen_window.len() == window {
                self.seen_window.pop_front();
            }
            self.seen_window.push_back(step.obs.clone());
        }
        self.obs = step.obs;
        self.delay = step.delay;
        self.packets = step.packets;
    }
}

/// How much of the past an actor's inputs hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Lens {
    /// `H`: actions in the augmented input.
    pub history: usize,
    /// `W`: steps of the `(õ_i, a_{i−1})` window (0: no window).
    pub window: usize,
    /// The env's start policy (what pads the window).
    pub start: StartPolicy,
}

/// An actor component: M delayed envs and their agents' state.
#[derive(Debug)]
pub struct Actor {
    actor_id: u32,
    envs: VecEnv,
    lens: Lens,
    views: Vec<View>,
    record_truth: bool,
}

impl Actor {
    /// Builds and resets `num_envs` envs of `spec` (seeds `seed + env_id`), keeping
    /// `history` (`H`) actions and a `window` of `W` steps per env.
    pub fn new(
        actor_id: u32,
        spec: &EnvSpec,
        num_envs: usize,
        seed: u64,
        history: usize,
        window: usize,
    ) -> Result<Self, EnvError> {
        let mut envs = VecEnv::new(spec, num_envs, seed)?;
        let action_dim = envs.action_dim();
        let lens = Lens {
            history,
            window,
            start: spec.start,
        };
        let views = envs
            .reset()?
            .into_iter()
            .map(|step| View::start(step, 0, lens, action_dim))
            .collect();
        Ok(Self {
            actor_id,
            envs,
            lens,
            views,
            record_truth: false,
        })
    }

    /// Restarts every env's episode (seeds `seed + env_id` again), keeping the episode
    /// ids increasing; what was in flight is abandoned.
    pub fn restart(&mut self) -> Result<(), EnvError> {
        let action_dim = self.envs.action_dim();
        let starts = self.envs.reset()?;
        for (view, step) in self.views.iter_mut().zip(starts) {
            *view = View::start(step, view.episode_id + 1, self.lens, action_dim);
        }
        Ok(())
    }

    /// Turns on the diagnostic [`ActorStep::truth`] (for tests: the true states an
    /// actor must never send), and returns the true start state of every current
    /// episode.
    pub fn record_truth(&mut self, on: bool) -> Vec<(EpisodeKey, u64, Vec<f64>)> {
        self.record_truth = on;
        self.views
            .iter()
            .zip(0u32..)
            .map(|(view, env_id)| {
                let key = EpisodeKey {
                    actor_id: self.actor_id,
                    env_id,
                    episode_id: view.episode_id,
                };
                (key, 0, view.start_truth.clone())
            })
            .collect()
    }

    /// Numbers this actor's episodes from `base` on (before the first step): a
    /// restarted actor process picks a larger base than its previous life, so the
    /// learner never sees an episode id twice.
    pub fn start_episodes_at(&mut self, base: u64) {
        for view in &mut self.views {
            view.episode_id += base;
        }
    }

    /// Number of envs.
    pub fn num_envs(&self) -> usize {
        self.views.len()
    }

    /// Action dimension.
    pub fn action_dim(&self) -> usize {
        self.envs.action_dim()
    }

    /// Observation dimension.
    pub fn obs_dim(&self) -> usize {
        self.envs.obs_dim()
    }

    /// The vectorised envs (for inspection).
    pub fn envs(&self) -> &VecEnv {
        &self.envs
    }

    /// The current inputs of every env's policy.
    pub fn inputs(&self) -> PolicyInputs {
        let (m, h, w) = (self.views.len(), self.lens.history, self.lens.window);
        let mut inputs = PolicyInputs {
            num_envs: m,
            obs: Vec::with_capacity(m * self.obs_dim()),
            delay: Vec::with_capacity(m),
            history: Vec::with_capacity(m * h * self.action_dim()),
            window_seen: Vec::with_capacity(m * w * self.obs_dim()),
            window_actions: Vec::with_capacity(m * w * self.action_dim()),
        };
        for view in &self.views {
            inputs.obs.extend_from_slice(&view.obs);
            inputs.delay.push(view.delay);
            let n = view.history.len();
            for action in view.history.range(n - h..) {
                inputs.history.extend_from_slice(action);
            }
            for action in view.history.range(n - w..) {
                inputs.window_actions.extend_from_slice(action);
            }
            for seen in &view.seen_window {
                inputs.window_seen.extend_from_slice(seen);
            }
        }
        inputs
    }

    /// Applies `actions` (`num_envs × action_dim`, chosen by `policy_version`) and
    /// returns the records of the decisions and of episodes that ended.
    pub fn step(&mut self, actions: &[f64], policy_version: u64) -> Result<ActorStep, EnvError> {
        let results = self.envs.step(actions)?;
        let action_dim = self.envs.action_dim();
        let mut out = ActorStep::default();
        for ((view, result), action) in self
            .views
            .iter_mut()
            .zip(results)
            .zip(actions.chunks(action_dim.max(1)))
        {
            let key = EpisodeKey {
                actor_id: self.actor_id,
                env_id: result.env_id,
                episode_id: view.episode_id,
            };
            out.records.push(StepRecord {
                key,
                step: view.t,
                action: Some(action.to_vec()),
                packets: std::mem::take(&mut view.packets),
                delay: view.delay,
                terminated: false,
                truncated: false,
                policy_version,
            });
            if let Some(mut slot) = view.history.pop_front() {
                slot.copy_from_slice(action);
                view.history.push_back(slot);
            }
            view.t += 1;
            if self.record_truth {
                out.truth
                    .push((key, view.t, result.result.diagnostic().true_obs.clone()));
                if let Some(next) = &result.reset {
                    let next_key = EpisodeKey {
                        episode_id: key.episode_id + 1,
                        ..key
                    };
                    out.truth
                        .push((next_key, 0, next.diagnostic().true_obs.clone()));
                }
            }
            let ended = result.result.done();
            let (terminated, truncated) = (result.result.terminated, result.result.truncated);
            view.absorb(result.result, self.lens.window);
            if ended {
                out.records.push(StepRecord {
                    key,
                    step: view.t,
                    action: None,
                    packets: std::mem::take(&mut view.packets),
                    delay: view.delay,
                    terminated,
                    truncated,
                    policy_version,
                });
                out.finished.push(EpisodeStats {
                    key,
                    ret: view.ret,
                    length: view.t,
                });
                let next = result
                    .reset
                    .expect("invariant: VecEnv resets an env whose episode ended");
                *view = View::start(next, view.episode_id + 1, self.lens, action_dim);
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use delayrl_common::delay::{DelayKind, StartPolicy};
    use delayrl_common::spec::DelaySpec;

    fn spec(max: u32) -> EnvSpec {
        EnvSpec {
            delay: DelaySpec {
                kind: DelayKind::Fixed,
                max,
            },
            start: StartPolicy::RepeatFirst,
            ..EnvSpec::plain("InvertedPendulum-v4").expect("id")
        }
    }

    #[test]
    fn records_cover_every_step_and_every_packet_once() {
        let mut actor = Actor::new(7, &spec(2), 2, 0, 3, 0).expect("actor");
        let mut records = Vec::new();
        let mut finished = Vec::new();
        for i in 0..300 {
            let a = if i % 2 == 0 { 2.0 } else { -1.0 };
            let inputs = actor.inputs();
            assert_eq!(inputs.history.len(), 2 * 3);
            let step = actor.step(&[a, -a], 1).expect("step");
            records.extend(step.records);
            finished.extend(step.finished);
        }
        assert!(!finished.is_empty());
        for ep in &finished {
            let mine: Vec<&StepRecord> = records.iter().filter(|r| r.key == ep.key).collect();
            let steps: Vec<u64> = mine.iter().map(|r| r.step).collect();
            assert_eq!(steps, (0..=ep.length).collect::<Vec<_>>(), "{:?}", ep.key);
            let origins: Vec<u64> = mine
                .iter()
                .flat_map(|r| r.packets.iter().map(|p| p.origin_step))
                .collect();
            assert_eq!(origins, (0..=ep.length).collect::<Vec<_>>());
            let last = mine.last().expect("records");
            assert!(last.is_final() && last.action.is_none());
            assert!(
                mine[..mine.len() - 1]
                    .iter()
                    .all(|r| r.action.is_some() && !r.is_final())
            );
            assert!(mine.iter().all(|r| r.delay == 2 && r.key.actor_id == 7));
            // InvertedPendulum pays 1 per step.
            assert_eq!(ep.ret, ep.length as f64);
        }
    }

    #[test]
    fn history_holds_the_last_h_actions_oldest_first() {
        let mut actor = Actor::new(0, &spec(1), 1, 0, 3, 2).expect("actor");
        let start = actor.inputs().obs;
        assert_eq!(actor.inputs().history, [0.0, 0.0, 0.0]);
        assert_eq!(
            actor.inputs().window_seen,
            [start.clone(), start.clone()].concat()
        );
        actor.step(&[0.1], 0).expect("step");
        actor.step(&[0.2], 0).expect("step");
        assert_eq!(actor.inputs().history, [0.0, 0.1, 0.2]);
        assert_eq!(actor.inputs().window_actions, [0.1, 0.2]);
        actor.step(&[0.3], 0).expect("step");
        let before = actor.inputs().obs;
        actor.step(&[0.4], 0).expect("step");
        let inputs = actor.inputs();
        assert_eq!(inputs.history, [0.2, 0.3, 0.4]);
        assert_eq!(inputs.window_seen, [before, inputs.obs.clone()].concat());
    }
}
