//! The replay buffer: preallocated ring storage of reconciled steps. Pure code.
//!
//! Each slot holds one [`ReconciledStep`]: the true state `s_j` (as `f32`), the
//! action `a_j`, the reward `r_j`, the delay `δ_j`, the end flags of `s_{j+1}`, and the
//! links of its episode's chain (`prev`, `next`, `first`, as global insertion
//! sequence numbers, so a link into an overwritten slot is recognised as dead).
//! Augmented inputs are never stored; they are rebuilt at sampling time:
//!
//! - `õ_j` = the state of the slot `δ_j` links back (`s_{j−δ_j}`), or the start
//!   policy's view (`s_0` or zeros) when `j < δ_j`;
//! - the history `a_{j−H..j−1}`: the actions `1..=H` links back, zeros before the
//!   episode's start;
//! - under an action delay `T_a`, the action `a_i` is applied at env step `i + T_a`, so
//!   the critic's transition for decision `i` is `(s_{i+T_a}, a_i, r_{i+T_a},
//!   s_{i+T_a+1})` and the actor's inputs are `s̄_i` and `s̄_{i+1}`.
//!
//! A decision is sampleable once the chain `T_a + 1` steps ahead is stored and every
//! slot its inputs need is alive; sampling is uniform over those (by rejection over the
//! live window, which almost never rejects).

use std::collections::HashMap;

use delayrl_common::delay::StartPolicy;
use delayrl_common::record::EpisodeKey;
use rand::Rng;

use crate::reconcile::ReconciledStep;

const NONE: u64 = u64::MAX;
const HAS_ACTION: u8 = 1;
const TERMINATED: u8 = 2;
const TRUNCATED: u8 = 4;

/// The `[replay]` table.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReplaySettings {
    /// Steps held (at most the run's steps are allocated).
    pub capacity: u64,
}

impl Default for ReplaySettings {
    fn default() -> Self {
        Self {
            capacity: 1_000_000,
        }
    }
}

/// What the buffer stores and how it rebuilds inputs.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayConfig {
    /// Slots (steps) held.
    pub capacity: usize,
    /// State dimension.
    pub obs_dim: usize,
    /// Action dimension.
    pub action_dim: usize,
    /// `H`, actions of history per input.
    pub history: usize,
    /// `T_a`, the env's action delay.
    pub action_delay: usize,
    /// `W`, steps of the `(õ_i, a_{i−1})` window of the sequence methods (0: none).
    pub window: usize,
    /// What the actor saw before its first packet.
    pub start: StartPolicy,
}

/// A sampled batch, row-major, `f32`. Rows are decisions `i`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Batch {
    /// Rows.
    pub size: usize,
    /// `s_{i+T_a}`: the true state `a_i` acts on.
    pub state: Vec<f32>,
    /// `s_{i+T_a+1}`.
    pub next_state: Vec<f32>,
    /// `õ_i`.
    pub seen: Vec<f32>,
    /// `õ_{i+1}`.
    pub next_seen: Vec<f32>,
    /// `a_{i−H..i−1}`, oldest first (`size × H × action_dim`).
    pub history: Vec<f32>,
    /// `a_{i+1−H..i}`.
    pub next_history: Vec<f32>,
    /// `δ_i`.
    pub delay: Vec<f32>,
    /// `δ_{i+1}`.
    pub next_delay: Vec<f32>,
    /// `a_i`.
    pub action: Vec<f32>,
    /// `r_{i+T_a}`.
    pub reward: Vec<f32>,
    /// 1 when `s_{i+T_a+1}` is terminal (no bootstrap), else 0.
    pub terminated: Vec<f32>,
    /// `õ_{i−W+1..i}` (`size × W × obs_dim`; empty without a window).
    pub window_seen: Vec<f32>,
    /// `a_{i−W..i−1}` (`size × W × action_dim`).
    pub window_actions: Vec<f32>,
    /// `õ_{i−W+2..i+1}`.
    pub next_window_seen: Vec<f32>,
    /// `a_{i−W+1..i}`.
    pub next_window_actions: Vec<f32>,
}

