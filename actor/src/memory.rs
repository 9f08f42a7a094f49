//! What one agent remembers between its decisions, and the policy inputs it builds from
//! that: the one implementation behind an actor's envs and the learner's `Act` sessions,
//! so a policy acts on the same inputs wherever it runs.
//!
//! An [`AgentMemory`] is fed what a deployed agent knows: the start view (what the
//! start policy shows before any packet), the packets that arrive at each step, and the
//! actions it took. From them it keeps
//! - `õ_t`, the newest packet's observation (the start view until one arrives), and
//!   `δ_t = t − origin(õ_t)`, capped at the delay bound `T` (`T` before the first
//!   packet: the start view has no age). Packets never overtake under the delay model,
//!   so this is the simulator's `δ_t` wherever a packet has arrived; in the start region
//!   of an `unfixed` delay, where the simulator's walk may already be below `T`, it is
//!   `T`, and the records an actor sends carry that same value, so training rebuilds
//!   exactly the inputs acting saw;
//! - the last `max(H, W)` actions (zeros before the episode's first), for the
//!   augmented input and the sequence window;
//! - the last `W` values of `õ`, padded with the start view, for the sequence window.

use std::collections::VecDeque;

use delayrl_common::delay::StartPolicy;

use crate::PolicyInputs;

/// How much of the past an agent's inputs hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Lens {
    /// `H`: actions in the augmented input.
    pub history: usize,
    /// `W`: steps of the `(õ_i, a_{i−1})` window (0: no window).
    pub window: usize,
    /// The env's start policy (what `õ` is, and pads the window, before any packet).
    pub start: StartPolicy,
}

/// One agent's memory of its episode (see the module docs).
#[derive(Debug, Clone)]
pub struct AgentMemory {
    lens: Lens,
    obs_dim: usize,
    action_dim: usize,
    max_delay: u32,
    /// The step of the next decision (`None`: no episode started).
    t: Option<u64>,
    obs: Vec<f64>,
    origin: Option<u64>,
    delay: u32,
    /// The last `max(H, W)` actions, oldest first.
    actions: VecDeque<Vec<f64>>,
    /// The last `W` values of `õ`, oldest first.
    seen: VecDeque<Vec<f64>>,
}

impl AgentMemory {
    /// A memory for observations of `obs_dim`, actions of `action_dim` and delays
    /// bounded by `max_delay` (`T`); no episode has started.
    pub fn new(lens: Lens, obs_dim: usize, action_dim: usize, max_delay: u32) -> Self {
        Self {
            lens,
            obs_dim,
            action_dim,
            max_delay,
            t: None,
            obs: Vec::new(),
            origin: None,
            delay: max_delay,
            actions: VecDeque::new(),
            seen: VecDeque::new(),
        }
    }

    /// How much of the past the inputs hold.
    pub fn lens(&self) -> Lens {
        self.lens
    }

    /// Starts an episode at step 0. `first_obs` is `s_0` where the agent knows it (the
    /// simulator; a controller that sends it): the start view is `s_0` under
    /// `repeat-first`, zeros under `zeros` or when `s_0` is not known.
    pub fn begin(&mut self, first_obs: Option<&[f64]>) {
        let view = match (self.lens.start, first_obs) {
            (StartPolicy::RepeatFirst, Some(obs)) => obs.to_vec(),
            _ => vec![0.0; self.obs_dim],
        };
        self.t = Some(0);
        self.origin = None;
        self.delay = self.max_delay;
        self.actions = std::iter::repeat_n(
            vec![0.0; self.action_dim],
            self.lens.history.max(self.lens.window),
        )
        .collect();
        self.seen = std::iter::repeat_n(view.clone(), self.lens.window.saturating_sub(1)).collect();
        self.obs = view;
    }

    /// The step of the next decision (`None` before [`AgentMemory::begin`]).
    pub fn step(&self) -> Option<u64> {
        self.t
    }

