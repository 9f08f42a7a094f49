//! Time reconciliation: actor records in, true-state steps out. Pure code, no I/O.
//!
//! The [`Reconciler`] rebuilds, per episode, the true state `s_j` of every step from the
//! packets (by `origin_step`, nothing else) and joins it with what the actor did and saw
//! at `j`: the action `a_j`, the delay `δ_j` it acted under, the reward `r_j` (carried by
//! packet `j+1`) and the end flags of `s_{j+1}`. It emits one [`ReconciledStep`] per
//! step as soon as packets `j`, `j+1` and records `j`, `j+1` are in; the episode's final
//! step (no action) comes with its end record, whose flush brings every missing packet.
//! From these steps a replay buffer rebuilds everything a method needs: `s_t`, `õ_t =
//! s_{t−δ_t}` (or the start policy's view), the action history, and — under an action
//! delay `T_a` — the state `s_{t+T_a}` at which `a_t` was applied.
//!
//! Memory per open episode is bounded: at record `r` every packet up to `r − T` must
//! have arrived (delivery is in order and at most `T` late), so at most `T + 2` records
//! and packets wait. Anything else is a gap: a record or packet missing, duplicated or
//! out of order, or of the wrong width. A gap is counted and the episode's remaining
//! steps are dropped — never guessed; steps already emitted stay.

use std::collections::{HashMap, VecDeque};

use delayrl_common::record::{EpisodeKey, StepRecord};

/// One step of an episode with its true state, as reconciled.
#[derive(Debug, Clone, PartialEq)]
pub struct ReconciledStep {
    /// Whose episode.
    pub key: EpisodeKey,
    /// `j`, the step within the episode.
    pub step: u64,
    /// `s_j`, from packet `j`.
    pub state: Vec<f64>,
    /// `δ_j`: the actor acted on `s_{j−δ_j}` (or its start view when `j < δ_j`).
    pub delay: u32,
    /// `a_j`; `None` on the episode's final step.
    pub action: Option<Vec<f64>>,
    /// `r_j`, the reward of `j → j+1` (0 on the final step).
    pub reward: f64,
    /// `s_{j+1}` is terminal (false on the final step).
    pub terminated: bool,
    /// The episode was cut short at `j+1` (false on the final step).
    pub truncated: bool,
    /// The policy version that chose `a_j`.
    pub policy_version: u64,
}

impl ReconciledStep {
    /// Whether this is the episode's final step (its state has no action).
    pub fn is_final(&self) -> bool {
        self.action.is_none()
    }
}

/// What the reconciler has seen, for metrics and logs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ReconcileStats {
    /// Records taken in.
    pub records: u64,
    /// Steps emitted.
    pub steps: u64,
    /// Episodes emitted to their end.
    pub episodes: u64,
    /// Records or packets that came twice or out of order.
    pub duplicates: u64,
    /// Records or packets that never came (or came too late to be in order).
    pub gaps: u64,
    /// Records or packets of the wrong width, or with non-finite numbers.
    pub malformed: u64,
    /// Episodes abandoned before their end (a newer episode of the env started).
    pub incomplete: u64,
    /// Steps not emitted because their episode broke.
    pub dropped_steps: u64,
    /// Open episodes forgotten: their actor fell silent (`Reconciler::forget_actor`,
    /// the service's `distributed.actor_timeout_s`), idle for [`IDLE_RECORDS`]
    /// records, or the least recently fed when more than [`MAX_OPEN_EPISODES`] were
    /// open (actor and env ids are the sender's choice).
    pub evicted: u64,
}

/// Open episodes a reconciler holds at most.
pub const MAX_OPEN_EPISODES: usize = 65_536;

/// An open episode that got no record while this many records came in is forgotten.
pub const IDLE_RECORDS: u64 = 1 << 22;

#[derive(Debug)]
struct Pending {
    step: u64,
    action: Option<Vec<f64>>,
    delay: u32,
    terminated: bool,
    truncated: bool,
    policy_version: u64,
}

#[derive(Debug, Default)]
struct Episode {
    episode_id: u64,
    /// Step of the next record expected.
    next_record: u64,
    /// Origin of the next packet expected.
    next_origin: u64,
    /// Records not yet emitted, from step `emit` on.
    records: VecDeque<Pending>,
    /// Packet contents `(obs, reward)` not yet emitted, from origin `emit` on.
    packets: VecDeque<(Vec<f64>, f64)>,
    /// Next step to emit.
    emit: u64,
    /// The final record came.
    ended: bool,
    /// A gap was found: ignore the rest of the episode.
    broken: bool,
    /// `stats.records` when it last got a record.
    touched: u64,
}