/// The ring buffer.
#[derive(Debug)]
pub struct Replay {
    cfg: ReplayConfig,
    obs: Vec<f32>,
    action: Vec<f32>,
    reward: Vec<f32>,
    delay: Vec<u16>,
    flags: Vec<u8>,
    seq: Vec<u64>,
    prev: Vec<u64>,
    next: Vec<u64>,
    first: Vec<u64>,
    inserted: u64,
    /// Sequence number of the newest slot of every open episode.
    tails: HashMap<EpisodeKey, u64>,
}

impl Replay {
    /// Allocates the whole buffer up front.
    pub fn new(cfg: ReplayConfig) -> Self {
        let n = cfg.capacity;
        Self {
            obs: vec![0.0; n * cfg.obs_dim],
            action: vec![0.0; n * cfg.action_dim],
            reward: vec![0.0; n],
            delay: vec![0; n],
            flags: vec![0; n],
            seq: vec![NONE; n],
            prev: vec![NONE; n],
            next: vec![NONE; n],
            first: vec![NONE; n],
            inserted: 0,
            tails: HashMap::new(),
            cfg,
        }
    }

    /// Bytes of storage per slot.
    pub fn bytes_per_step(obs_dim: usize, action_dim: usize) -> usize {
        4 * obs_dim + 4 * action_dim + 4 + 2 + 1 + 4 * 8
    }

    /// The configuration.
    pub fn config(&self) -> &ReplayConfig {
        &self.cfg
    }

    /// Steps stored (at most the capacity).
    pub fn len(&self) -> usize {
        self.inserted.min(self.cfg.capacity as u64) as usize
    }

    /// Whether nothing is stored.
    pub fn is_empty(&self) -> bool {
        self.inserted == 0
    }

    /// Steps inserted ever.
    pub fn inserted(&self) -> u64 {
        self.inserted
    }

    fn slot(&self, seq: u64) -> usize {
        (seq % self.cfg.capacity as u64) as usize
    }

    fn alive(&self, seq: u64) -> bool {
        seq != NONE
            && seq < self.inserted
            && seq + self.cfg.capacity as u64 >= self.inserted
            && self.seq[self.slot(seq)] == seq
    }

    /// Stores one step; steps of an episode must come in order (as the reconciler
    /// emits them).
    pub fn insert(&mut self, step: &ReconciledStep) {
        debug_assert_eq!(step.state.len(), self.cfg.obs_dim);
        let seq = self.inserted;
        let slot = self.slot(seq);
        let prev = match self.tails.remove(&step.key) {
            Some(p) if step.step > 0 && self.alive(p) => p,
            _ => NONE,
        };
        let first = if step.step == 0 {
            seq
        } else if prev != NONE {
            self.first[self.slot(prev)]
        } else {
            NONE
        };
        if prev != NONE {
            let p = self.slot(prev);
            self.next[p] = seq;
        }
        let d = self.cfg.obs_dim;
        for (dst, src) in self.obs[slot * d..(slot + 1) * d]
            .iter_mut()
            .zip(&step.state)
        {
            *dst = *src as f32;
        }
        let a = self.cfg.action_dim;
        let mut flags = 0;
        match &step.action {
            Some(action) => {
                flags |= HAS_ACTION;
                for (dst, src) in self.action[slot * a..(slot + 1) * a].iter_mut().zip(action) {
                    *dst = *src as f32;
                }
            }
            None => self.action[slot * a..(slot + 1) * a].fill(0.0),
        }
        if step.terminated {
            flags |= TERMINATED;
        }
        if step.truncated {
            flags |= TRUNCATED;
        }
        self.reward[slot] = step.reward as f32;
        self.delay[slot] = step.delay.min(u32::from(u16::MAX)) as u16;
        self.flags[slot] = flags;
        self.seq[slot] = seq;
        self.prev[slot] = prev;
        self.next[slot] = NONE;
        self.first[slot] = first;
        self.inserted += 1;
        if !step.is_final() {
            self.tails.insert(step.key, seq);
        }
    }

    /// Follows `prev` links `n` times; `None` when the chain leaves the live window,
    /// `Some(NONE)` when it runs past the episode's start.
    fn back(&self, mut seq: u64, n: usize) -> Option<u64> {
        for _ in 0..n {
            let p = self.prev[self.slot(seq)];
            if p == NONE {
                // The episode's start, or a broken chain.
                return if self.first[self.slot(seq)] == seq {
                    Some(NONE)
                } else {
                    None
                };
            }
            if !self.alive(p) {
                return None;
            }
            seq = p;
        }
        Some(seq)
    }

