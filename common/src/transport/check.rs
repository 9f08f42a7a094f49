//! What a learner accepts and how arriving batches are checked before anything of them
//! is kept: [`IngestSpec`], [`StreamCheck`], [`Rejection`], and the checked [`Inbound`].

use std::collections::HashMap;
use std::sync::{Arc, OnceLock};

use delayrl_proto::v1;

use crate::record::StepRecord;
use crate::wire::{self, EnvDescription, WireError};

/// What the learner accepts: its run, the widths of its env, its limits.
#[derive(Debug, Clone)]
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
    /// For a learner serving an external env: its description, once an external
    /// actor has given it (or the run's config had it); the widths and delay bound
    /// above are then ignored in favour of the description's. `None` for a built-in
    /// task.
    pub external: Option<Arc<ExternalSlot>>,
}

/// The env of a learner serving an external env: described once, by the first
/// external actor whose batch passes the checks; every later description must equal it.
#[derive(Debug, Default)]
pub struct ExternalSlot {
    described: OnceLock<EnvDescription>,
}

impl ExternalSlot {
    /// A slot holding `known` already (a resumed run's), or empty.
    pub fn new(known: Option<EnvDescription>) -> Self {
        let slot = Self::default();
        if let Some(d) = known {
            let _ = slot.described.set(d);
        }
        slot
    }

    /// The description, once given.
    pub fn get(&self) -> Option<&EnvDescription> {
        self.described.get()
    }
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
    /// An env description where none is taken, none where one is needed, or one
    /// that differs from the run's.
    #[error("{0}")]
    Env(String),
    /// A stream bound to one actor id sent a batch for another.
    #[error("this stream pushes for actor {bound}, not {got}")]
    ActorIdChanged {
        /// The stream's actor.
        bound: u32,
        /// The batch's.
        got: u32,
    },
}

