//! `Act` sessions: a remote controller sends the packets that arrived at each of its
//! steps; the session keeps what an actor keeps for one env (an
//! [`AgentMemory`]: the newest packet as `õ_t`, its age `δ_t`, the last `H` actions,
//! the sequence window) and answers the augmented policy's action. The controller needs
//! no network code of its own, and its policy reads what an actor's would.

use std::sync::Arc;

use delayrl_actor::policy::SnapshotPolicy;
use delayrl_actor::{AgentMemory, Policy, PolicyInputs};
use delayrl_common::transport::PolicyStore;
use delayrl_common::transport::grpc::ActSession;
use delayrl_proto::v1;
use tonic::Status;

/// One controller's session.
#[derive(Debug)]
pub struct Session {
    policy: SnapshotPolicy,
    store: Arc<PolicyStore>,
    follow: bool,
    deterministic: bool,
    memory: AgentMemory,
    inputs: PolicyInputs,
    /// Its place among the learner's open sessions (freed on drop).
    _slot: Option<super::SessionSlot>,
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
        let spec = policy.spec();
        let memory = AgentMemory::new(spec.lens(), spec.obs_dim, spec.action_dim, spec.max_delay);
        Self {
            policy,
            store,
            follow,
            deterministic,
            memory,
            inputs: PolicyInputs::default(),
            _slot: None,
        }
    }

    /// The session holding `slot` (freed with the session).
    pub(crate) fn holding(mut self, slot: super::SessionSlot) -> Self {
        self._slot = Some(slot);
        self
    }
}