    /// Takes the packets `(origin_step, obs)` that arrived at the current step (any
    /// order; ones older than the newest held are kept out of `õ`), and updates `õ_t`,
    /// `δ_t` and the window. Call once per decision, before [`AgentMemory::inputs_into`].
    pub fn receive<'a>(&mut self, packets: impl IntoIterator<Item = (u64, &'a [f64])>) {
        let t = self.t.unwrap_or(0);
        let newest = packets
            .into_iter()
            .filter(|(origin, _)| self.origin.is_none_or(|held| *origin > held))
            .max_by_key(|(origin, _)| *origin);
        if let Some((origin, obs)) = newest {
            self.obs.clear();
            self.obs.extend_from_slice(obs);
            self.origin = Some(origin);
        }
        self.delay = self
            .origin
            .map_or(u64::from(self.max_delay), |origin| t.saturating_sub(origin))
            .min(u64::from(self.max_delay)) as u32;
        if self.lens.window > 0 {
            if self.seen.len() == self.lens.window {
                self.seen.pop_front();
            }
            self.seen.push_back(self.obs.clone());
        }
    }

    /// `õ_t`.
    pub fn obs(&self) -> &[f64] {
        &self.obs
    }

    /// `δ_t`.
    pub fn delay(&self) -> u32 {
        self.delay
    }

    /// Appends this agent's row of the policy inputs (`õ_t`, `δ_t`, the last `H`
    /// actions, the window) to `inputs` and counts it.
    pub fn inputs_into(&self, inputs: &mut PolicyInputs) {
        let (h, w) = (self.lens.history, self.lens.window);
        let n = self.actions.len();
        inputs.num_envs += 1;
        inputs.obs.extend_from_slice(&self.obs);
        inputs.delay.push(self.delay);
        for action in self.actions.range(n - h..) {
            inputs.history.extend_from_slice(action);
        }
        for action in self.actions.range(n - w..) {
            inputs.window_actions.extend_from_slice(action);
        }
        for seen in &self.seen {
            inputs.window_seen.extend_from_slice(seen);
        }
    }

    /// Records the action taken at the current step; the next decision is at `t + 1`.
    pub fn acted(&mut self, action: &[f64]) {
        if let Some(mut slot) = self.actions.pop_front() {
            slot.copy_from_slice(action);
            self.actions.push_back(slot);
        }
        self.t = self.t.map(|t| t + 1);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn memory(history: usize, window: usize, start: StartPolicy) -> AgentMemory {
        AgentMemory::new(
            Lens {
                history,
                window,
                start,
            },
            2,
            1,
            2,
        )
    }

    fn inputs(m: &AgentMemory) -> PolicyInputs {
        let mut x = PolicyInputs::default();
        m.inputs_into(&mut x);
        x
    }

    #[test]
    fn the_start_view_has_the_delay_bound_and_packets_set_the_age() {
        let mut m = memory(2, 3, StartPolicy::RepeatFirst);
        m.begin(Some(&[1.0, 1.0]));
        m.receive([]);
        assert_eq!((m.obs(), m.delay()), (&[1.0, 1.0][..], 2));
        m.acted(&[0.5]);
        m.receive([]);
        m.acted(&[0.6]);
        // Step 2: packet 0 arrives (δ = 2), then packets 1 and 2 at step 3 (δ = 1).
        m.receive([(0, &[0.0, 0.0][..])]);
        assert_eq!((m.obs(), m.delay()), (&[0.0, 0.0][..], 2));
        m.acted(&[0.7]);
        m.receive([(2, &[2.0, 2.0][..]), (1, &[9.0, 9.0][..])]);
        assert_eq!((m.obs(), m.delay()), (&[2.0, 2.0][..], 1));
        // An older packet arriving late does not replace the newest.
        m.acted(&[0.8]);
        m.receive([(1, &[9.0, 9.0][..])]);
        assert_eq!((m.obs(), m.delay()), (&[2.0, 2.0][..], 2));
        let x = inputs(&m);
        assert_eq!(x.num_envs, 1);
        assert_eq!(x.history, [0.7, 0.8]);
        assert_eq!(x.window_actions, [0.6, 0.7, 0.8]);
        assert_eq!(x.window_seen, [0.0, 0.0, 2.0, 2.0, 2.0, 2.0]);
    }

    #[test]
    fn the_start_policy_pads_the_window() {
        for (start, pad) in [(StartPolicy::RepeatFirst, 3.0), (StartPolicy::Zeros, 0.0)] {
            let mut m = memory(1, 2, start);
            m.begin(Some(&[3.0, 3.0]));
            m.receive([]);
            let x = inputs(&m);
            assert_eq!(x.obs, [pad, pad]);
            assert_eq!(x.window_seen, [pad; 4]);
            assert_eq!((x.history, x.window_actions), (vec![0.0], vec![0.0, 0.0]));
        }
        // Without s_0, repeat-first falls back to zeros.
        let mut m = memory(1, 0, StartPolicy::RepeatFirst);
        m.begin(None);
        m.receive([]);
        assert_eq!(inputs(&m).obs, [0.0, 0.0]);
        assert!(inputs(&m).window_seen.is_empty());
    }

    #[test]
    fn a_new_episode_forgets_the_last() {
        let mut m = memory(2, 0, StartPolicy::Zeros);
        m.begin(None);
        m.receive([(0, &[5.0, 5.0][..])]);
        m.acted(&[1.0]);
        assert_eq!(m.step(), Some(1));
        m.begin(None);
        m.receive([]);
        assert_eq!(m.step(), Some(0));
        assert_eq!((m.obs(), m.delay()), (&[0.0, 0.0][..], 2));
        assert_eq!(inputs(&m).history, [0.0, 0.0]);
    }
}