/// Why an episode broke.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Fault {
    Duplicate,
    Gap,
    Malformed,
}

/// The reconciler of one learner: any number of actors and envs, interleaved freely.
#[derive(Debug)]
pub struct Reconciler {
    obs_dim: usize,
    action_dim: usize,
    max_delay: u32,
    /// One open episode per (actor, env).
    open: HashMap<(u32, u32), Episode>,
    stats: ReconcileStats,
    max_open: usize,
    idle_records: u64,
}

impl Reconciler {
    /// A reconciler for states of `obs_dim`, actions of `action_dim` and delays ≤ `max_delay`.
    pub fn new(obs_dim: usize, action_dim: usize, max_delay: u32) -> Self {
        Self {
            obs_dim,
            action_dim,
            max_delay,
            open: HashMap::new(),
            stats: ReconcileStats::default(),
            max_open: MAX_OPEN_EPISODES,
            idle_records: IDLE_RECORDS,
        }
    }

    /// The same with other bounds on open episodes (tests).
    pub fn with_limits(mut self, max_open: usize, idle_records: u64) -> Self {
        self.max_open = max_open.max(1);
        self.idle_records = idle_records.max(1);
        self
    }

    /// Forgets `env`'s open episode (counted as evicted, its waiting steps dropped).
    fn evict(&mut self, env: (u32, u32)) {
        if let Some(e) = self.open.remove(&env) {
            self.stats.evicted += 1;
            self.stats.dropped_steps += e.records.len() as u64;
        }
    }

    /// Keeps the open episodes within bounds: every `idle_records / 4` records, those
    /// idle for `idle_records`; at any time, the least recently fed beyond `max_open`.
    fn bound_open(&mut self) {
        let now = self.stats.records;
        if now.is_multiple_of((self.idle_records / 4).max(1)) {
            let idle: Vec<(u32, u32)> = self
                .open
                .iter()
                .filter(|(_, e)| now - e.touched >= self.idle_records)
                .map(|(k, _)| *k)
                .collect();
            for env in idle {
                self.evict(env);
            }
        }
        while self.open.len() > self.max_open {
            let Some(oldest) = self
                .open
                .iter()
                .min_by_key(|(_, e)| e.touched)
                .map(|(k, _)| *k)
            else {
                break;
            };
            self.evict(oldest);
        }
    }

    /// The counters so far.
    pub fn stats(&self) -> ReconcileStats {
        self.stats
    }

    /// Open episodes (at most one per actor env).
    pub fn open_episodes(&self) -> usize {
        self.open.len()
    }

    /// Open episodes of `actor_id` that a newer episode of the same env would count as
    /// incomplete: not ended, or ended with steps still waiting.
    pub fn unfinished_of(&self, actor_id: u32) -> usize {
        self.open
            .iter()
            .filter(|((actor, _), e)| *actor == actor_id && !(e.ended && e.records.is_empty()))
            .count()
    }

    /// Records and packets waiting, over all open episodes (the memory bound's measure).
    pub fn buffered(&self) -> usize {
        self.open
            .values()
            .map(|e| e.records.len() + e.packets.len())
            .sum()
    }

    /// Forgets the open episode `key` (the learner drops the rest of it, e.g. for
    /// policy lag); its waiting steps count as dropped. Later records of it are
    /// taken as a new start and break at once (counted as gaps) unless they start at 0.
    pub fn abandon(&mut self, key: &EpisodeKey) {
        let env = (key.actor_id, key.env_id);
        if self
            .open
            .get(&env)
            .is_some_and(|e| e.episode_id == key.episode_id)
            && let Some(e) = self.open.remove(&env)
        {
            self.stats.dropped_steps += e.records.len() as u64;
        }
    }

    /// Forgets every open episode of `actor_id` (an actor that stopped: its records
    /// will not come), counted as evicted; returns (episodes, records waiting) freed.
    pub fn forget_actor(&mut self, actor_id: u32) -> (u64, u64) {
        let (mut episodes, mut records) = (0, 0);
        self.open.retain(|&(actor, _), e| {
            if actor != actor_id {
                return true;
            }
            episodes += 1;
            records += e.records.len() as u64;
            false
        });
        self.stats.evicted += episodes;
        self.stats.dropped_steps += records;
        (episodes, records)
    }

