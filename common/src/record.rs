//! What an actor sends the learner: one [`StepRecord`] per env per decision.
//!
//! A record holds only what a deployed agent could know at step `t` of an episode:
//! the packets that arrived at `t`, the delay `δ_t` of the observation it acted on, the
//! action it issued (none on the episode's final record), whether the episode ended at
//! `t` (`terminated`: `s_t` is terminal; `truncated`: cut short at `t`), the policy
//! version it acted with, and its ids. The true state never travels outside packets.
//!
//! Per episode the records are `t = 0, 1, …, t_end`; records `t < t_end` carry an
//! action, the final one carries the end flags and every packet still in flight.

use crate::delay::Packet;

/// Identifies one episode of one env of one actor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct EpisodeKey {
    /// The actor process.
    pub actor_id: u32,
    /// The env within the actor's vector.
    pub env_id: u32,
    /// The episode within the env (counts from 0).
    pub episode_id: u64,
}

/// One decision point of one env, as an actor reports it.
#[derive(Debug, Clone, PartialEq)]
pub struct StepRecord {
    /// Whose episode.
    pub key: EpisodeKey,
    /// `t`, the step within the episode (0 at the reset).
    pub step: u64,
    /// The action issued at `t`; `None` on the final record of an episode.
    pub action: Option<Vec<f64>>,
    /// Packets that arrived at `t`.
    pub packets: Vec<Packet>,
    /// `δ_t` of the observation the actor held at `t`.
    pub delay: u32,
    /// `s_t` is terminal.
    pub terminated: bool,
    /// The episode was cut short at `t`.
    pub truncated: bool,
    /// The policy version that chose the action (0: random warm-up / none yet).
    pub policy_version: u64,
}

impl StepRecord {
    /// Whether this is the final record of its episode.
    pub fn is_final(&self) -> bool {
        self.terminated || self.truncated
    }
}