    fn forward(&self, mut seq: u64, n: usize) -> Option<u64> {
        for _ in 0..n {
            let nx = self.next[self.slot(seq)];
            if !self.alive(nx) {
                return None;
            }
            seq = nx;
        }
        Some(seq)
    }

    /// Appends `õ` of decision `seq` to `out`; `None` when a slot it needs is dead.
    fn push_seen(&self, seq: u64, out: &mut Vec<f32>) -> Option<()> {
        let d = self.cfg.obs_dim;
        let delay = self.delay[self.slot(seq)] as usize;
        let source = match self.back(seq, delay)? {
            NONE => match self.cfg.start {
                StartPolicy::Zeros => {
                    out.extend(std::iter::repeat_n(0.0, d));
                    return Some(());
                }
                StartPolicy::RepeatFirst => {
                    let first = self.first[self.slot(seq)];
                    if !self.alive(first) {
                        return None;
                    }
                    first
                }
            },
            s => s,
        };
        let slot = self.slot(source);
        out.extend_from_slice(&self.obs[slot * d..(slot + 1) * d]);
        Some(())
    }

    /// Appends the `H` actions before decision `seq`, oldest first.
    fn push_history(&self, seq: u64, out: &mut Vec<f32>) -> Option<()> {
        let (h, a) = (self.cfg.history, self.cfg.action_dim);
        let start = out.len();
        out.resize(start + h * a, 0.0);
        let mut cur = seq;
        for k in (0..h).rev() {
            match self.back(cur, 1)? {
                NONE => break, // zeros before the episode start
                p => {
                    let slot = self.slot(p);
                    out[start + k * a..start + (k + 1) * a]
                        .copy_from_slice(&self.action[slot * a..(slot + 1) * a]);
                    cur = p;
                }
            }
        }
        Some(())
    }

    /// Appends the window `(õ_k, a_{k−1})`, `k = i−W+1..=i`, of decision `seq`; before
    /// the episode's start the start policy's view and zero actions.
    fn push_window(&self, seq: u64, seen: &mut Vec<f32>, actions: &mut Vec<f32>) -> Option<()> {
        let (w, d, a) = (self.cfg.window, self.cfg.obs_dim, self.cfg.action_dim);
        // Decisions of the window, oldest first; NONE before the episode's start.
        let mut chain = vec![NONE; w];
        let mut cur = Some(seq);
        for k in (0..w).rev() {
            match cur {
                Some(c) => {
                    chain[k] = c;
                    cur = match self.back(c, 1)? {
                        NONE => None,
                        p => Some(p),
                    };
                }
                None => break,
            }
        }
        let first = self.first[self.slot(seq)];
        for k in chain {
            if k == NONE {
                match self.cfg.start {
                    StartPolicy::Zeros => seen.extend(std::iter::repeat_n(0.0, d)),
                    StartPolicy::RepeatFirst => {
                        if !self.alive(first) {
                            return None;
                        }
                        let f = self.slot(first);
                        seen.extend_from_slice(&self.obs[f * d..(f + 1) * d]);
                    }
                }
                actions.extend(std::iter::repeat_n(0.0, a));
                continue;
            }
            self.push_seen(k, seen)?;
            match self.back(k, 1)? {
                NONE => actions.extend(std::iter::repeat_n(0.0, a)),
                p => {
                    let slot = self.slot(p);
                    actions.extend_from_slice(&self.action[slot * a..(slot + 1) * a]);
                }
            }
        }
        Some(())
    }

