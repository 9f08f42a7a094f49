//! The bodies of the fuzz targets (`fuzz/fuzz_targets/*.rs`, run with `cargo fuzz`),
//! here so that the saved corpus replays as ordinary tests on the stable toolchain
//! (`tests/tests/fuzz_corpus.rs`). Each takes any bytes and must neither panic nor
//! allocate without bound: bad input is an error value, never a crash.
//!
//! - [`ingest`]: length-framed `RecordBatch` bytes through the learner's intake
//!   (`Hub::take_bytes`: decode bounds, the stream checks) into a reconciler;
//! - [`act`]: length-framed `ActRequest`s into an `Act` session of a small policy;
//! - [`config`]: a TOML run config (with `--set`-style overrides) or a TOML env spec;
//! - [`rollout_files`]: the rollout tool's actions file and init-state file, then a
//!   few steps of a rollout with them.

use std::sync::{Arc, OnceLock};

use delayrl_common::spec::EnvSpec;
use delayrl_common::transport::grpc::ActSession;
use delayrl_common::transport::{Counters, Hub, IngestSpec, PolicyStore, StreamCheck};
use delayrl_learner::config::TrainConfig;
use delayrl_learner::reconcile::Reconciler;
use delayrl_proto::v1;
use prost::Message;

/// Splits `data` into frames: a little-endian `u16` length, then that many bytes (the
/// last frame takes what is left).
fn frames(mut data: &[u8]) -> impl Iterator<Item = &[u8]> {
    std::iter::from_fn(move || {
        if data.is_empty() {
            return None;
        }
        let n = if data.len() >= 2 {
            let n = usize::from(u16::from_le_bytes([data[0], data[1]]));
            data = &data[2..];
            n.min(data.len())
        } else {
            data.len()
        };
        let (frame, rest) = data.split_at(n);
        data = rest;
        Some(frame)
    })
}

/// The run id the fuzzed batches are checked against (a corpus uses it to get past
/// the run check).
pub const RUN_ID: &str = "fuzz";
/// Observation and action widths of the fuzzed intake.
pub const INGEST_DIMS: (usize, usize) = (3, 2);

/// Batches through the intake's checks, what passes into a reconciler.
pub fn ingest(data: &[u8]) {
    ingest_accepted(data);
}

/// As [`ingest`]; returns how many batches the checks accepted.
pub fn ingest_accepted(data: &[u8]) -> usize {
    let mut accepted = 0;
    let (tx, rx) = crossbeam_channel::unbounded();
    let hub = Hub {
        spec: Arc::new(IngestSpec {
            run_id: RUN_ID.into(),
            obs_dim: INGEST_DIMS.0,
            action_dim: INGEST_DIMS.1,
            max_delay: 4,
            max_batch_bytes: 1 << 16,
            external: None,
        }),
        tx,
        counters: Arc::new(Counters::default()),
        policies: Arc::default(),
        closed: Default::default(),
        turns: Default::default(),
    };
    let mut check = StreamCheck::new();
    let mut reconciler = Reconciler::new(INGEST_DIMS.0, INGEST_DIMS.1, 4);
    let mut out = Vec::new();
    for frame in frames(data) {
        if hub.take_bytes(&mut check, frame, "fuzz").is_ok() {
            accepted += 1;
            for inbound in rx.try_iter() {
                for r in inbound.records {
                    reconciler.push(r, &mut out);
                }
            }
        }
        out.clear();
    }
    accepted
}

/// A small augmented-MLP SAC policy on InvertedPendulum-v4 (delay up to 2), as a
/// snapshot, built once.
fn act_snapshot() -> &'static v1::PolicySnapshot {
    static SNAP: OnceLock<v1::PolicySnapshot> = OnceLock::new();
    SNAP.get_or_init(|| {
        let cfg = TrainConfig::load(
            None,
            &[
                "env.id=InvertedPendulum-v4".into(),
                "env.delay.max=2".into(),
                "agent.hidden=[8]".into(),
                "agent.device=cpu".into(),
            ],
        )
        .expect("invariant: a valid config");
        let agent = delayrl_learner::train::build_agent(&cfg).expect("invariant: an agent");
        delayrl_learner::snapshot::snapshot(
            &agent,
            &cfg,
            delayrl_learner::snapshot::SnapshotMeta {
                run_id: RUN_ID,
                version: 1,
                env_steps: 0,
                warmup: false,
            },
        )
    })
}

