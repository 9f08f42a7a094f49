//! Policy snapshots: the learner's actor network as a `delayrl.v1.PolicySnapshot`
//! (tensors by name, f32 little-endian, with the policy's typed spec and how the run's
//! actor processes run). Decoding them is the actor crate's
//! ([`delayrl_actor::policy::SnapshotPolicy`]), where actor processes and `Act`
//! sessions run them.

use delayrl_actor::policy::encode_tensors;
use delayrl_proto::v1;

use crate::agent::Agent;
use crate::config::TrainConfig;

/// What a snapshot is made of beyond the agent.
#[derive(Debug, Clone, Copy)]
pub struct SnapshotMeta<'a> {
    /// The run id.
    pub run_id: &'a str,
    /// The publication number.
    pub version: u64,
    /// Env steps inserted so far.
    pub env_steps: u64,
    /// Still warming up (actors act at random).
    pub warmup: bool,
}

/// The snapshot of `agent`'s policy in a run configured by `cfg`.
pub fn snapshot(agent: &Agent, cfg: &TrainConfig, meta: SnapshotMeta<'_>) -> v1::PolicySnapshot {
    v1::PolicySnapshot {
        run_id: meta.run_id.to_owned(),
        version: meta.version,
        input: Some(agent.policy_spec().to_proto(Some(&cfg.env))),
        tensors: encode_tensors(agent.policy_params()),
        learner_env_steps: meta.env_steps,
        warmup: meta.warmup,
        run_finished: false,
        actors: Some(v1::ActorSettings {
            num_envs: cfg.run.num_envs,
            batch: cfg.distributed.actor_batch,
            run_seed: cfg.run.seed,
            max_in_flight: cfg.distributed.actor_in_flight,
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::method::{Algo, Method};
    use crate::train::build_agent;
    use delayrl_actor::policy::{PolicySpec, SnapshotError, SnapshotPolicy, TensorProblem};
    use delayrl_actor::{Actor, Policy};
    use delayrl_nn::params::ParamError;

    fn cfg(method: Method, algo: Algo) -> TrainConfig {
        let mut cfg = TrainConfig::from_toml(
            "[agent]\nhidden = [16, 16]\nwindow = 3\n[env]\nid = \"InvertedPendulum-v4\"\ndelay = { kind = \"fixed\", max = 2 }\n",
        )
        .expect("config");
        cfg.agent.method = method;
        cfg.agent.algo = algo;
        cfg
    }

    fn snap_of(agent: &Agent, cfg: &TrainConfig, version: u64) -> v1::PolicySnapshot {
        snapshot(
            agent,
            cfg,
            SnapshotMeta {
                run_id: "t",
                version,
                env_steps: 0,
                warmup: false,
            },
        )
    }

    #[test]
    fn every_method_acts_the_same_from_its_snapshot() {
        for method in Method::ALL {
            for algo in [Algo::Sac, Algo::Td3] {
                let c = cfg(method, algo);
                let mut learner = build_agent(&c).expect("agent");
                let snap = snap_of(&learner, &c, 3);
                // The typed spec is all a client needs, and it round-trips.
                let spec =
                    PolicySpec::from_proto(snap.input.as_ref().expect("spec")).expect("spec");
                assert_eq!(&spec, learner.policy_spec());
                assert_eq!(spec.hidden, [16, 16]);
                let mut remote = SnapshotPolicy::from_snapshot(&snap, 99).expect("policy");
                assert_eq!(remote.version(), 3);
                assert_eq!(
                    remote.fast(),
                    method.sequence_model().is_none(),
                    "{method}: MLP policies act on the fast path"
                );
                let mut actor =
                    Actor::new(0, &c.env, 2, 5, c.history_len(), c.window_len()).expect("actor");
                for t in 0..20 {
                    let inputs = actor.inputs();
                    let want = learner.act(&inputs, true);
                    let got = remote.act(&inputs, true);
                    assert_eq!(got, want, "{method} {algo} at step {t}");
                    actor.step(&want, 3).expect("step");
                }
            }
        }
    }

    #[test]
    fn a_bad_snapshot_is_refused_with_a_typed_error_and_the_old_weights_stay() {
        let c = cfg(Method::AugmentedMlp, Algo::Sac);
        let agent = build_agent(&c).expect("agent");
        let good = snap_of(&agent, &c, 1);
        let mut policy = SnapshotPolicy::from_snapshot(&good, 1).expect("policy");
        let actor = Actor::new(0, &c.env, 1, 5, c.history_len(), 0).expect("actor");
        let before = policy.act(&actor.inputs(), true);
        type Expect = fn(&SnapshotError) -> bool;
        let mut cases: Vec<(v1::PolicySnapshot, Expect)> = Vec::new();
        let mut missing = snap_of(&agent, &c, 2);
        missing.tensors.remove(0);
        cases.push((missing, |e| {
            matches!(e, SnapshotError::Params(ParamError::Missing(_)))
        }));
        let mut extra = snap_of(&agent, &c, 2);
        let mut stray = extra.tensors[0].clone();
        stray.name = "actor/stray".into();
        extra.tensors.push(stray);
        cases.push((
            extra,
            |e| matches!(e, SnapshotError::Params(ParamError::Unknown(n)) if n == "actor/stray"),
        ));
        let mut twice = snap_of(&agent, &c, 2);
        let again = twice.tensors[0].clone();
        twice.tensors.push(again);
        cases.push((twice, |e| {
            matches!(
                e,
                SnapshotError::Tensor {
                    problem: TensorProblem::Duplicate,
                    ..
                }
            )
        }));
        let mut shape = snap_of(&agent, &c, 2);
        shape.tensors[0].shape.push(1);
        cases.push((shape, |e| {
            matches!(e, SnapshotError::Params(ParamError::Shape { .. }))
        }));
        let mut nan = snap_of(&agent, &c, 2);
        nan.tensors[1].data[..4].copy_from_slice(&f32::NAN.to_le_bytes());
        cases.push((nan, |e| {
            matches!(
                e,
                SnapshotError::Tensor {
                    index: 1,
                    problem: TensorProblem::NotFinite(0),
                    ..
                }
            )
        }));
        let mut short = snap_of(&agent, &c, 2);
        short.tensors[0].data.pop();
        cases.push((short, |e| {
            matches!(
                e,
                SnapshotError::Tensor {
                    problem: TensorProblem::Bytes { .. },
                    ..
                }
            )
        }));
        let mut no_spec = snap_of(&agent, &c, 2);
        no_spec.input = None;
        cases.push((no_spec, |e| matches!(e, SnapshotError::MissingSpec)));
        let mut other_net = snap_of(&agent, &c, 2);
        if let Some(i) = other_net.input.as_mut() {
            i.hidden = vec![16, 32];
        }
        cases.push((other_net, |e| {
            matches!(e, SnapshotError::SpecChanged { version: 2 })
        }));
        let mut bad_method = snap_of(&agent, &c, 2);
        if let Some(i) = bad_method.input.as_mut() {
            i.method = "telepathy".into();
        }
        cases.push((
            bad_method,
            |e| matches!(e, SnapshotError::Spec(s) if s.field == "method"),
        ));
        for (bad, is) in cases {
            let e = policy.swap(&bad).expect_err("refused");
            assert!(is(&e), "unexpected error: {e}");
            assert!(e.to_string().starts_with("policy snapshot: "), "{e}");
            assert_eq!(policy.version(), 1);
            assert_eq!(policy.act(&actor.inputs(), true), before);
        }
    }
}