    /// Appends row `seq` to `batch` if every slot it needs is alive.
    fn push_row(&self, seq: u64, batch: &mut Batch) -> bool {
        if !self.alive(seq) || self.flags[self.slot(seq)] & HAS_ACTION == 0 {
            return false;
        }
        let ta = self.cfg.action_delay;
        let Some(acting) = self.forward(seq, ta) else {
            return false;
        };
        let Some(after) = self.forward(acting, 1) else {
            return false;
        };
        let Some(next_decision) = self.forward(seq, 1) else {
            return false;
        };
        let mark = batch.clone_lengths();
        let windows = self.cfg.window == 0
            || (self
                .push_window(seq, &mut batch.window_seen, &mut batch.window_actions)
                .is_some()
                && self
                    .push_window(
                        next_decision,
                        &mut batch.next_window_seen,
                        &mut batch.next_window_actions,
                    )
                    .is_some());
        let ok = windows
            && self.push_seen(seq, &mut batch.seen).is_some()
            && self
                .push_seen(next_decision, &mut batch.next_seen)
                .is_some()
            && self.push_history(seq, &mut batch.history).is_some()
            && self
                .push_history(next_decision, &mut batch.next_history)
                .is_some();
        if !ok {
            batch.truncate_to(mark);
            return false;
        }
        let (d, a) = (self.cfg.obs_dim, self.cfg.action_dim);
        let (i, s, n) = (self.slot(seq), self.slot(acting), self.slot(after));
        batch.state.extend_from_slice(&self.obs[s * d..(s + 1) * d]);
        batch
            .next_state
            .extend_from_slice(&self.obs[n * d..(n + 1) * d]);
        batch
            .action
            .extend_from_slice(&self.action[i * a..(i + 1) * a]);
        batch.reward.push(self.reward[s]);
        batch.terminated.push(if self.flags[s] & TERMINATED != 0 {
            1.0
        } else {
            0.0
        });
        batch.delay.push(f32::from(self.delay[i]));
        batch
            .next_delay
            .push(f32::from(self.delay[self.slot(next_decision)]));
        batch.size += 1;
        true
    }

    /// Samples `size` decisions uniformly among the sampleable ones; `None` when
    /// fewer than one is sampleable after many tries (the buffer is nearly empty).
    pub fn sample<R: Rng + ?Sized>(&self, size: usize, rng: &mut R) -> Option<Batch> {
        let mut batch = Batch::default();
        self.sample_into(size, rng, &mut batch).then_some(batch)
    }

    /// As [`Replay::sample`], into `batch` (cleared first, its allocations reused);
    /// false when nothing could be sampled.
    pub fn sample_into<R: Rng + ?Sized>(
        &self,
        size: usize,
        rng: &mut R,
        batch: &mut Batch,
    ) -> bool {
        batch.clear();
        if self.inserted == 0 {
            return false;
        }
        let lo = self.inserted.saturating_sub(self.cfg.capacity as u64);
        let mut misses = 0usize;
        while batch.size < size {
            let seq = rng.random_range(lo..self.inserted);
            if !self.push_row(seq, batch) {
                misses += 1;
                if misses > 100 * size + 1000 {
                    return false;
                }
            }
        }
        true
    }

    /// Row `seq` alone (for tests and inspection); `None` if not sampleable.
    pub fn row(&self, seq: u64) -> Option<Batch> {
        let mut batch = Batch::default();
        self.push_row(seq, &mut batch).then_some(batch)
    }
}

/// What is wrong with a replay file.
#[derive(Debug, thiserror::Error)]
pub enum ReplayFileError {
    /// Reading or writing it failed.
    #[error("{0}")]
    Io(#[from] std::io::Error),
    /// It is not a replay file, or is cut short.
    #[error("not a delayrl replay file (or cut short): {0}")]
    Format(String),
    /// Its buffer holds steps of another width than this run's.
    #[error(
        "it holds a buffer of {file:?} (capacity, obs, action) where this run has {run:?}: not this run's replay"
    )]
    Shape {
        /// (capacity, obs_dim, action_dim) in the file.
        file: (u64, u64, u64),
        /// The same of this run.
        run: (u64, u64, u64),
    },
}

/// The first bytes of a replay file (`replay.bin` in a checkpoint).
const REPLAY_MAGIC: &[u8; 8] = b"DRLRPL01";

/// Writes `xs` as `N`-byte little-endian items (`to`: the type's `to_le_bytes`), in
/// chunks. The files of a checkpoint that are not safetensors use it (the replay, the
/// actor log).
pub(crate) fn put_le<T: Copy, const N: usize>(
    w: &mut impl std::io::Write,
    xs: &[T],
    to: fn(T) -> [u8; N],
) -> std::io::Result<()> {
    for chunk in xs.chunks(65536 / N) {
        let bytes: Vec<u8> = chunk.iter().flat_map(|x| to(*x)).collect();
        w.write_all(&bytes)?;
    }
    Ok(())
}