/// `ActRequest`s into an `Act` session (a start makes a new session).
pub fn act(data: &[u8]) {
    act_answered(data);
}

/// As [`act`]; returns how many observations were answered with an action.
pub fn act_answered(data: &[u8]) -> usize {
    let mut answered = 0;
    let snap = act_snapshot();
    let store = Arc::new(PolicyStore::default());
    let session = |deterministic: bool| {
        let policy = delayrl_actor::policy::SnapshotPolicy::from_snapshot(snap, 7)
            .expect("invariant: the snapshot loads");
        delayrl_learner::serve::act::Session::new(policy, store.clone(), false, deterministic)
    };
    let mut current = session(true);
    for frame in frames(data) {
        let Ok(req) = v1::ActRequest::decode(frame) else {
            continue;
        };
        match req.kind {
            Some(v1::act_request::Kind::Start(s)) => current = session(s.deterministic),
            Some(v1::act_request::Kind::Observation(o)) => {
                if let Ok(answer) = current.act(&o) {
                    answered += 1;
                    assert!(
                        answer.action.iter().all(|a| a.is_finite()),
                        "an answered action is finite"
                    );
                }
            }
            None => {}
        }
    }
    answered
}

/// A run config (first byte even) or an env spec (odd), as TOML; a config's lines
/// starting with `--set ` are overrides instead.
pub fn config(data: &[u8]) {
    let Some((&which, rest)) = data.split_first() else {
        return;
    };
    let Ok(text) = std::str::from_utf8(rest) else {
        return;
    };
    if which % 2 == 1 {
        if let Ok(spec) = EnvSpec::from_toml(text) {
            // What parses builds or says why not (an unknown id, say).
            let _ = spec.build(0).map(|_| ());
        }
        return;
    }
    let (sets, toml): (Vec<&str>, Vec<&str>) = text.lines().partition(|l| l.starts_with("--set "));
    let sets: Vec<String> = sets
        .iter()
        .map(|l| l.trim_start_matches("--set ").to_owned())
        .collect();
    if let Ok(cfg) = TrainConfig::from_toml(&toml.join("\n"))
        && let Ok(cfg) = cfg.with_overrides(&sets)
    {
        // A valid config round-trips through its TOML.
        if cfg.validate().is_ok() {
            let again = TrainConfig::from_toml(&cfg.to_toml()).expect("its own TOML parses");
            assert_eq!(again.to_toml(), cfg.to_toml(), "the TOML round-trips");
        }
    }
}

/// The rollout tool's files: the first byte splits the rest into an actions file and
/// an init-state file (JSON); what parses runs a rollout of up to 5 steps.
pub fn rollout_files(data: &[u8]) {
    let Some((&cut, rest)) = data.split_first() else {
        return;
    };
    let cut = usize::from(cut).min(rest.len());
    let (actions, init) = rest.split_at(cut);
    let (Ok(actions), Ok(init)) = (std::str::from_utf8(actions), std::str::from_utf8(init)) else {
        return;
    };
    let path = std::path::Path::new("fuzz-actions.csv");
    let Ok(actions) = delayrl_common::rollout::parse_actions(actions, path) else {
        return;
    };
    let init_state = if init.trim().is_empty() {
        None
    } else {
        match delayrl_common::rollout::parse_init_state(init, path) {
            Ok(s) => Some(s),
            Err(_) => return,
        }
    };
    let Ok(spec) = EnvSpec::from_toml("id = \"InvertedPendulum-v4\"") else {
        return;
    };
    let Ok(mut env) = spec.build(0) else {
        return;
    };
    let rollout = delayrl_common::rollout::RolloutSpec {
        seed: 0,
        init_state,
        actions,
        steps: Some(5),
        actions_path: path.to_owned(),
    };
    let _ = delayrl_common::rollout::rollout(&mut env, &rollout, |line| {
        assert!(line.obs.iter().all(|x| x.is_finite()) || line.t > 0);
        Ok(())
    });
}

