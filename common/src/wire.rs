//! Conversions between delayrl's types and the wire schema (`delayrl.v1`), used by both
//! transports. Encoding never fails; decoding checks everything a peer could get wrong
//! and names the field: a missing key, NaN or infinite numbers, an action on a final
//! record (or none on another), an unknown enum value, an oversized message.
//! Widths (obs and action dimensions) are the receiver's to check: they depend on the run.

use delayrl_proto::v1;
use prost::Message;

use crate::delay::{DelayKind, Packet, StartPolicy};
use crate::env::external::ExternalEnv;
use crate::record::{EpisodeKey, StepRecord};
use crate::spec::{DelaySpec, EnvSpec};

/// A message from a peer that cannot be taken.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WireError {
    /// The bytes are not a message of the expected type.
    #[error("undecodable {what}: {reason}")]
    Decode {
        /// The message type.
        what: &'static str,
        /// prost's message.
        reason: String,
    },
    /// The message is larger than the receiver accepts.
    #[error("{what} of {size} bytes exceeds the limit of {limit}")]
    TooLarge {
        /// The message type.
        what: &'static str,
        /// Its size.
        size: usize,
        /// The limit.
        limit: usize,
    },
    /// A field is missing or wrong.
    #[error("{field}: {reason}")]
    Invalid {
        /// Dotted path of the field, e.g. `records[3].packets[0].obs[2]`.
        field: String,
        /// What is wrong.
        reason: String,
    },
}

fn invalid(field: impl Into<String>, reason: impl Into<String>) -> WireError {
    WireError::Invalid {
        field: field.into(),
        reason: reason.into(),
    }
}

/// Field names are built only for an error: decoding is on the learner's hot path.
type Name<'a> = &'a dyn Fn() -> String;

/// The first value that is not a finite `f32` (what the learner stores and trains
/// on: 1e300 is a finite `f64` but becomes infinite there, and poisons the networks).
pub fn first_not_f32(values: &[f64]) -> Option<usize> {
    values.iter().position(|v| !(*v as f32).is_finite())
}

fn finite(field: Name<'_>, part: &str, values: &[f64]) -> Result<(), WireError> {
    match first_not_f32(values) {
        Some(i) => Err(invalid(
            format!("{}{part}[{i}]", field()),
            format!("{:e} is not a finite f32", values[i]),
        )),
        None => Ok(()),
    }
}

impl From<&Packet> for v1::Packet {
    fn from(p: &Packet) -> Self {
        v1::Packet {
            origin_step: p.origin_step,
            sensed_at_ns: p.sensed_at,
            obs: p.obs.clone(),
            reward: p.reward,
        }
    }
}

/// Decodes a packet; `field` names it in errors.
pub fn packet_from_wire(p: v1::Packet, field: &str) -> Result<Packet, WireError> {
    packet_at(p, &|| field.to_owned())
}

fn packet_at(p: v1::Packet, field: Name<'_>) -> Result<Packet, WireError> {
    finite(field, ".obs", &p.obs)?;
    finite(field, ".reward", &[p.reward])?;
    Ok(Packet {
        origin_step: p.origin_step,
        sensed_at: p.sensed_at_ns,
        obs: p.obs,
        reward: p.reward,
    })
}

impl From<&StepRecord> for v1::StepRecord {
    fn from(r: &StepRecord) -> Self {
        v1::StepRecord {
            key: Some(v1::EpisodeKey {
                actor_id: r.key.actor_id,
                env_id: r.key.env_id,
                episode_id: r.key.episode_id,
            }),
            step: r.step,
            action: r.action.clone().unwrap_or_default(),
            packets: r.packets.iter().map(v1::Packet::from).collect(),
            delay: r.delay,
            terminated: r.terminated,
            truncated: r.truncated,
            policy_version: r.policy_version,
        }
    }
}

/// Decodes a record; `field` names it in errors.
pub fn record_from_wire(r: v1::StepRecord, field: &str) -> Result<StepRecord, WireError> {
    record_at(r, &|| field.to_owned())
}