/// Reads `N`-byte little-endian items into `out` (its length says how many): the
/// reverse of [`put_le`].
pub(crate) fn take<const N: usize, T>(
    r: &mut impl std::io::Read,
    out: &mut [T],
    from: fn([u8; N]) -> T,
) -> Result<(), ReplayFileError> {
    let mut buf = vec![0u8; 8192 * N];
    for chunk in out.chunks_mut(8192) {
        let bytes = &mut buf[..chunk.len() * N];
        r.read_exact(bytes)
            .map_err(|e| ReplayFileError::Format(e.to_string()))?;
        for (x, b) in chunk.iter_mut().zip(bytes.chunks_exact(N)) {
            let mut a = [0u8; N];
            a.copy_from_slice(b);
            *x = from(a);
        }
    }
    Ok(())
}

impl Replay {
    /// Writes the buffer (its shape, the stored slots, the open episodes' tails) so
    /// that [`Replay::read_from`] restores it exactly: what it samples next is what
    /// this one would have sampled.
    pub fn write_to(&self, w: &mut impl std::io::Write) -> std::io::Result<()> {
        let (n, d, a) = (self.len(), self.cfg.obs_dim, self.cfg.action_dim);
        w.write_all(REPLAY_MAGIC)?;
        let mut tails: Vec<(EpisodeKey, u64)> = self.tails.iter().map(|(k, s)| (*k, *s)).collect();
        tails.sort();
        put_le(
            w,
            &[
                self.cfg.capacity as u64,
                d as u64,
                a as u64,
                self.inserted,
                tails.len() as u64,
            ],
            u64::to_le_bytes,
        )?;
        put_le(w, &self.obs[..n * d], f32::to_le_bytes)?;
        put_le(w, &self.action[..n * a], f32::to_le_bytes)?;
        put_le(w, &self.reward[..n], f32::to_le_bytes)?;
        put_le(w, &self.delay[..n], u16::to_le_bytes)?;
        w.write_all(&self.flags[..n])?;
        for links in [&self.seq, &self.prev, &self.next, &self.first] {
            put_le(w, &links[..n], u64::to_le_bytes)?;
        }
        for (k, seq) in tails {
            put_le(
                w,
                &[
                    u64::from(k.actor_id),
                    u64::from(k.env_id),
                    k.episode_id,
                    seq,
                ],
                u64::to_le_bytes,
            )?;
        }
        Ok(())
    }

    /// Replaces the contents with a buffer [`Replay::write_to`] wrote; the shapes must
    /// agree. On an error the buffer is left empty.
    pub fn read_from(&mut self, r: &mut impl std::io::Read) -> Result<(), ReplayFileError> {
        self.forget_all();
        let read = self.read_inner(r);
        if read.is_err() {
            self.forget_all();
        }
        read
    }

    /// Empties the buffer (every slot dead, no open episode).
    fn forget_all(&mut self) {
        self.inserted = 0;
        self.tails.clear();
        self.seq.fill(NONE);
    }

