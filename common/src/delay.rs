//! The delayed-observation MDP: packets, and the observation-delay wrapper.
//!
//! Every observation reaches the agent as a [`Packet`] `{origin_step, sensed_at, obs,
//! reward}`: `origin_step` is the step whose true state it carries, `sensed_at` the
//! host's monotonic clock when the state was produced, and `reward` the reward of the
//! step that led to it (the reward of step `t` travels with the packet of `s_{t+1}`).
//!
//! [`Delayed`] wraps any [`Env`] and delivers those packets late, as its
//! [`DelayProcess`] says: at step `t` the agent holds every packet with
//! `origin_step ≤ t − δ_t`, and sees the newest one's obs, `õ_t`. Until the first
//! packet arrives (`t < δ_t`, the start region) it sees what the [`StartPolicy`] says.
//! When the episode ends, every packet still in flight is delivered with the final
//! step, so nothing sensed is ever lost; `obs` and `delay` of that final step stay what
//! the delay process says (what the agent would have seen next), which is what a
//! learner needs to bootstrap a truncated episode.
//!
//! What a step returns ([`DelayedStep`]) is what a deployed agent could know, plus a
//! [`Diagnostic`] (the true obs, the step's reward and info) behind an explicitly
//! named accessor that actors never send.
//!
//! Worked example, fixed delay `T = 2`, start policy `repeat-first`:
//!
//! | t | δ_t | packets arriving | õ_t |
//! |---|---|---|---|
//! | 0 | 2 | — | s_0 (start policy) |
//! | 1 | 2 | — | s_0 (start policy) |
//! | 2 | 2 | s_0 | s_0 |
//! | 3 | 2 | s_1 | s_1 |
//! | 4 (terminated) | 2 | s_2, s_3, s_4 (flush) | s_2 |

pub mod process;

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::env::{BoxSpace, Env, EnvError, Info, PhysicsState};
pub use process::{DelayKind, DelayProcess};

/// Nanoseconds of the host's `CLOCK_MONOTONIC`: comparable between processes of one
/// host, meaningless across hosts.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    debug_assert_eq!(rc, 0, "clock_gettime(CLOCK_MONOTONIC) cannot fail");
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// One observation on its way to the agent.
#[derive(Debug, Clone, PartialEq)]
pub struct Packet {
    /// The env step whose true state this carries.
    pub origin_step: u64,
    /// [`monotonic_ns`] when the state was produced.
    pub sensed_at: u64,
    /// The observation (the env's, after observation noise if any).
    pub obs: Vec<f64>,
    /// The reward of step `origin_step − 1 → origin_step`; 0 for `origin_step` 0.
    pub reward: f64,
}

/// What the agent sees before the first packet arrives.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StartPolicy {
    /// The first true state `s_0` (as BPQL does). The default.
    #[default]
    RepeatFirst,
    /// A zero vector (as the paper's official code does).
    Zeros,
}

impl std::fmt::Display for StartPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            StartPolicy::RepeatFirst => "repeat-first",
            StartPolicy::Zeros => "zeros",
        })
    }
}

impl std::str::FromStr for StartPolicy {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "repeat-first" => Ok(StartPolicy::RepeatFirst),
            "zeros" => Ok(StartPolicy::Zeros),
            other => Err(format!("'{other}' is not repeat-first or zeros")),
        }
    }
}

/// Diagnostics of a reset or step: the truth a deployed agent does not have now.
#[derive(Debug, Clone, PartialEq)]
pub struct Diagnostic {
    /// The true state `s_t` (the inner env's observation).
    pub true_obs: Vec<f64>,
    /// The reward of this step (the agent gets it with the packet of this state).
    pub reward: f64,
    /// The inner env's info.
    pub info: Info,
}

/// What [`Delayed::reset`] and [`Delayed::step`] return.
#[derive(Debug, Clone, PartialEq)]
pub struct DelayedStep {
    /// `õ_t`: the newest held packet's obs, or the start policy's.
    pub obs: Vec<f64>,
    /// `δ_t`, in `[0, T]`. In the start region it exceeds `t` (nothing has arrived).
    pub delay: u32,
    /// The packets that arrived at this step, in `origin_step` order.
    pub packets: Vec<Packet>,
    /// Gymnasium's `terminated` (false on reset).
    pub terminated: bool,
    /// Gymnasium's `truncated` (false on reset).
    pub truncated: bool,
    diagnostic: Diagnostic,
}

impl DelayedStep {
    /// The true state, reward and info of this step. For tests, benchmarks and
    /// diagnostics only: an actor never sends these.
    pub fn diagnostic(&self) -> &Diagnostic {
        &self.diagnostic
    }

    /// Whether the episode ended at this step.
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// The observation-delay wrapper.
#[derive(Debug)]
pub struct Delayed<E> {
    inner: E,
    process: DelayProcess,
    start: StartPolicy,
    /// Steps taken in the episode (`t` of the last result).
    t: u64,
    /// Sensed, not yet delivered; `origin_step`s are consecutive.
    in_flight: VecDeque<Packet>,
    /// `origin_step` of the newest delivered packet and its obs.
    newest: Option<(u64, Vec<f64>)>,
    /// What the start policy shows.
    start_obs: Vec<f64>,
    ready: bool,
}

impl<E: Env> Delayed<E> {
    /// Wraps `inner`; the process's `max` is `T`.
    pub fn new(inner: E, process: DelayProcess, start: StartPolicy) -> Self {
        Self {
            inner,
            process,
            start,
            t: 0,
            in_flight: VecDeque::new(),
            newest: None,
            start_obs: Vec::new(),
            ready: false,
        }
    }

