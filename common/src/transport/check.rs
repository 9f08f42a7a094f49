//! What a learner accepts and how arriving batches are checked before anything of them
//! is kept: [`IngestSpec`], [`StreamCheck`], [`Rejection`], and the checked [`Inbound`].

use std::collections::HashMap;

use delayrl_proto::v1;

use crate::record::StepRecord;
use crate::wire::{self, WireError};

/// What the learner accepts: its run, the widths of its env, its limits.
#[derive(Debug, Clone, PartialEq)]
pub struct IngestSpec {
    /// The run id every batch must carry.
    pub run_id: String,
    /// Observation width of every packet.
    pub obs_dim: usize,
    /// Action width of every non-final record.
    pub action_dim: usize,
    /// The largest delay a record may report.
    pub max_delay: u32,
    /// The largest encoded batch accepted, in bytes.
    pub max_batch_bytes: usize,
}

/// A batch number that makes the checks panic, in this crate's tests only.
#[cfg(test)]
pub(crate) const PANIC_IN_CHECK: u64 = u64::MAX - 7;

/// The (actor, env) pairs one ordered stream may use.
pub const MAX_STREAM_ENVS: usize = 65_536;

/// A checked batch on its way to the learner.
#[derive(Debug, Clone, PartialEq)]
pub struct Inbound {
    /// The sender.
    pub actor_id: u32,
    /// Its number in the sender's stream.
    pub batch_seq: u64,
    /// The records, in the order they were sent.
    pub records: Vec<StepRecord>,
    /// The transport it came by.
    pub via: &'static str,
}

/// Why a batch was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Rejection {
    /// The batch names another run.
    #[error("unknown run id {got:?} (this learner runs {expected:?})")]
    UnknownRun {
        /// The learner's run.
        expected: String,
        /// The batch's.
        got: String,
    },
    /// The batch cannot be decoded, is too large, or has a wrong field.
    #[error(transparent)]
    Malformed(#[from] WireError),
    /// A width does not match the run's env.
    #[error("{field}: width {got}, this run's env has {expected}")]
    Width {
        /// The field.
        field: String,
        /// The env's width.
        expected: usize,
        /// What came.
        got: usize,
    },
    /// A step out of order within an episode.
    #[error("{field}: step {got} of episode {episode} after step {last}")]
    OutOfOrder {
        /// The record.
        field: String,
        /// The episode id.
        episode: u64,
        /// The last step seen.
        last: u64,
        /// The step that came.
        got: u64,
    },
    /// Another connection pushes records for this actor id.
    #[error("actor id {actor_id} is pushing on another connection")]
    ActorIdTaken {
        /// The id.
        actor_id: u32,
    },
    /// A stream bound to one actor id sent a batch for another.
    #[error("this stream pushes for actor {bound}, not {got}")]
    ActorIdChanged {
        /// The stream's actor.
        bound: u32,
        /// The batch's.
        got: u32,
    },
}

/// The per-stream checks of arriving batches: run id, widths, delays, and that steps
/// of an episode arrive in order (a stream carries one actor's records in the order
/// it made them). Decoding errors come from [`wire`] and name the field.
#[derive(Debug, Default)]
pub struct StreamCheck {
    /// Last step seen per (actor, env): (episode id, step, ended).
    last: HashMap<(u32, u32), (u64, u64, bool)>,
    /// Skip the order check (see [`StreamCheck::unordered`]).
    unordered: bool,
}

impl StreamCheck {
    /// A check for one stream of one actor (gRPC: a refusal ends the stream, and the
    /// actor reconnects and restarts its episodes).
    pub fn new() -> Self {
        Self::default()
    }

    /// A check without the order rule, for shared memory: every actor (and every
    /// life of a restarted actor) feeds one subscriber and a refusal cannot reach the
    /// sender, so refusing a batch for its order would refuse every later batch of that
    /// episode too. Order faults are left to the reconciler, which counts them and
    /// drops the broken episode.
    pub fn unordered() -> Self {
        Self {
            unordered: true,
            ..Self::default()
        }
    }