impl ActSession for Session {
    fn act(&mut self, o: &v1::ActObservation) -> Result<v1::ActResponse, Status> {
        let bad = |m: String| Err(Status::invalid_argument(m));
        let obs_dim = self.policy.spec().obs_dim;
        for (j, p) in o.packets.iter().enumerate() {
            if p.obs.len() != obs_dim {
                return bad(format!(
                    "packets[{j}].obs: width {}, the policy's env has {obs_dim}",
                    p.obs.len(),
                ));
            }
            if let Some(i) = delayrl_common::wire::first_not_f32(&p.obs) {
                return bad(format!(
                    "packets[{j}].obs[{i}] = {:e} is not a finite f32",
                    p.obs[i]
                ));
            }
            if p.origin_step > o.step {
                return bad(format!(
                    "packets[{j}].origin_step {} is after step {}",
                    p.origin_step, o.step
                ));
            }
        }
        if !o.first_obs.is_empty() {
            if !o.episode_start {
                return bad("first_obs is only read with episode_start".into());
            }
            if o.first_obs.len() != obs_dim {
                return bad(format!(
                    "first_obs: width {}, the policy's env has {obs_dim}",
                    o.first_obs.len()
                ));
            }
            if let Some(i) = delayrl_common::wire::first_not_f32(&o.first_obs) {
                return bad(format!(
                    "first_obs[{i}] = {:e} is not a finite f32",
                    o.first_obs[i]
                ));
            }
        }
        if o.episode_start {
            if o.step != 0 {
                return bad(format!("an episode starts at step 0, not {}", o.step));
            }
            let first = if o.first_obs.is_empty() {
                o.packets
                    .iter()
                    .min_by_key(|p| p.origin_step)
                    .map(|p| p.obs.as_slice())
            } else {
                Some(o.first_obs.as_slice())
            };
            self.memory.begin(first);
        }
        match self.memory.step() {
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
        self.memory
            .receive(o.packets.iter().map(|p| (p.origin_step, p.obs.as_slice())));
        self.inputs.clear();
        self.memory.inputs_into(&mut self.inputs);
        let action = self.policy.act(&self.inputs, self.deterministic);
        self.memory.acted(&action);
        Ok(v1::ActResponse {
            step: o.step,
            action,
            policy_version: self.policy.version(),
            delay: self.memory.delay(),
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

    /// A controller that sends an `Act` session the packets its env delivered (and
    /// `s_0` as the start view) gets the actions, and the delays, the learner's own
    /// actor component acted with: every method, fixed and unfixed delays.
    #[test]
    fn a_session_fed_the_packets_acts_like_the_actor() {
        for (method, delay) in Method::ALL
            .into_iter()
            .flat_map(|m| ["fixed", "unfixed"].map(move |d| (m, d)))
        {
            let mut cfg = TrainConfig::from_toml(&format!(
                "[agent]\nhidden = [16, 16]\nwindow = 3\n[env]\nid = \"InvertedPendulum-v4\"\ndelay = {{ kind = \"{delay}\", max = 3 }}\n"
            ))
            .expect("config");
            cfg.agent.method = method;
            let mut agent = build_agent(&cfg).expect("agent");
            let snap = snapshot(
                &agent,
                &cfg,
                SnapshotMeta {
                    run_id: "t",
                    version: 1,
                    env_steps: 0,
                    warmup: false,
                },
            );
            let store = Arc::new(PolicyStore::default());
            let policy = SnapshotPolicy::from_snapshot(&snap, 0).expect("policy");
            // The fast path (MLP actors: products on row-major buffers, both sides the
            // same calls) agrees bit for bit; the libtorch path to float rounding.
            let fast = policy.fast();
            assert_eq!(fast, agent.fast_act(), "{method}: both sides take one path");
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
                let start = r.step == 0;
                episodes += usize::from(start);
                let got = session
                    .act(&v1::ActObservation {
                        step: r.step,
                        packets: r.packets.iter().map(v1::Packet::from).collect(),
                        episode_start: start,
                        // Under repeat-first the start view is s_0.
                        first_obs: if start {
                            start_view.clone()
                        } else {
                            Vec::new()
                        },
                    })
                    .expect("act");
                let at = format!("{method} {delay} at step {}", r.step);
                let want = r.action.clone().expect("a decision record has its action");
                if fast {
                    assert_eq!(got.action, want, "{at}");
                } else {
                    // Through libtorch both sides call Intel MKL, whose default mode
                    // may pick kernels by the buffers' alignment: on some CPUs (AMD
                    // EPYC, 2026-12-20) the two forwards part in the last bit.
                    assert_eq!(got.action.len(), want.len(), "{at}");
                    for (g, w) in got.action.iter().zip(&want) {
                        assert!((g - w).abs() <= 1e-5 * w.abs().max(1.0), "{at}: {g} vs {w}");
                    }
                }
                assert_eq!(got.delay, r.delay, "{at}");
            }
            assert_eq!(records.len(), 150);
            assert!(episodes > 1, "{method}: the test crosses an episode start");
        }
    }

    #[test]
    fn bad_observations_are_refused_and_the_session_goes_on() {
        let cfg = TrainConfig::from_toml(
            "[agent]\nhidden = [16, 16]\n[env]\nid = \"InvertedPendulum-v4\"\ndelay = { kind = \"fixed\", max = 1 }\n",
        )
        .expect("config");
        let agent = build_agent(&cfg).expect("agent");
        let meta = SnapshotMeta {
            run_id: "t",
            version: 1,
            env_steps: 0,
            warmup: false,
        };
        let policy =
            SnapshotPolicy::from_snapshot(&snapshot(&agent, &cfg, meta), 0).expect("policy");
        let mut session = Session::new(policy, Arc::new(PolicyStore::default()), false, true);
        let obs = |step: u64, start: bool, first_obs: Vec<f64>, packets: Vec<v1::Packet>| {
            v1::ActObservation {
                step,
                packets,
                episode_start: start,
                first_obs,
            }
        };
        let packet = |origin_step: u64, obs: Vec<f64>| v1::Packet {
            origin_step,
            sensed_at_ns: 0,
            obs,
            reward: 0.0,
        };
        for (bad, needle) in [
            (obs(0, false, vec![], vec![]), "episode_start"),
            (obs(0, true, vec![0.0; 3], vec![]), "first_obs: width 3"),
            (
                obs(0, true, vec![f64::NAN; 4], vec![]),
                "first_obs[0] = NaN is not a finite f32",
            ),
            // A fuzz find: finite as f64, infinite as the network's f32.
            (
                obs(0, true, vec![], vec![packet(0, vec![1e300; 4])]),
                "packets[0].obs[0] = 1e300 is not a finite f32",
            ),
            (obs(1, true, vec![], vec![]), "starts at step 0"),
            (
                obs(0, true, vec![], vec![packet(1, vec![0.0; 4])]),
                "after step 0",
            ),
        ] {
            let e = session.act(&bad).expect_err(needle);
            assert_eq!(e.code(), tonic::Code::InvalidArgument);
            assert!(e.message().contains(needle), "{}", e.message());
        }
        let first = session
            .act(&obs(0, true, vec![0.1; 4], vec![]))
            .expect("a good start after refusals");
        assert_eq!(first.delay, 1);
        let e = session
            .act(&obs(5, false, vec![], vec![]))
            .expect_err("order");
        assert!(
            e.message().contains("out of order (expected 1)"),
            "{}",
            e.message()
        );
        let second = session
            .act(&obs(1, false, vec![], vec![packet(0, vec![0.1; 4])]))
            .expect("in order");
        assert_eq!((second.step, second.delay), (1, 1));
    }
}