fn record_at(r: v1::StepRecord, field: Name<'_>) -> Result<StepRecord, WireError> {
    let key = r
        .key
        .ok_or_else(|| invalid(format!("{}.key", field()), "missing"))?;
    let is_final = r.terminated || r.truncated;
    let action = match (r.action.is_empty(), is_final) {
        (true, true) => None,
        (false, false) => {
            finite(field, ".action", &r.action)?;
            Some(r.action)
        }
        (true, false) => {
            return Err(invalid(
                format!("{}.action", field()),
                "missing on a record that is not final",
            ));
        }
        (false, true) => {
            return Err(invalid(
                format!("{}.action", field()),
                "present on a final record",
            ));
        }
    };
    let packets = r
        .packets
        .into_iter()
        .enumerate()
        .map(|(i, p)| packet_at(p, &|| format!("{}.packets[{i}]", field())))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(StepRecord {
        key: EpisodeKey {
            actor_id: key.actor_id,
            env_id: key.env_id,
            episode_id: key.episode_id,
        },
        step: r.step,
        action,
        packets,
        delay: r.delay,
        terminated: r.terminated,
        truncated: r.truncated,
        policy_version: r.policy_version,
    })
}

/// A decoded batch of records.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    /// The run the actor belongs to.
    pub run_id: String,
    /// The sending actor.
    pub actor_id: u32,
    /// The batch's number in the actor's stream.
    pub batch_seq: u64,
    /// The records.
    pub records: Vec<StepRecord>,
}

/// Encodes a batch as protobuf bytes.
pub fn encode_batch(batch: &Batch) -> Vec<u8> {
    batch_to_wire(batch).encode_to_vec()
}

/// The wire form of a batch.
pub fn batch_to_wire(batch: &Batch) -> v1::RecordBatch {
    v1::RecordBatch {
        env: None,
        run_id: batch.run_id.clone(),
        actor_id: batch.actor_id,
        batch_seq: batch.batch_seq,
        records: batch.records.iter().map(v1::StepRecord::from).collect(),
    }
}