    /// The wrapped env.
    pub fn inner(&self) -> &E {
        &self.inner
    }

    /// The env id.
    pub fn id(&self) -> &str {
        self.inner.id()
    }

    /// The observation space (of `õ_t` and of the true state alike).
    pub fn observation_space(&self) -> &BoxSpace {
        self.inner.observation_space()
    }

    /// The action space.
    pub fn action_space(&self) -> &BoxSpace {
        self.inner.action_space()
    }

    /// Seconds of simulated time per step.
    pub fn dt(&self) -> f64 {
        self.inner.dt()
    }

    /// The delay model.
    pub fn delay_kind(&self) -> DelayKind {
        self.process.kind()
    }

    /// `T`.
    pub fn max_delay(&self) -> u32 {
        self.process.max()
    }

    /// The start policy.
    pub fn start_policy(&self) -> StartPolicy {
        self.start
    }

    /// Steps taken in the current episode.
    pub fn elapsed_steps(&self) -> u64 {
        self.t
    }

    /// The inner env's physics state (diagnostic).
    pub fn physics_state(&self) -> Option<PhysicsState> {
        self.inner.physics_state()
    }

    /// Starts an episode (see [`Env::reset`]).
    pub fn reset(&mut self, seed: Option<u64>) -> Result<DelayedStep, EnvError> {
        let (obs, info) = self.inner.reset(seed)?;
        Ok(self.begin(obs, info))
    }

    /// Starts an episode from `state` (see [`Env::reset_to`]).
    pub fn reset_to(&mut self, state: &PhysicsState) -> Result<DelayedStep, EnvError> {
        let (obs, info) = self.inner.reset_to(state)?;
        Ok(self.begin(obs, info))
    }

    fn begin(&mut self, obs: Vec<f64>, info: Info) -> DelayedStep {
        self.t = 0;
        self.in_flight.clear();
        self.newest = None;
        self.start_obs = match self.start {
            StartPolicy::RepeatFirst => obs.clone(),
            StartPolicy::Zeros => vec![0.0; obs.len()],
        };
        self.ready = true;
        let delay = self.process.start();
        self.sense(0, obs.clone(), 0.0);
        let packets = self.deliver(delay, false);
        DelayedStep {
            obs: self.view(),
            delay,
            packets,
            terminated: false,
            truncated: false,
            diagnostic: Diagnostic {
                true_obs: obs,
                reward: 0.0,
                info,
            },
        }
    }

    /// Advances one step with `action`. Stepping a finished episode is an error.
    pub fn step(&mut self, action: &[f64]) -> Result<DelayedStep, EnvError> {
        if !self.ready {
            return Err(EnvError::NeedsReset(
                "the episode is over, or never started",
            ));
        }
        let step = self.inner.step(action)?;
        self.t += 1;
        let done = step.terminated || step.truncated;
        self.sense(self.t, step.obs.clone(), step.reward);
        let delay = self.process.advance();
        let packets = self.deliver(delay, done);
        self.ready = !done;
        Ok(DelayedStep {
            obs: self.view(),
            delay,
            packets,
            terminated: step.terminated,
            truncated: step.truncated,
            diagnostic: Diagnostic {
                true_obs: step.obs,
                reward: step.reward,
                info: step.info,
            },
        })
    }

    /// Hands over every packet still in flight without ending the episode's view
    /// (`õ` and `δ` are unchanged), for a caller that stops stepping early. The episode
    /// cannot be stepped afterwards: it needs a reset.
    pub fn flush(&mut self) -> Vec<Packet> {
        self.ready = false;
        self.in_flight.drain(..).collect()
    }

    fn sense(&mut self, origin_step: u64, obs: Vec<f64>, reward: f64) {
        self.in_flight.push_back(Packet {
            origin_step,
            sensed_at: monotonic_ns(),
            obs,
            reward,
        });
    }

    /// Delivers every in-flight packet with `origin_step ≤ t − delay` (all of them
    /// when `flush`), updating the newest held one for those within the delay.
    fn deliver(&mut self, delay: u32, flush: bool) -> Vec<Packet> {
        let horizon = self.t.checked_sub(u64::from(delay));
        let mut packets = Vec::new();
        while let Some(front) = self.in_flight.front() {
            let due = horizon.is_some_and(|h| front.origin_step <= h);
            if !due && !flush {
                break;
            }
            let packet = self.in_flight.pop_front().expect("invariant: front exists");
            if due {
                match &mut self.newest {
                    Some((origin, obs)) => {
                        *origin = packet.origin_step;
                        obs.clone_from(&packet.obs);
                    }
                    None => self.newest = Some((packet.origin_step, packet.obs.clone())),
                }
            }
            packets.push(packet);
        }
        packets
    }

    fn view(&self) -> Vec<f64> {
        match &self.newest {
            Some((_, obs)) => obs.clone(),
            None => self.start_obs.clone(),
        }
    }
}