fn env_mismatch(held: &EnvDescription, got: &EnvDescription) -> Rejection {
    Rejection::Env(format!(
        "this run's external env is {} (obs {}, action {}, delay {}, start {}); the batch describes {} (obs {}, action {}, delay {}, start {})",
        held.env.name,
        held.env.obs_dim,
        held.env.action_dim(),
        held.delay,
        held.start,
        got.env.name,
        got.env.obs_dim,
        got.env.action_dim(),
        got.delay,
        got.start
    ))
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
        // The env the records must fit: the built-in task's, or the external one's
        // (described by this batch if nobody has yet).
        let offered = batch
            .env
            .as_ref()
            .map(wire::env_description_from_wire)
            .transpose()?;
        let (obs_dim, action_dim, max_delay, new_description) = match &spec.external {
            None if offered.is_some() => {
                return Err(Rejection::Env(
                    "this learner trains on a built-in task; an env description (RecordBatch.env) is only for a learner serving an external env".into(),
                ));
            }
            None => (spec.obs_dim, spec.action_dim, spec.max_delay, None),
            Some(slot) => match (slot.get(), offered) {
                (Some(held), Some(d)) if *held != d => return Err(env_mismatch(held, &d)),
                (Some(held), _) => (
                    held.env.obs_dim,
                    held.env.action_dim(),
                    held.delay.max,
                    None,
                ),
                (None, Some(d)) => (d.env.obs_dim, d.env.action_dim(), d.delay.max, Some(d)),
                (None, None) => {
                    return Err(Rejection::Env(
                        "this learner serves an external env that is not described yet: the first batch must describe it (RecordBatch.env)".into(),
                    ));
                }
            },
        };
        let b = wire::batch_from_wire(batch)?;
        // Check everything before remembering anything: a refused batch changes nothing.
        let mut seen: HashMap<(u32, u32), (u64, u64, bool)> = HashMap::new();
        for (i, r) in b.records.iter().enumerate() {
            let field = || format!("records[{i}]");
            if let Some(a) = &r.action
                && a.len() != action_dim
            {
                return Err(Rejection::Width {
                    field: format!("{}.action", field()),
                    expected: action_dim,
                    got: a.len(),
                });
            }
            for (j, p) in r.packets.iter().enumerate() {
                if p.obs.len() != obs_dim {
                    return Err(Rejection::Width {
                        field: format!("{}.packets[{j}].obs", field()),
                        expected: obs_dim,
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
            if r.delay > max_delay {
                return Err(WireError::Invalid {
                    field: format!("{}.delay", field()),
                    reason: format!("{} exceeds the run's max delay {max_delay}", r.delay),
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
        // Everything passed: the description (if this batch is the first) becomes
        // the run's; one that lost a race to another actor's must equal it.
        if let (Some(d), Some(slot)) = (new_description, &spec.external)
            && let Err(d) = slot.described.set(d)
        {
            let held = slot.get().expect("invariant: set by the winner");
            if *held != d {
                return Err(env_mismatch(held, &d));
            }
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
            external: None,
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
            external: None,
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

    fn description(obs_dim: u32, max_delay: u32) -> v1::EnvDescription {
        v1::EnvDescription {
            name: "Pendulum-v1".into(),
            obs_dim,
            action_low: vec![-2.0],
            action_high: vec![2.0],
            delay_kind: v1::DelayKind::Fixed as i32,
            max_delay,
            start: v1::StartPolicy::RepeatFirst as i32,
        }
    }

    fn with_packet(mut b: v1::RecordBatch, width: usize) -> v1::RecordBatch {
        b.records[0].packets.push(v1::Packet {
            origin_step: 0,
            sensed_at_ns: 1,
            obs: vec![0.5; width],
            reward: 0.0,
        });
        b
    }

    #[test]
    fn an_external_env_is_described_by_the_first_batch_that_passes() {
        let spec = IngestSpec {
            run_id: "r".into(),
            obs_dim: 0,
            action_dim: 0,
            max_delay: 0,
            max_batch_bytes: 1 << 20,
            external: Some(Arc::new(ExternalSlot::new(None))),
        };
        let slot = spec.external.clone().expect("slot");
        // Nothing is taken before the env is described.
        let e = StreamCheck::new()
            .check(&spec, batch(&[0]), 10, "test")
            .expect_err("undescribed");
        assert!(e.to_string().contains("not described yet"), "{e}");
        // A description whose batch fails its checks describes nothing.
        let mut bad = with_packet(batch(&[0]), 4);
        bad.env = Some(description(3, 2));
        let e = StreamCheck::new()
            .check(&spec, bad, 10, "test")
            .expect_err("width 4 against the description's 3");
        assert!(
            matches!(
                e,
                Rejection::Width {
                    expected: 3,
                    got: 4,
                    ..
                }
            ),
            "{e}"
        );
        assert!(slot.get().is_none(), "a refused batch changes nothing");
        // An invalid description names its field.
        let mut invalid = batch(&[0]);
        invalid.env = Some(v1::EnvDescription {
            action_high: vec![-3.0],
            ..description(3, 2)
        });
        let e = StreamCheck::new()
            .check(&spec, invalid, 10, "test")
            .expect_err("low > high");
        assert!(e.to_string().contains("env.action_high"), "{e}");
        // The first good one is the run's env; records are checked against it.
        let mut first = with_packet(batch(&[0]), 3);
        first.env = Some(description(3, 2));
        let mut check = StreamCheck::new();
        check.check(&spec, first, 10, "test").expect("described");
        let held = slot.get().expect("held");
        assert_eq!((held.env.obs_dim, held.delay.max), (3, 2));
        check
            .check(&spec, with_packet(batch(&[1]), 3), 10, "test")
            .expect("no description needed any more");
        let e = check
            .check(&spec, with_packet(batch(&[2]), 5), 10, "test")
            .expect_err("width");
        assert!(matches!(e, Rejection::Width { expected: 3, .. }), "{e}");
        // The same description again is fine; another one is refused, and named.
        let mut same = batch(&[0]);
        same.env = Some(description(3, 2));
        StreamCheck::new()
            .check(&spec, same, 10, "test")
            .expect("same");
        let mut other = batch(&[0]);
        other.env = Some(description(3, 5));
        let e = StreamCheck::new()
            .check(&spec, other, 10, "test")
            .expect_err("another env");
        assert!(matches!(e, Rejection::Env(_)), "{e}");
        assert!(
            e.to_string().contains("delay fixed:2") && e.to_string().contains("delay fixed:5"),
            "{e}"
        );
        // A learner on a built-in task takes no description.
        let builtin = IngestSpec {
            external: None,
            obs_dim: 3,
            action_dim: 1,
            max_delay: 2,
            ..spec
        };
        let mut described = batch(&[0]);
        described.env = Some(description(3, 2));
        let e = StreamCheck::new()
            .check(&builtin, described, 10, "test")
            .expect_err("built-in");
        assert!(e.to_string().contains("built-in task"), "{e}");
    }
}