    /// Takes in one record; appends every step it completes to `out`, in step order
    /// per episode.
    pub fn push(&mut self, record: StepRecord, out: &mut Vec<ReconciledStep>) {
        self.stats.records += 1;
        let env = (record.key.actor_id, record.key.env_id);
        let ep_id = record.key.episode_id;
        let now = self.stats.records;
        let mut opened = false;
        self.open.entry(env).or_insert_with(|| {
            opened = true;
            Episode {
                episode_id: ep_id,
                touched: now,
                ..Episode::default()
            }
        });
        if opened || now.is_multiple_of((self.idle_records / 4).max(1)) {
            self.bound_open();
        }
        let Some(episode) = self.open.get_mut(&env) else {
            // Just evicted (it was the least recently fed): nothing more to do.
            return;
        };
        episode.touched = now;
        if ep_id > episode.episode_id {
            // A newer episode of this env: the old one will never finish.
            if !(episode.ended && episode.records.is_empty()) {
                self.stats.incomplete += 1;
                self.stats.dropped_steps += episode.records.len() as u64;
            }
            *episode = Episode {
                episode_id: ep_id,
                touched: now,
                ..Episode::default()
            };
        } else if ep_id < episode.episode_id {
            self.stats.duplicates += 1;
            return;
        }
        if episode.broken {
            return;
        }
        let fault = Self::accept(
            episode,
            record,
            self.obs_dim,
            self.action_dim,
            self.max_delay,
        );
        if let Some(fault) = fault {
            match fault {
                Fault::Duplicate => self.stats.duplicates += 1,
                Fault::Gap => self.stats.gaps += 1,
                Fault::Malformed => self.stats.malformed += 1,
            }
            episode.broken = true;
            self.stats.dropped_steps += episode.records.len() as u64;
            episode.records.clear();
            episode.packets.clear();
            return;
        }
        let key = EpisodeKey {
            actor_id: env.0,
            env_id: env.1,
            episode_id: ep_id,
        };
        let before = out.len();
        Self::drain(episode, key, out);
        self.stats.steps += (out.len() - before) as u64;
        if episode.ended && episode.records.is_empty() {
            self.stats.episodes += 1;
            self.open.remove(&env);
        }
    }

    /// Checks a record against its episode and stores it; `Some(fault)` breaks the episode.
    fn accept(
        episode: &mut Episode,
        record: StepRecord,
        obs_dim: usize,
        action_dim: usize,
        max_delay: u32,
    ) -> Option<Fault> {
        if episode.ended || record.step < episode.next_record {
            return Some(Fault::Duplicate);
        }
        if record.step > episode.next_record {
            return Some(Fault::Gap);
        }
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        let is_final = record.is_final();
        match &record.action {
            Some(a) if a.len() != action_dim || !finite(a) => return Some(Fault::Malformed),
            None if !is_final => return Some(Fault::Malformed),
            Some(_) if is_final => return Some(Fault::Malformed),
            _ => {}
        }
        if record.delay > max_delay {
            return Some(Fault::Malformed);
        }
        for packet in record.packets {
            if packet.origin_step < episode.next_origin {
                return Some(Fault::Duplicate);
            }
            if packet.origin_step > episode.next_origin || packet.origin_step > record.step {
                return Some(Fault::Gap);
            }
            if packet.obs.len() != obs_dim || !finite(&packet.obs) || !packet.reward.is_finite() {
                return Some(Fault::Malformed);
            }
            episode.packets.push_back((packet.obs, packet.reward));
            episode.next_origin += 1;
        }
        if is_final {
            // The final record flushes everything sensed.
            if episode.next_origin != record.step + 1 {
                return Some(Fault::Gap);
            }
            episode.ended = true;
        } else if episode.next_origin + u64::from(max_delay) < record.step + 1 {
            // Packet `step − T` is overdue.
            return Some(Fault::Gap);
        }
        // What the actor held must have arrived: packet `step − δ` (if any).
        if let Some(seen) = record.step.checked_sub(u64::from(record.delay))
            && seen >= episode.next_origin
        {
            return Some(Fault::Gap);
        }
        episode.next_record += 1;
        episode.records.push_back(Pending {
            step: record.step,
            action: record.action,
            delay: record.delay,
            terminated: record.terminated,
            truncated: record.truncated,
            policy_version: record.policy_version,
        });
        None
    }

