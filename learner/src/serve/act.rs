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
        // δ_t = t − origin of the newest packet; T before the first one (as the
        // simulator reports it), never above T.
        let delay = self
            .origin
            .map_or(u64::from(self.max_delay), |origin| o.step - origin)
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::TrainConfig;
    use crate::method::Method;
    use crate::snapshot::{SnapshotMeta, snapshot};
    use crate::train::build_agent;
    use delayrl_actor::Actor;

    /// A controller that sends an `Act` session the packets its env delivered gets the
    /// actions the learner's own actor component would have taken.
    #[test]
    fn a_session_fed_the_packets_acts_like_the_actor() {
        for method in Method::ALL {
            if method == Method::DelayAware {
                // Its input includes δ, which the session knows only from packets: it
                // differs from the simulator's in the first T steps (before packet 0).
                continue;
            }
            let mut cfg = TrainConfig::from_toml(
                "[agent]\nhidden = [16, 16]\nwindow = 3\n[env]\nid = \"InvertedPendulum-v4\"\ndelay = { kind = \"fixed\", max = 2 }\n",
            )
            .expect("config");
            cfg.agent.method = method;
            let mut agent = build_agent(&cfg).expect("agent");
            let env = cfg.env.build(0).expect("env");
            let snap = snapshot(
                &agent,
                &cfg,
                SnapshotMeta {
                    run_id: "t",
                    version: 1,
                    env_steps: 0,
                    warmup: false,
                    action_space: env.action_space(),
                    obs_dim: env.observation_space().dim(),
                },
            );
            let store = Arc::new(PolicyStore::default());
            let policy = SnapshotPolicy::from_snapshot(&snap, 0).expect("policy");
            let mut session = Session::new(policy, store, false, true);
            let mut actor =
                Actor::new(0, &cfg.env, 1, 3, cfg.history_len(), cfg.window_len()).expect("actor");
            // The actor component acts; its records say what arrived at each step.
            let mut records = Vec::new();
            let mut starts = Vec::new();
            for _ in 0..150 {
                let inputs = actor.inputs();
                // One env: one decision record per step, seen with these inputs.
                starts.push(inputs.obs.clone());
                let a = agent.act(&inputs, true);
                let out = actor.step(&a, 1).expect("step");
                records.extend(out.records.into_iter().filter(|r| !r.is_final()));
            }
            let mut episodes = 0;
            for (r, start_view) in records.iter().zip(&starts) {
                let mut wire: Vec<v1::Packet> = r.packets.iter().map(v1::Packet::from).collect();
                if r.step == 0 {
                    episodes += 1;
                    if wire.is_empty() {
                        // The start view the env shows before packet 0 arrives.
                        wire.push(v1::Packet {
                            origin_step: 0,
                            sensed_at_ns: 0,
                            obs: start_view.clone(),
                            reward: 0.0,
                        });
                    }
                }
                let got = session
                    .act(&v1::ActObservation {
                        step: r.step,
                        packets: wire,
                        episode_start: r.step == 0,
                    })
                    .expect("act");
                assert_eq!(
                    Some(got.action),
                    r.action.clone(),
                    "{method} at step {}",
                    r.step
                );
            }
            assert_eq!(records.len(), 150);
            assert!(episodes > 1, "{method}: the test crosses an episode start");
        }
    }
}
