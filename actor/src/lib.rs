//! The delayrl actor: the policy side of a run.
//!
//! - [`Actor`]: M vectorised delayed environments from `delayrl-common`, each with its
//!   agent's [`AgentMemory`] (`õ_t`, `δ_t`, the last `H` actions, the window: the
//!   augmented input `s̄_t`), every decision turned into a [`StepRecord`] for the
//!   learner: the action issued, the packets that arrived, the delay it acted under,
//!   the end flags, the policy version.
//! - [`memory`]: that memory, also behind the learner's `Act` sessions, so a remote
//!   controller's policy inputs are built by the same code as an actor's.
//! - [`policy`]: the policy's typed spec ([`policy::PolicySpec`], the snapshots'
//!   `InputSpec`), the actor network ([`policy::PolicyNet`], which the learner trains),
//!   and [`policy::SnapshotPolicy`], that network rebuilt from a `delayrl.v1` snapshot.
//! - [`run`], [`cli`]: the actor process (connect to a learner, take the env and
//!   policy from its snapshots, step, batch and send records, swap policies,
//!   reconnect) and the `delayrl-actor` binary's arguments.
//!
//! What an actor sends is only what a deployed agent could know; the true state never
//! leaves it.

use delayrl_common::delay::{DelayedStep, Packet};
use delayrl_common::env::EnvError;
use delayrl_common::record::{EpisodeKey, StepRecord};
use delayrl_common::spec::EnvSpec;
use delayrl_common::vec_env::VecEnv;

pub mod cli;
pub mod memory;
pub mod policy;
pub mod run;

pub use memory::{AgentMemory, Lens};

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

impl PolicyInputs {
    /// Empties the inputs (keeping their memory).
    pub fn clear(&mut self) {
        self.num_envs = 0;
        self.obs.clear();
        self.delay.clear();
        self.history.clear();
        self.window_seen.clear();
        self.window_actions.clear();
    }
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

/// What one env's agent holds between steps: its [`AgentMemory`] and the episode's
/// bookkeeping.
#[derive(Debug)]
struct View {
    episode_id: u64,
    memory: AgentMemory,
    /// Arrived at the current step, not yet reported.
    packets: Vec<Packet>,
    ret: f64,
    /// `s_0` of the episode (diagnostic, for [`Actor::record_truth`]).
    start_truth: Vec<f64>,
}

impl View {
    fn start(step: DelayedStep, episode_id: u64, mut memory: AgentMemory) -> Self {
        // The simulator shows its start view as õ until packet 0 arrives: s_0 under
        // repeat-first (which the start step's obs then is), zeros otherwise.
        memory.begin(Some(&step.obs));
        let mut view = View {
            episode_id,
            memory,
            packets: Vec::new(),
            ret: 0.0,
            start_truth: step.diagnostic().true_obs.clone(),
        };
        view.absorb(step);
        view
    }

    /// Takes a non-final step's packets into the memory.
    fn absorb(&mut self, step: DelayedStep) {
        self.ret += step.packets.iter().map(|p| p.reward).sum::<f64>();
        self.memory.receive(
            step.packets
                .iter()
                .map(|p| (p.origin_step, p.obs.as_slice())),
        );
        debug_assert_eq!(
            self.memory.obs(),
            step.obs.as_slice(),
            "the memory's õ is the env's"
        );
        self.packets = step.packets;
    }

    fn t(&self) -> u64 {
        self.memory.step().unwrap_or(0)
    }
}

/// An actor component: M delayed envs and their agents' state.
#[derive(Debug)]
pub struct Actor {
    actor_id: u32,
    envs: VecEnv,
    /// A fresh memory (cloned for every new episode).
    memory: AgentMemory,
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
        let lens = Lens {
            history,
            window,
            start: spec.start,
        };
        let memory = AgentMemory::new(lens, envs.obs_dim(), envs.action_dim(), spec.delay.max);
        let views = envs
            .reset()?
            .into_iter()
            .map(|step| View::start(step, 0, memory.clone()))
            .collect();
        Ok(Self {
            actor_id,
            envs,
            memory,
            views,
            record_truth: false,
        })
    }

    /// Restarts every env's episode (seeds `seed + env_id` again), keeping the episode
    /// ids increasing; what was in flight is abandoned.
    pub fn restart(&mut self) -> Result<(), EnvError> {
        let starts = self.envs.reset()?;
        for (view, step) in self.views.iter_mut().zip(starts) {
            *view = View::start(step, view.episode_id + 1, self.memory.clone());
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
        let lens = self.memory.lens();
        let (m, obs, act) = (self.views.len(), self.obs_dim(), self.action_dim());
        let mut inputs = PolicyInputs {
            num_envs: 0,
            obs: Vec::with_capacity(m * obs),
            delay: Vec::with_capacity(m),
            history: Vec::with_capacity(m * lens.history * act),
            window_seen: Vec::with_capacity(m * lens.window * obs),
            window_actions: Vec::with_capacity(m * lens.window * act),
        };
        for view in &self.views {
            view.memory.inputs_into(&mut inputs);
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
            // The decision record carries the δ the policy acted under (the memory's).
            out.records.push(StepRecord {
                key,
                step: view.t(),
                action: Some(action.to_vec()),
                packets: std::mem::take(&mut view.packets),
                delay: view.memory.delay(),
                terminated: false,
                truncated: false,
                policy_version,
            });
            view.memory.acted(action);
            let t = view.t();
            if self.record_truth {
                out.truth
                    .push((key, t, result.result.diagnostic().true_obs.clone()));
                if let Some(next) = &result.reset {
                    let next_key = EpisodeKey {
                        episode_id: key.episode_id + 1,
                        ..key
                    };
                    out.truth
                        .push((next_key, 0, next.diagnostic().true_obs.clone()));
                }
            }
            if result.result.done() {
                // The final step flushes every packet in flight; its δ is the delay
                // process's (what the agent would have seen next, which a truncated
                // episode's bootstrap reads), not the age of the newest packet.
                let step = result.result;
                let ret = view.ret + step.packets.iter().map(|p| p.reward).sum::<f64>();
                out.records.push(StepRecord {
                    key,
                    step: t,
                    action: None,
                    packets: step.packets,
                    delay: step.delay,
                    terminated: step.terminated,
                    truncated: step.truncated,
                    policy_version,
                });
                out.finished.push(EpisodeStats {
                    key,
                    ret,
                    length: t,
                });
                let next = result
                    .reset
                    .expect("invariant: VecEnv resets an env whose episode ended");
                *view = View::start(next, view.episode_id + 1, self.memory.clone());
            } else {
                view.absorb(result.result);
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