    fn read_inner(&mut self, r: &mut impl std::io::Read) -> Result<(), ReplayFileError> {
        let mut magic = [0u8; 8];
        r.read_exact(&mut magic)
            .map_err(|e| ReplayFileError::Format(e.to_string()))?;
        if &magic != REPLAY_MAGIC {
            return Err(ReplayFileError::Format("wrong magic bytes".into()));
        }
        let mut head = [0u64; 5];
        take(r, &mut head, u64::from_le_bytes)?;
        let [capacity, d, a, inserted, tails] = head;
        let run = (
            self.cfg.capacity as u64,
            self.cfg.obs_dim as u64,
            self.cfg.action_dim as u64,
        );
        // A buffer of another capacity (a run resumed with another budget, which its
        // buffer follows) is laid out again: every slot goes where its sequence number
        // puts it in this one, and a smaller one keeps the newest steps.
        if (d, a) != (run.1, run.2) || capacity == 0 {
            return Err(ReplayFileError::Shape {
                file: (capacity, d, a),
                run,
            });
        }
        let n = inserted.min(capacity) as usize;
        if tails > n as u64 {
            return Err(ReplayFileError::Format(format!(
                "{tails} open episodes in a buffer of {n} steps"
            )));
        }
        let (d, a) = (d as usize, a as usize);
        let mut obs = vec![0f32; n * d];
        let mut action = vec![0f32; n * a];
        let mut reward = vec![0f32; n];
        let mut delay = vec![0u16; n];
        let mut flags = vec![0u8; n];
        let mut links = [vec![0u64; n], vec![0u64; n], vec![0u64; n], vec![0u64; n]];
        take(r, &mut obs, f32::from_le_bytes)?;
        take(r, &mut action, f32::from_le_bytes)?;
        take(r, &mut reward, f32::from_le_bytes)?;
        take(r, &mut delay, u16::from_le_bytes)?;
        take(r, &mut flags, u8::from_le_bytes)?;
        for l in &mut links {
            take(r, l, u64::from_le_bytes)?;
        }
        let [seq, prev, next, first] = links;
        let oldest_kept = inserted.saturating_sub(run.0);
        for i in 0..n {
            if seq[i] == NONE || seq[i] < oldest_kept {
                continue;
            }
            if seq[i] >= inserted || (seq[i] % capacity) as usize != i {
                return Err(ReplayFileError::Format(format!(
                    "slot {i} holds step {} of {inserted}",
                    seq[i]
                )));
            }
            let j = self.slot(seq[i]);
            self.obs[j * d..(j + 1) * d].copy_from_slice(&obs[i * d..(i + 1) * d]);
            self.action[j * a..(j + 1) * a].copy_from_slice(&action[i * a..(i + 1) * a]);
            self.reward[j] = reward[i];
            self.delay[j] = delay[i];
            self.flags[j] = flags[i];
            self.seq[j] = seq[i];
            self.prev[j] = prev[i];
            self.next[j] = next[i];
            self.first[j] = first[i];
        }
        for _ in 0..tails {
            let mut t = [0u64; 4];
            take(r, &mut t, u64::from_le_bytes)?;
            let key = EpisodeKey {
                actor_id: u32::try_from(t[0])
                    .map_err(|e| ReplayFileError::Format(e.to_string()))?,
                env_id: u32::try_from(t[1]).map_err(|e| ReplayFileError::Format(e.to_string()))?,
                episode_id: t[2],
            };
            self.tails.insert(key, t[3]);
        }
        let mut rest = [0u8; 1];
        if r.read(&mut rest)? != 0 {
            return Err(ReplayFileError::Format("bytes after the end".into()));
        }
        self.inserted = inserted;
        Ok(())
    }
}

/// Lengths of a batch's vectors, to roll back a half-built row.
#[derive(Debug, Clone, Copy)]
struct Lengths([usize; 8]);

impl Batch {
    /// Empties every column, keeping the allocations.
    pub fn clear(&mut self) {
        self.size = 0;
        for v in self.parts() {
            v.clear();
        }
        for v in [
            &mut self.state,
            &mut self.next_state,
            &mut self.delay,
            &mut self.next_delay,
            &mut self.action,
            &mut self.reward,
            &mut self.terminated,
        ] {
            v.clear();
        }
    }

    fn parts(&mut self) -> [&mut Vec<f32>; 8] {
        [
            &mut self.seen,
            &mut self.next_seen,
            &mut self.history,
            &mut self.next_history,
            &mut self.window_seen,
            &mut self.window_actions,
            &mut self.next_window_seen,
            &mut self.next_window_actions,
        ]
    }

    fn clone_lengths(&mut self) -> Lengths {
        Lengths(self.parts().map(|v| v.len()))
    }