    pub(super) fn check(
        &mut self,
        spec: &IngestSpec,
        batch: v1::RecordBatch,
        size: usize,
        via: &'static str,
    ) -> Result<Inbound, Rejection> {
        if size > spec.max_batch_bytes {
            return Err(WireError::TooLarge {
                what: "RecordBatch",
                size,
                limit: spec.max_batch_bytes,
            }
            .into());
        }
        // The conformance suite's way to make the checks fail from inside.
        #[cfg(test)]
        if batch.batch_seq == PANIC_IN_CHECK {
            panic!("a panic injected by a test");
        }
        if batch.run_id != spec.run_id {
            return Err(Rejection::UnknownRun {
                expected: spec.run_id.clone(),
                got: batch.run_id,
            });
        }
        let b = wire::batch_from_wire(batch)?;
        // Check everything before remembering anything: a refused batch changes nothing.
        let mut seen: HashMap<(u32, u32), (u64, u64, bool)> = HashMap::new();
        for (i, r) in b.records.iter().enumerate() {
            let field = || format!("records[{i}]");
            if let Some(a) = &r.action
                && a.len() != spec.action_dim
            {
                return Err(Rejection::Width {
                    field: format!("{}.action", field()),
                    expected: spec.action_dim,
                    got: a.len(),
                });
            }
            for (j, p) in r.packets.iter().enumerate() {
                if p.obs.len() != spec.obs_dim {
                    return Err(Rejection::Width {
                        field: format!("{}.packets[{j}].obs", field()),
                        expected: spec.obs_dim,
                        got: p.obs.len(),
                    });
                }
                if p.origin_step > r.step {
                    return Err(WireError::Invalid {
                        field: format!("{}.packets[{j}].origin_step", field()),
                        reason: format!("{} is after the record's step {}", p.origin_step, r.step),
                    }
                    .into());
                }
            }
            if r.key.actor_id != b.actor_id {
                return Err(WireError::Invalid {
                    field: format!("{}.key.actor_id", field()),
                    reason: format!(
                        "{} is not the batch's actor {} (an actor writes only its own episodes)",
                        r.key.actor_id, b.actor_id
                    ),
                }
                .into());
            }
            if r.delay > spec.max_delay {
                return Err(WireError::Invalid {
                    field: format!("{}.delay", field()),
                    reason: format!("{} exceeds the run's max delay {}", r.delay, spec.max_delay),
                }
                .into());
            }
            let slot = (r.key.actor_id, r.key.env_id);
            let prev = seen.get(&slot).or_else(|| self.last.get(&slot)).copied();
            if let Some((episode, last, ended)) = prev.filter(|_| !self.unordered) {
                let in_order = if r.key.episode_id == episode {
                    // `last` came from a client: no arithmetic that can overflow.
                    !ended && last.checked_add(1) == Some(r.step)
                } else {
                    r.key.episode_id > episode
                };
                if !in_order {
                    return Err(Rejection::OutOfOrder {
                        field: format!("{}.step", field()),
                        episode: r.key.episode_id,
                        last,
                        got: r.step,
                    });
                }
            }
            if !self.unordered {
                seen.insert(slot, (r.key.episode_id, r.step, r.is_final()));
            }
        }
        // The (actor, env) pairs of a stream are the sender's choice: bounded.
        let new = seen.keys().filter(|k| !self.last.contains_key(k)).count();
        if self.last.len() + new > MAX_STREAM_ENVS {
            return Err(WireError::Invalid {
                field: "records".into(),
                reason: format!("more than {MAX_STREAM_ENVS} (actor, env) pairs on one stream"),
            }
            .into());
        }
        self.last.extend(seen);
        Ok(Inbound {
            actor_id: b.actor_id,
            batch_seq: b.batch_seq,
            records: b.records,
            via,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::EpisodeKey;

    fn batch(steps: &[u64]) -> v1::RecordBatch {
        wire::batch_to_wire(&wire::Batch {
            run_id: "r".into(),
            actor_id: 1,
            batch_seq: 0,
            records: steps
                .iter()
                .map(|&step| StepRecord {
                    key: EpisodeKey {
                        actor_id: 1,
                        env_id: 0,
                        episode_id: 0,
                    },
                    step,
                    action: Some(vec![0.0]),
                    packets: Vec::new(),
                    delay: 0,
                    terminated: false,
                    truncated: false,
                    policy_version: 0,
                })
                .collect(),
        })
    }

    #[test]
    fn client_chosen_steps_at_the_edge_of_u64_are_refused_not_overflowed() {
        let spec = IngestSpec {
            run_id: "r".into(),
            obs_dim: 1,
            action_dim: 1,
            max_delay: 2,
            max_batch_bytes: 1 << 20,
        };
        let mut check = StreamCheck::new();
        check
            .check(&spec, batch(&[u64::MAX]), 10, "test")
            .expect("a first step is taken as it comes");
        // The next step after u64::MAX does not exist: out of order, no panic.
        for next in [0, u64::MAX] {
            assert!(matches!(
                check.check(&spec, batch(&[next]), 10, "test"),
                Err(Rejection::OutOfOrder { .. })
            ));
        }
        // Within one batch too.
        let mut fresh = StreamCheck::new();
        assert!(matches!(
            fresh.check(&spec, batch(&[u64::MAX - 1, u64::MAX, 0]), 10, "test"),
            Err(Rejection::OutOfOrder { .. })
        ));
    }

    #[test]
    fn a_stream_holds_a_bounded_number_of_envs() {
        let spec = IngestSpec {
            run_id: "r".into(),
            obs_dim: 1,
            action_dim: 1,
            max_delay: 2,
            max_batch_bytes: 64 << 20,
        };
        let many = |first: u32, n: u32| {
            let mut b = batch(&vec![0; n as usize]);
            for (r, env) in b.records.iter_mut().zip(first..) {
                r.key.as_mut().expect("key").env_id = env;
            }
            b
        };
        let mut check = StreamCheck::new();
        check
            .check(&spec, many(0, MAX_STREAM_ENVS as u32), 10, "test")
            .expect("up to the bound");
        let e = check
            .check(&spec, many(MAX_STREAM_ENVS as u32, 1), 10, "test")
            .expect_err("one more is refused");
        assert!(e.to_string().contains("(actor, env) pairs"), "{e}");
        // A known env is still checked: its step 0 again is out of order.
        check
            .check(&spec, many(5, 1), 10, "test")
            .expect_err("step 0 again is out of order");
        // Unordered (shared memory) checks remember nothing.
        let mut shm = StreamCheck::unordered();
        shm.check(&spec, many(0, 1000), 10, "test").expect("taken");
        assert!(shm.last.is_empty());
    }
}