/// Decodes and checks a batch from its wire form.
pub fn batch_from_wire(b: v1::RecordBatch) -> Result<Batch, WireError> {
    let actor_id = b.actor_id;
    let records = b
        .records
        .into_iter()
        .enumerate()
        .map(|(i, r)| {
            let record = record_at(r, &|| format!("records[{i}]"))?;
            if record.key.actor_id != actor_id {
                return Err(invalid(
                    format!("records[{i}].key.actor_id"),
                    format!("{} in a batch of actor {actor_id}", record.key.actor_id),
                ));
            }
            Ok(record)
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Batch {
        run_id: b.run_id,
        actor_id,
        batch_seq: b.batch_seq,
        records,
    })
}

/// Decodes protobuf bytes of a batch, refusing more than `limit` bytes.
pub fn decode_batch(bytes: &[u8], limit: usize) -> Result<Batch, WireError> {
    batch_from_wire(decode_wire_batch(bytes, limit)?)
}

/// The wire message of a batch's protobuf bytes, refusing more than `limit` bytes and
/// bytes that would decode to too much memory (`delayrl_proto::limits`), before
/// decoding them.
pub fn decode_wire_batch(bytes: &[u8], limit: usize) -> Result<v1::RecordBatch, WireError> {
    if bytes.len() > limit {
        return Err(WireError::TooLarge {
            what: "RecordBatch",
            size: bytes.len(),
            limit,
        });
    }
    delayrl_proto::limits::check_record_batch(bytes).map_err(|e| WireError::TooLarge {
        what: "decoded RecordBatch",
        size: e.decoded,
        limit: e.limit,
    })?;
    v1::RecordBatch::decode(bytes).map_err(|e| WireError::Decode {
        what: "RecordBatch",
        reason: e.to_string(),
    })
}

impl From<&EnvSpec> for v1::EnvSpec {
    fn from(s: &EnvSpec) -> Self {
        v1::EnvSpec {
            id: s.id.clone(),
            delay_kind: delay_kind_to_wire(s.delay.kind),
            max_delay: s.delay.max,
            action_delay: s.action_delay,
            obs_noise: s.obs_noise,
            noisy_action: s.noisy_action,
            sticky_action: s.sticky_action,
            start: start_policy_to_wire(s.start),
            default_action: s.default_action.clone().unwrap_or_default(),
        }
    }
}

/// A start policy on the wire (`delayrl.v1.StartPolicy`).
pub fn start_policy_to_wire(s: StartPolicy) -> i32 {
    let wire = match s {
        StartPolicy::RepeatFirst => v1::StartPolicy::RepeatFirst,
        StartPolicy::Zeros => v1::StartPolicy::Zeros,
    };
    wire as i32
}

/// A start policy from the wire; `None` for an unknown or unspecified value.
pub fn start_policy_from_wire(v: i32) -> Option<StartPolicy> {
    match v1::StartPolicy::try_from(v) {
        Ok(v1::StartPolicy::RepeatFirst) => Some(StartPolicy::RepeatFirst),
        Ok(v1::StartPolicy::Zeros) => Some(StartPolicy::Zeros),
        _ => None,
    }
}

/// A delay model from the wire (the field `env.delay_kind`).
fn delay_kind_from_wire(v: i32) -> Result<DelayKind, WireError> {
    match v1::DelayKind::try_from(v) {
        Ok(v1::DelayKind::Fixed) => Ok(DelayKind::Fixed),
        Ok(v1::DelayKind::Unfixed) => Ok(DelayKind::Unfixed),
        _ => Err(invalid("env.delay_kind", format!("unknown value {v}"))),
    }
}

/// A delay model's wire value.
fn delay_kind_to_wire(k: DelayKind) -> i32 {
    let wire = match k {
        DelayKind::Fixed => v1::DelayKind::Fixed,
        DelayKind::Unfixed => v1::DelayKind::Unfixed,
    };
    wire as i32
}

/// An external env as its actor describes it: what the learner must know of it.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvDescription {
    /// Name, widths and action bounds.
    pub env: ExternalEnv,
    /// The delay model the actor applies.
    pub delay: DelaySpec,
    /// What the actor's agent sees before its first packet.
    pub start: StartPolicy,
}

/// Decodes and checks an external actor's env description; the error names the field.
pub fn env_description_from_wire(d: &v1::EnvDescription) -> Result<EnvDescription, WireError> {
    let kind = delay_kind_from_wire(d.delay_kind)?;
    let start = start_policy_from_wire(d.start)
        .ok_or_else(|| invalid("env.start", format!("unknown value {}", d.start)))?;
    if i64::from(d.max_delay) > crate::spec::MAX_DELAY {
        return Err(invalid(
            "env.max_delay",
            format!("{} exceeds {}", d.max_delay, crate::spec::MAX_DELAY),
        ));
    }
    let env = ExternalEnv {
        name: d.name.clone(),
        obs_dim: d.obs_dim as usize,
        action_low: d.action_low.clone(),
        action_high: d.action_high.clone(),
    };
    env.validate()
        .map_err(|(field, reason)| invalid(format!("env.{field}"), reason))?;
    Ok(EnvDescription {
        env,
        delay: DelaySpec {
            kind,
            max: d.max_delay,
        },
        start,
    })
}

impl From<&EnvDescription> for v1::EnvDescription {
    fn from(d: &EnvDescription) -> Self {
        v1::EnvDescription {
            name: d.env.name.clone(),
            obs_dim: d.env.obs_dim as u32,
            action_low: d.env.action_low.clone(),
            action_high: d.env.action_high.clone(),
            delay_kind: delay_kind_to_wire(d.delay.kind),
            max_delay: d.delay.max,
            start: start_policy_to_wire(d.start),
        }
    }
}