    fn truncate_to(&mut self, mark: Lengths) {
        for (v, len) in self.parts().into_iter().zip(mark.0) {
            v.truncate(len);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn key(episode_id: u64) -> EpisodeKey {
        EpisodeKey {
            actor_id: 0,
            env_id: 0,
            episode_id,
        }
    }

    /// Episode `e` of `len` steps: state `[100e + j]`, action `[j + 0.5]`, reward `j`.
    fn episode(e: u64, len: u64, delay: u32) -> Vec<ReconciledStep> {
        (0..=len)
            .map(|j| ReconciledStep {
                key: key(e),
                step: j,
                state: vec![(100 * e + j) as f64],
                delay: delay.min(j as u32 + 1),
                action: (j < len).then(|| vec![j as f64 + 0.5]),
                reward: j as f64,
                terminated: j + 1 == len,
                truncated: false,
                policy_version: 0,
            })
            .collect()
    }

    fn cfg(
        capacity: usize,
        history: usize,
        action_delay: usize,
        start: StartPolicy,
    ) -> ReplayConfig {
        ReplayConfig {
            capacity,
            obs_dim: 1,
            action_dim: 1,
            history,
            action_delay,
            window: 0,
            start,
        }
    }

    #[test]
    fn windows_pair_each_seen_state_with_the_action_before_it() {
        let mut r = Replay::new(ReplayConfig {
            window: 3,
            ..cfg(100, 0, 0, StartPolicy::RepeatFirst)
        });
        for s in episode(0, 5, 1) {
            r.insert(&s);
        }
        // Decision 3, δ = 1: window k = 1..=3 → õ = (s_0, s_1, s_2), a_{k−1} = (a_0, a_1, a_2).
        let b = r.row(3).expect("sampleable");
        assert_eq!(b.window_seen, [0.0, 1.0, 2.0]);
        assert_eq!(b.window_actions, [0.5, 1.5, 2.5]);
        assert_eq!(b.next_window_seen, [1.0, 2.0, 3.0]);
        assert_eq!(b.next_window_actions, [1.5, 2.5, 3.5]);
        // Decision 1: padded with the start view (s_0) and zero actions.
        let b = r.row(1).expect("sampleable");
        assert_eq!(b.window_seen, [0.0, 0.0, 0.0]);
        assert_eq!(b.window_actions, [0.0, 0.0, 0.5]);
    }

    #[test]
    fn rows_rebuild_the_augmented_inputs() {
        let mut r = Replay::new(cfg(100, 2, 0, StartPolicy::RepeatFirst));
        for s in episode(0, 5, 2) {
            r.insert(&s);
        }
        // Decision 3: õ_3 = s_1, history (a_1, a_2), next õ_4 = s_2, next history (a_2, a_3).
        let b = r.row(3).expect("sampleable");
        assert_eq!(b.state, [3.0]);
        assert_eq!(b.next_state, [4.0]);
        assert_eq!(b.seen, [1.0]);
        assert_eq!(b.next_seen, [2.0]);
        assert_eq!(b.history, [1.5, 2.5]);
        assert_eq!(b.next_history, [2.5, 3.5]);
        assert_eq!((b.action[0], b.reward[0], b.terminated[0]), (3.5, 3.0, 0.0));
        // Decision 0: δ_0 = 1 > 0, the start policy (s_0) and zero history.
        let b = r.row(0).expect("sampleable");
        assert_eq!(
            (b.seen[0], b.history.as_slice()),
            (0.0, [0.0, 0.0].as_slice())
        );
        // Decision 4 leads to the terminal s_5; the final step itself is no decision.
        assert_eq!(r.row(4).expect("sampleable").terminated, [1.0]);
        assert!(r.row(5).is_none());
    }

    #[test]
    fn action_delay_pairs_the_action_with_the_state_it_acts_on() {
        let mut r = Replay::new(cfg(100, 1, 2, StartPolicy::Zeros));
        for s in episode(0, 6, 0) {
            r.insert(&s);
        }
        let b = r.row(1).expect("sampleable");
        assert_eq!(
            (b.action[0], b.state[0], b.next_state[0], b.reward[0]),
            (1.5, 3.0, 4.0, 3.0)
        );
        assert!(
            r.row(4).is_none(),
            "a_4 would act at s_6, the end: never applied"
        );
        assert!(r.row(3).is_some());
    }

    #[test]
    fn samples_never_cross_episodes_or_dead_slots() {
        let mut r = Replay::new(cfg(25, 3, 0, StartPolicy::Zeros));
        // Interleave two envs' episodes and wrap the ring several times.
        let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
        let mut checked = 0;
        for e in 0..20u64 {
            let mut a = episode(2 * e, 4 + e % 5, 1);
            let mut b = episode(2 * e + 1, 3 + e % 3, 2);
            for s in &mut b {
                s.key.env_id = 1;
            }
            while !a.is_empty() || !b.is_empty() {
                let pick_a = !a.is_empty() && (b.is_empty() || rng.random_bool(0.5));
                let s = if pick_a { a.remove(0) } else { b.remove(0) };
                r.insert(&s);
            }
            if let Some(batch) = r.sample(64, &mut rng) {
                checked += batch.size;
                for i in 0..batch.size {
                    // States encode 100·episode + step: the next state is one step on,
                    // the seen state of the same episode, never newer than the state.
                    let (s, n, o) = (batch.state[i], batch.next_state[i], batch.seen[i]);
                    assert_eq!(n, s + 1.0);
                    assert!(o == 0.0 || ((o / 100.0).floor() == (s / 100.0).floor() && o <= s));
                    // History actions are j + 0.5 for earlier steps of the same episode.
                    let hist = &batch.history[i * 3..(i + 1) * 3];
                    let step = s % 100.0;
                    for (k, h) in hist.iter().enumerate() {
                        let j = step - 3.0 + k as f32;
                        let expected = if j >= 0.0 { j + 0.5 } else { 0.0 };
                        assert_eq!(*h, expected, "history {hist:?} at step {step}");
                    }
                }
            }
        }
        assert_eq!(r.len(), 25);
        assert!(checked >= 64 * 15, "sampled {checked} rows");
    }

    #[test]
    fn a_written_buffer_reads_back_and_samples_the_same() {
        let mut a = Replay::new(cfg(10, 1, 0, StartPolicy::RepeatFirst));
        for s in episode(1, 7, 1).into_iter().chain(episode(2, 9, 2)) {
            a.insert(&s);
        }
        // An open episode: its tail must survive so its next step links on.
        for s in episode(3, 5, 0).into_iter().take(3) {
            a.insert(&s);
        }
        let mut file = Vec::new();
        a.write_to(&mut file).expect("write");
        let mut b = Replay::new(cfg(10, 1, 0, StartPolicy::RepeatFirst));
        b.read_from(&mut file.as_slice()).expect("read");
        assert_eq!(b.inserted(), a.inserted());
        let next = episode(3, 5, 0)[3].clone();
        a.insert(&next);
        b.insert(&next);
        for seq in 0..a.inserted() {
            assert_eq!(a.row(seq), b.row(seq), "row {seq}");
        }
        let (mut ra, mut rb) = (
            rand_pcg::Pcg64::seed_from_u64(3),
            rand_pcg::Pcg64::seed_from_u64(3),
        );
        assert_eq!(a.sample(4, &mut ra), b.sample(4, &mut rb));
        // Into a larger buffer (a continued run's): the live slots move, the same
        // rows come out.
        let mut big = Replay::new(cfg(25, 1, 0, StartPolicy::RepeatFirst));
        let mut small = Replay::new(cfg(10, 1, 0, StartPolicy::RepeatFirst));
        small.read_from(&mut file.as_slice()).expect("read");
        big.read_from(&mut file.as_slice()).expect("read larger");
        for seq in 0..small.inserted() {
            assert_eq!(big.row(seq), small.row(seq), "row {seq}");
        }
        // A smaller one keeps the newest steps.
        let mut tiny = Replay::new(cfg(4, 1, 0, StartPolicy::RepeatFirst));
        tiny.read_from(&mut file.as_slice()).expect("read smaller");
        assert_eq!(tiny.len(), 4);
        let newest = small.inserted() - 2;
        assert!(small.row(newest).is_some());
        assert_eq!(tiny.row(newest), small.row(newest));
        assert!(tiny.row(newest - 4).is_none(), "older steps are gone");
        // Another width, a cut file, junk: refused, and the buffer is left empty.
        let mut c = Replay::new(ReplayConfig {
            obs_dim: 2,
            ..cfg(10, 1, 0, StartPolicy::RepeatFirst)
        });
        let e = c.read_from(&mut file.as_slice()).expect_err("shape");
        assert!(e.to_string().contains("not this run's replay"), "{e}");
        assert!(c.is_empty());
        let e = b.read_from(&mut &file[..file.len() - 3]).expect_err("cut");
        assert!(e.to_string().contains("cut short"), "{e}");
        assert!(b.is_empty());
        assert!(b.read_from(&mut &b"not a replay"[..]).is_err());
    }

    #[test]
    fn bytes_per_step_for_humanoid() {
        let bytes = Replay::bytes_per_step(376, 17);
        assert_eq!(bytes, 1504 + 68 + 39);
        assert!(
            bytes * 1_000_000 < 2 * 1024 * 1024 * 1024,
            "1M Humanoid steps fit in 2 GiB"
        );
    }
}