/// Frames `parts` as [`frames`] reads them.
fn framed(parts: &[Vec<u8>]) -> Vec<u8> {
    let mut out = Vec::new();
    for p in parts {
        let n = u16::try_from(p.len()).expect("invariant: a seed frame under 64 KiB");
        out.extend_from_slice(&n.to_le_bytes());
        out.extend_from_slice(p);
    }
    out
}

/// Inputs that reach deep into each target (valid ones, and a few near misses): the
/// seeds of `fuzz/corpus/<target>/` (`DELAYRL_WRITE_FUZZ_SEEDS=1` writes them there
/// from the corpus test).
pub fn seeds(target: &str) -> Vec<Vec<u8>> {
    use delayrl_common::delay::Packet;
    use delayrl_common::record::{EpisodeKey, StepRecord};
    use delayrl_common::wire;
    let record = |episode: u64, step: u64, last: bool, obs: usize| StepRecord {
        key: EpisodeKey {
            actor_id: 1,
            env_id: 0,
            episode_id: episode,
        },
        step,
        action: (!last).then(|| vec![0.5; INGEST_DIMS.1]),
        packets: vec![Packet {
            origin_step: step.saturating_sub(1),
            sensed_at: step,
            obs: vec![0.25; obs],
            reward: 1.0,
        }],
        delay: 1,
        terminated: false,
        truncated: last,
        policy_version: 1,
    };
    let batch = |seq: u64, records: Vec<StepRecord>| {
        wire::encode_batch(&wire::Batch {
            run_id: RUN_ID.into(),
            actor_id: 1,
            batch_seq: seq,
            records,
        })
    };
    let obs = |step: u64, n: usize, first: bool| {
        v1::ActRequest {
            kind: Some(v1::act_request::Kind::Observation(v1::ActObservation {
                step,
                packets: (0..n as u64)
                    .map(|i| v1::Packet {
                        origin_step: step.saturating_sub(i),
                        obs: vec![0.1; 4],
                        ..Default::default()
                    })
                    .collect(),
                episode_start: step == 0,
                first_obs: if first { vec![0.0; 4] } else { Vec::new() },
            })),
        }
        .encode_to_vec()
    };
    match target {
        "ingest" => vec![
            framed(&[
                batch(0, (0..3).map(|s| record(5, s, false, 3)).collect()),
                batch(1, vec![record(5, 3, true, 3)]),
            ]),
            framed(&[batch(0, vec![record(1, 0, false, 2)])]),
            framed(&[batch(0, vec![record(1, 0, false, 3)]), batch(1, vec![record(1, 0, false, 3)])]),
        ],
        "act" => {
            let start = |deterministic| {
                v1::ActRequest {
                    kind: Some(v1::act_request::Kind::Start(v1::ActStart {
                        deterministic,
                        ..Default::default()
                    })),
                }
                .encode_to_vec()
            };
            vec![
                framed(&[start(true), obs(0, 1, true), obs(1, 0, false), obs(2, 2, false)]),
                framed(&[start(false), obs(0, 0, false), obs(5, 1, false)]),
            ]
        }
        "config" => vec![
            [&[0u8][..], include_bytes!("../../deploy/configs/quickstart.toml")].concat(),
            b"\0[env]\nid = \"HalfCheetah-v4\"\n--set agent.method=delay-aware\n--set env.delay.max=4\n"
                .to_vec(),
            b"\x01id = \"Hopper-v4\"\ndelay = { kind = \"unfixed\", max = 4 }\nstart = \"zeros\"\n"
                .to_vec(),
        ],
        "rollout_files" => {
            let actions = b"0.5\n# a comment\n\n-1.0\n2.5\n";
            let init = br#"{"qpos": [0.0, 0.1], "qvel": [0.0, -0.2]}"#;
            vec![
                [&[actions.len() as u8][..], actions, init].concat(),
                [&[actions.len() as u8][..], actions].concat(),
            ]
        }
        _ => Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_split_and_never_overrun() {
        let data = [3, 0, 1, 2, 3, 1, 0, 9, 200, 0, 7];
        let got: Vec<&[u8]> = frames(&data).collect();
        assert_eq!(got, vec![&[1, 2, 3][..], &[9][..], &[7][..]]);
        assert_eq!(frames(&[5]).collect::<Vec<_>>(), vec![&[5][..]]);
    }
}
