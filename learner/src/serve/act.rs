//! `Act` sessions: a remote controller sends the packets that arrived at each of its
//! steps; the session keeps what an actor keeps for one env (the newest packet as
//! `õ_t`, its delay, the last `H` actions, the sequence window) and answers the
//! augmented policy's action. The controller needs no network code of its own.

use std::collections::VecDeque;
use std::sync::Arc;

use delayrl_actor::{Policy, PolicyInputs};
use delayrl_common::delay::StartPolicy;
use delayrl_common::transport::PolicyStore;
use delayrl_common::transport::grpc::ActSession;
use delayrl_proto::v1;
use tonic::Status;

use crate::snapshot::SnapshotPolicy;

/// One controller's session.
#[derive(Debug)]
pub struct Session {
    policy: SnapshotPolicy,
    store: Arc<PolicyStore>,
    follow: bool,
    deterministic: bool,
    obs_dim: usize,
    action_dim: usize,
    history: usize,
    window: usize,
    max_delay: u32,
    start: StartPolicy,
    /// The next step expected (`None`: no episode started).
    next: Option<u64>,
    obs: Vec<f64>,
    origin: Option<u64>,
    actions: VecDeque<Vec<f64>>,
    seen: VecDeque<Vec<f64>>,
}

impl Session {
    /// A session answering with `policy`; `follow`: swap in newer versions as they
    /// are published.
    pub fn new(
        policy: SnapshotPolicy,
        store: Arc<PolicyStore>,
        follow: bool,
        deterministic: bool,
    ) -> Self {
        let cfg = policy.config();
        let probe = cfg.env.build(0).ok();
        let (obs_dim, action_dim) = probe.as_ref().map_or((0, 0), |e| {
            (e.observation_space().dim(), e.action_space().dim())
        });
        Self {
            history: cfg.history_len(),
            window: cfg.window_len(),
            max_delay: cfg.env.delay.max,
            start: cfg.env.start,
            obs_dim,
            action_dim,
            policy,
            store,
            follow,
            deterministic,
            next: None,
            obs: Vec::new(),
            origin: None,
            actions: VecDeque::new(),
            seen: VecDeque::new(),
        }
    }

    fn begin(&mut self, first: Option<&[f64]>) {
        let pad = match (self.start, first) {
            (StartPolicy::RepeatFirst, Some(obs)) => obs.to_vec(),
            _ => vec![0.0; self.obs_dim],
        };
        self.obs = pad.clone();
        self.origin = None;
        self.actions =
            std::iter::repeat_n(vec![0.0; self.action_dim], self.history.max(self.window))
                .collect();
        self.seen = std::iter::repeat_n(pad, self.window.saturating_sub(1)).collect();
        self.next = Some(0);
    }
}

impl ActSession for Session {
    fn act(&mut self, o: &v1::ActObservation) -> Result<v1::ActResponse, Status> {
        let bad = |m: String| Err(Status::invalid_argument(m));
        for (j, p) in o.packets.iter().enumerate() {
            if p.obs.len() != self.obs_dim {
                return bad(format!(
                    "packets[{j}].obs: width {}, the policy's env has {}",
                    p.obs.len(),
                    self.obs_dim
                ));
            }
            if let Some(i) = p.obs.iter().position(|v| !v.is_finite()) {
                return bad(format!("packets[{j}].obs[{i}] is not finite"));
            }
            if p.origin_step > o.step {
                return bad(format!(
                    "packets[{j}].origin_step {} is after step {}",
                    p.origin_step, o.step
                ));
            }
        }
        if o.episode_start {
            if o.step != 0 {
                return bad(format!("an episode starts at step 0, not {}", o.step));
            }
            let first = o.packets.iter().min_by_key(|p| p.origin_step);
            self.begin(first.map(|p| p.obs.as_slice()));
        }
        match self.next {
            None => return bad("the first observation must have episode_start set".into()),
            Some(t) if t != o.step => {
                return bad(format!("step {} out of order (expected {t})", o.step));
            }
            _ => {}
        }
        if self.follow
            && let Some(s) = self
                .store
                .latest()
                .filter(|s| s.version > self.policy.version())
        {
            self.policy
                .swap(&s)
                .map_err(|e| Status::internal(e.to_string()))?;
        }
        if let Some(p) = o
            .packets
            .iter()
            .filter(|p| self.origin.is_none_or(|old| p.origin_step > old))
            .max_by_key(|p| p.origin_step)
        {
            self.obs.clone_from(&p.obs);
            self.origin = Some(p.origin_step);
        }
        let delay = self
            .origin
            .map_or(o.step, |origin| o.step - origin)
            .min(u64::from(self.max_delay)) as u32;
        if self.window > 0 {
            if self.seen.len() == self.window {
                self.seen.pop_front();
            }
            self.seen.push_back(self.obs.clone());
        }
        let n = self.actions.len();
        let mut inputs = PolicyInputs {
            num_envs: 1,
            obs: self.obs.clone(),
            delay: vec![delay],
            ..PolicyInputs::default()
        };
        for a in self.actions.range(n - self.history..) {
            inputs.history.extend_from_slice(a);
        }
        for a in self.actions.range(n - self.window..) {
            inputs.window_actions.extend_from_slice(a);
        }
        for s in &self.seen {
            inputs.window_seen.extend_from_slice(s);
        }
        let action = self.policy.act(&inputs, self.deterministic);
        if let Some(mut slot) = self.actions.pop_front() {
            slot.copy_from_slice(&action);
            self.actions.push_back(slot);
        }
        self.next = Some(o.step + 1);
        Ok(v1::ActResponse {
            step: o.step,
            action,
            policy_version: self.policy.version(),
            delay,
        })
    }
}