/// Decodes an env spec and validates it as a spec file would be.
pub fn env_spec_from_wire(s: v1::EnvSpec) -> Result<EnvSpec, WireError> {
    let kind = delay_kind_from_wire(s.delay_kind)?;
    let start = start_policy_from_wire(s.start)
        .ok_or_else(|| invalid("env.start", format!("unknown value {}", s.start)))?;
    EnvSpec {
        id: s.id,
        delay: DelaySpec {
            kind,
            max: s.max_delay,
        },
        action_delay: s.action_delay,
        obs_noise: s.obs_noise,
        noisy_action: s.noisy_action,
        sticky_action: s.sticky_action,
        start,
        default_action: (!s.default_action.is_empty()).then_some(s.default_action),
        external: None,
    }
    .validated()
    .map_err(|e| invalid(format!("env.{}", e.field), e.reason))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn packet() -> impl Strategy<Value = Packet> {
        (
            any::<u64>(),
            any::<u64>(),
            prop::collection::vec(-1e6f64..1e6, 0..20),
            -1e3f64..1e3,
        )
            .prop_map(|(origin_step, sensed_at, obs, reward)| Packet {
                origin_step,
                sensed_at,
                obs,
                reward,
            })
    }

    fn record() -> impl Strategy<Value = StepRecord> {
        (
            (any::<u32>(), any::<u32>(), any::<u64>()),
            any::<u64>(),
            prop::option::of(prop::collection::vec(-1.0f64..1.0, 1..8)),
            prop::collection::vec(packet(), 0..4),
            any::<u32>(),
            any::<bool>(),
            any::<u64>(),
        )
            .prop_map(
                |((actor_id, env_id, episode_id), step, action, packets, delay, term, version)| {
                    let is_final = action.is_none();
                    StepRecord {
                        key: EpisodeKey {
                            actor_id,
                            env_id,
                            episode_id,
                        },
                        step,
                        action,
                        packets,
                        delay,
                        terminated: is_final && term,
                        truncated: is_final && !term,
                        policy_version: version,
                    }
                },
            )
    }

    proptest! {
        #[test]
        fn batches_round_trip_through_bytes(records in prop::collection::vec(record(), 0..6), seq in any::<u64>()) {
            let actor_id = 9;
            let records: Vec<StepRecord> = records
                .into_iter()
                .map(|mut r| {
                    r.key.actor_id = actor_id;
                    r
                })
                .collect();
            let batch = Batch { run_id: "run-1".into(), actor_id, batch_seq: seq, records };
            let bytes = encode_batch(&batch);
            prop_assert_eq!(decode_batch(&bytes, 1 << 30).expect("decodes"), batch);
        }

        #[test]
        fn env_specs_round_trip(max in 0u32..=20, ta in 0u32..=3, unfixed in any::<bool>(), zeros in any::<bool>(),
                                 noise in 0.0f64..1.0, p in 0.0f64..=1.0) {
            let spec = EnvSpec {
                delay: DelaySpec { kind: if unfixed { DelayKind::Unfixed } else { DelayKind::Fixed }, max },
                action_delay: ta,
                obs_noise: noise,
                noisy_action: noise,
                sticky_action: p,
                start: if zeros { StartPolicy::Zeros } else { StartPolicy::RepeatFirst },
                ..EnvSpec::plain("Hopper-v4").expect("id")
            };
            prop_assert_eq!(env_spec_from_wire(v1::EnvSpec::from(&spec)).expect("decodes"), spec);
        }
    }

    fn one(record: StepRecord) -> v1::RecordBatch {
        batch_to_wire(&Batch {
            run_id: "r".into(),
            actor_id: record.key.actor_id,
            batch_seq: 0,
            records: vec![record],
        })
    }

    fn base() -> StepRecord {
        StepRecord {
            key: EpisodeKey {
                actor_id: 1,
                env_id: 0,
                episode_id: 0,
            },
            step: 3,
            action: Some(vec![0.5]),
            packets: vec![Packet {
                origin_step: 1,
                sensed_at: 5,
                obs: vec![0.1, 0.2],
                reward: 1.0,
            }],
            delay: 2,
            terminated: false,
            truncated: false,
            policy_version: 4,
        }
    }

    #[test]
    fn bad_records_name_the_field() {
        let mut nan = one(base());
        nan.records[0].packets[0].obs[1] = f64::NAN;
        let e = batch_from_wire(nan).expect_err("NaN");
        assert_eq!(
            e.to_string(),
            "records[0].packets[0].obs[1]: NaN is not a finite f32"
        );
        // Finite as f64 but not in the learner's f32: refused too (a fuzz find: it
        // would have reached the networks as infinity).
        let mut huge = one(base());
        huge.records[0].packets[0].reward = 1e300;
        let e = batch_from_wire(huge).expect_err("1e300");
        assert!(e.to_string().contains("reward"), "{e}");

        let mut inf = one(base());
        inf.records[0].action[0] = f64::INFINITY;
        assert!(
            batch_from_wire(inf)
                .expect_err("inf")
                .to_string()
                .starts_with("records[0].action[0]")
        );

        let mut no_key = one(base());
        no_key.records[0].key = None;
        assert_eq!(
            batch_from_wire(no_key).expect_err("key").to_string(),
            "records[0].key: missing"
        );

        let mut final_with_action = one(base());
        final_with_action.records[0].terminated = true;
        assert!(
            batch_from_wire(final_with_action)
                .expect_err("final")
                .to_string()
                .contains("present on a final record")
        );

        let mut no_action = one(base());
        no_action.records[0].action.clear();
        assert!(
            batch_from_wire(no_action)
                .expect_err("action")
                .to_string()
                .contains("missing on a record")
        );

        let mut other_actor = one(base());
        other_actor.actor_id = 2;
        assert!(
            batch_from_wire(other_actor)
                .expect_err("actor")
                .to_string()
                .contains("key.actor_id")
        );

        let bytes = encode_batch(&Batch {
            run_id: "r".into(),
            actor_id: 1,
            batch_seq: 0,
            records: vec![base()],
        });
        assert!(matches!(
            decode_batch(&bytes, 10),
            Err(WireError::TooLarge { .. })
        ));
        assert!(matches!(
            decode_batch(&[0xFF, 0xFF, 0xFF], 100),
            Err(WireError::Decode { .. })
        ));
    }

    #[test]
    fn bad_specs_name_the_field() {
        let mut wire = v1::EnvSpec::from(&EnvSpec::plain("Ant-v4").expect("id"));
        wire.delay_kind = 7;
        assert_eq!(
            env_spec_from_wire(wire.clone())
                .expect_err("kind")
                .to_string(),
            "env.delay_kind: unknown value 7"
        );
        wire.delay_kind = v1::DelayKind::Fixed as i32;
        wire.sticky_action = 2.0;
        assert!(
            env_spec_from_wire(wire.clone())
                .expect_err("p")
                .to_string()
                .starts_with("env.sticky_action")
        );
        wire.sticky_action = 0.0;
        wire.id = "Nope-v1".into();
        assert!(
            env_spec_from_wire(wire)
                .expect_err("id")
                .to_string()
                .starts_with("env.id")
        );
    }

    #[test]
    fn an_env_description_round_trips_and_names_its_bad_field() {
        let d = EnvDescription {
            env: ExternalEnv {
                name: "Pendulum-v1".into(),
                obs_dim: 3,
                action_low: vec![-2.0],
                action_high: vec![2.0],
            },
            delay: DelaySpec {
                kind: DelayKind::Unfixed,
                max: 4,
            },
            start: StartPolicy::Zeros,
        };
        let wire = v1::EnvDescription::from(&d);
        assert_eq!(env_description_from_wire(&wire).expect("decodes"), d);
        let bad = |f: fn(&mut v1::EnvDescription)| {
            let mut w = wire.clone();
            f(&mut w);
            env_description_from_wire(&w)
                .expect_err("invalid")
                .to_string()
        };
        assert!(bad(|w| w.delay_kind = 9).starts_with("env.delay_kind"));
        assert!(bad(|w| w.start = 0).starts_with("env.start"));
        assert!(bad(|w| w.max_delay = 5000).starts_with("env.max_delay"));
        assert!(bad(|w| w.obs_dim = 0).starts_with("env.obs_dim"));
        assert!(bad(|w| w.action_high.clear()).starts_with("env.action_high"));
    }
}