    /// Emits every step whose records and packets are all in.
    fn drain(episode: &mut Episode, key: EpisodeKey, out: &mut Vec<ReconciledStep>) {
        loop {
            let Some(head) = episode.records.front() else {
                return;
            };
            debug_assert_eq!(head.step, episode.emit);
            let final_step = head.action.is_none();
            let needed_packets = if final_step { 1 } else { 2 };
            if episode.packets.len() < needed_packets || (!final_step && episode.records.len() < 2)
            {
                return;
            }
            let head = episode
                .records
                .pop_front()
                .expect("invariant: checked above");
            let (state, _) = episode
                .packets
                .pop_front()
                .expect("invariant: checked above");
            let (reward, terminated, truncated) = if final_step {
                (0.0, false, false)
            } else {
                let next = &episode.records[0];
                (episode.packets[0].1, next.terminated, next.truncated)
            };
            out.push(ReconciledStep {
                key,
                step: head.step,
                state,
                delay: head.delay,
                action: head.action,
                reward,
                terminated,
                truncated,
                policy_version: head.policy_version,
            });
            episode.emit += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use delayrl_common::delay::Packet;

    fn key(episode_id: u64) -> EpisodeKey {
        EpisodeKey {
            actor_id: 0,
            env_id: 0,
            episode_id,
        }
    }

    fn packet(origin: u64) -> Packet {
        Packet {
            origin_step: origin,
            sensed_at: origin,
            obs: vec![origin as f64],
            reward: origin as f64 * 10.0,
        }
    }

    fn record(step: u64, origins: std::ops::Range<u64>, end: bool) -> StepRecord {
        StepRecord {
            key: key(0),
            step,
            action: (!end).then(|| vec![step as f64]),
            packets: origins.map(packet).collect(),
            delay: 1,
            terminated: end,
            truncated: false,
            policy_version: 3,
        }
    }

    #[test]
    fn fixed_delay_one_episode() {
        // T = 1: packet k arrives with record k+1; the final record (t=3) flushes 2 and 3.
        let mut r = Reconciler::new(1, 1, 1);
        let mut out = Vec::new();
        let mut first = record(0, 0..0, false);
        first.delay = 1;
        r.push(first, &mut out);
        r.push(record(1, 0..1, false), &mut out);
        assert!(out.is_empty(), "s_1 not in yet");
        r.push(record(2, 1..2, false), &mut out);
        assert_eq!(out.len(), 1);
        assert_eq!(
            (out[0].step, out[0].state.clone(), out[0].reward),
            (0, vec![0.0], 10.0)
        );
        r.push(record(3, 2..4, true), &mut out);
        let steps: Vec<u64> = out.iter().map(|s| s.step).collect();
        assert_eq!(steps, [0, 1, 2, 3]);
        assert!(out[2].terminated && !out[1].terminated);
        assert!(out[3].is_final() && out[3].state == vec![3.0]);
        assert_eq!(out[2].reward, 30.0, "r_2 travels with packet 3");
        assert_eq!(r.stats().episodes, 1);
        assert_eq!(r.open_episodes(), 0);
    }

    #[test]
    fn gaps_and_duplicates_drop_the_rest_of_the_episode() {
        let mut r = Reconciler::new(1, 1, 1);
        let mut out = Vec::new();
        r.push(record(0, 0..1, false), &mut out);
        r.push(record(1, 1..2, false), &mut out);
        assert_eq!(out.len(), 1);
        r.push(record(1, 1..2, false), &mut out); // duplicate
        r.push(record(2, 2..3, false), &mut out);
        r.push(record(3, 3..4, true), &mut out);
        assert_eq!(out.len(), 1, "nothing after the duplicate");
        let s = r.stats();
        assert_eq!((s.duplicates, s.episodes), (1, 0));
        assert!(s.dropped_steps >= 1);

        let mut r = Reconciler::new(1, 1, 1);
        let mut out = Vec::new();
        r.push(record(0, 0..1, false), &mut out);
        r.push(record(2, 1..3, false), &mut out); // record 1 missing
        assert_eq!(r.stats().gaps, 1);
        assert!(out.is_empty());

        // A packet that never comes: at record 3 with T = 1, packet 1 is overdue.
        let mut r = Reconciler::new(1, 1, 1);
        let mut out = Vec::new();
        r.push(record(0, 0..1, false), &mut out);
        r.push(record(1, 1..1, false), &mut out);
        r.push(record(2, 1..1, false), &mut out);
        assert_eq!(r.stats().gaps, 1);

        // A packet of the wrong width.
        let mut r = Reconciler::new(2, 1, 1);
        r.push(record(0, 0..1, false), &mut out);
        assert_eq!(r.stats().malformed, 1);
    }

    #[test]
    fn a_newer_episode_abandons_the_open_one() {
        let mut r = Reconciler::new(1, 1, 1);
        let mut out = Vec::new();
        r.push(record(0, 0..1, false), &mut out);
        let mut next = record(0, 0..1, false);
        next.key = key(1);
        r.push(next, &mut out);
        assert_eq!(r.stats().incomplete, 1);
        assert_eq!(r.open_episodes(), 1);
        let mut old = record(1, 1..2, false);
        old.key = key(0);
        r.push(old, &mut out);
        assert_eq!(
            r.stats().duplicates,
            1,
            "records of an abandoned episode are refused"
        );
    }

    #[test]
    fn unfinished_counts_the_open_episodes_of_one_actor_until_they_end() {
        let mut r = Reconciler::new(1, 1, 1);
        let mut out = Vec::new();
        assert_eq!(r.unfinished_of(0), 0);
        r.push(record(0, 0..0, false), &mut out);
        r.push(record(1, 0..1, false), &mut out);
        let mut other = record(0, 0..0, false);
        other.key.actor_id = 5;
        r.push(other, &mut out);
        assert_eq!((r.unfinished_of(0), r.unfinished_of(5)), (1, 1));
        assert_eq!(r.unfinished_of(9), 0, "an actor never seen holds nothing");
        // The final record flushes the episode: nothing of actor 0 is left to cut short.
        r.push(record(2, 1..3, true), &mut out);
        assert_eq!(out.len(), 3);
        assert_eq!((r.unfinished_of(0), r.unfinished_of(5)), (0, 1));
        // A newer episode that opens counts again.
        let mut next = record(0, 0..0, false);
        next.key = key(1);
        r.push(next, &mut out);
        assert_eq!(r.unfinished_of(0), 1);
        assert_eq!(r.stats().incomplete, 0, "the ended one was not cut short");
    }

    fn record_of(env_id: u32, step: u64) -> StepRecord {
        StepRecord {
            key: EpisodeKey { env_id, ..key(0) },
            ..record(step, step..step + 1, false)
        }
    }

    #[test]
    fn a_stopped_actors_open_episodes_are_forgotten_and_the_others_go_on() {
        let mut r = Reconciler::new(1, 1, 1);
        let mut out = Vec::new();
        let of = |actor_id: u32, env_id: u32, step: u64| StepRecord {
            key: EpisodeKey {
                actor_id,
                env_id,
                episode_id: 0,
            },
            ..record(step, step..step + 1, false)
        };
        for env in 0..3 {
            r.push(of(7, env, 0), &mut out);
        }
        r.push(of(8, 0, 0), &mut out);
        assert_eq!(r.open_episodes(), 4);
        let (episodes, _) = r.forget_actor(7);
        assert_eq!(episodes, 3);
        assert_eq!(r.open_episodes(), 1);
        assert_eq!(r.stats().evicted, 3);
        assert_eq!(r.forget_actor(7), (0, 0), "nothing more of it");
        // The other actor's episode goes on without a fault.
        r.push(of(8, 0, 1), &mut out);
        assert_eq!(r.stats().gaps + r.stats().duplicates, 0);
    }

    #[test]
    fn open_episodes_are_bounded_and_the_least_recently_fed_go_first() {
        let mut r = Reconciler::new(1, 1, 1).with_limits(4, 1 << 20);
        let mut out = Vec::new();
        for env in 0..10 {
            r.push(record_of(env, 0), &mut out);
        }
        assert_eq!(r.open_episodes(), 4);
        assert_eq!(r.stats().evicted, 6);
        // The four kept are the newest: they go on.
        for env in 6..10 {
            r.push(record_of(env, 1), &mut out);
        }
        assert_eq!(r.stats().gaps, 0);
        assert_eq!(out.len(), 4, "step 0 of each kept episode is complete");
    }

    #[test]
    fn an_episode_whose_actor_stopped_is_forgotten_after_a_bounded_intake() {
        let mut r = Reconciler::new(1, 1, 1).with_limits(100, 8);
        let mut out = Vec::new();
        // Env 0 stops mid-episode, env 1 goes on.
        r.push(record_of(0, 0), &mut out);
        for step in 0..12 {
            r.push(record_of(1, step), &mut out);
        }
        assert_eq!(r.open_episodes(), 1, "only env 1 is still open");
        assert_eq!(r.stats().evicted, 1);
        assert!(r.buffered() <= 4);
    }
}
