//! How records travel from actors to the learner and policies back: one small trait
//! pair and three implementations.
//!
//! - Actor side, [`ActorLink`]: send a [`v1::RecordBatch`] (blocking while the learner is
//!   behind: a slow learner slows its actors down, nothing is dropped silently), and
//!   poll for the newest [`v1::PolicySnapshot`].
//! - Learner side, [`LearnerEndpoint`]: publish a snapshot to everyone on the transport.
//!   What arrives is checked ([`StreamCheck`]) and handed to the learner through one
//!   bounded queue shared by every endpoint ([`Hub`]), so a learner that stops taking
//!   records stops its actors, whichever transport they use.
//!
//! Implementations: [`inproc`] (one process, for tests), [`shm`] (iceoryx2 shared
//! memory, same host), [`grpc`] (tonic, across hosts). The bytes are the same on every
//! transport: the `delayrl.v1` protobuf encoding. The conformance suite in
//! `transport/conformance.rs` runs against all three.

use std::collections::HashMap;
use std::fmt;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use delayrl_proto::v1;

use crate::record::StepRecord;
use crate::wire::{self, WireError};

pub mod grpc;
pub mod inproc;
pub mod shm;

#[cfg(test)]
mod conformance;

/// Errors of a transport.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TransportError {
    /// The address is not `grpc://HOST:PORT` or `shm://RUN_ID`.
    #[error("learner address {addr:?}: {reason}")]
    Address {
        /// What was given.
        addr: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The learner cannot be reached (not started yet, or gone).
    #[error("learner {addr} is not reachable: {reason}")]
    Unreachable {
        /// The learner's address.
        addr: String,
        /// Why.
        reason: String,
    },
    /// The connection broke; the caller may reconnect.
    #[error("connection to the learner lost: {0}")]
    Disconnected(String),
    /// The learner refused what was sent (a bug in the sender: do not resend it).
    #[error("the learner rejected a batch: {0}")]
    Rejected(String),
    /// The shared-memory layer failed.
    #[error("shared memory: {0}")]
    Shm(String),
    /// A message that cannot be taken arrived (e.g. an undecodable snapshot).
    #[error(transparent)]
    Wire(#[from] WireError),
}

/// Where a learner is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LearnerAddr {
    /// gRPC at `host:port`.
    Grpc(String),
    /// iceoryx2 shared memory of the run with this id (same host, same uid).
    Shm(String),
}

impl fmt::Display for LearnerAddr {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LearnerAddr::Grpc(hp) => write!(f, "grpc://{hp}"),
            LearnerAddr::Shm(run) => write!(f, "shm://{run}"),
        }
    }
}

impl std::str::FromStr for LearnerAddr {
    type Err = TransportError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = |reason: &str| TransportError::Address {
            addr: s.to_owned(),
            reason: reason.to_owned(),
        };
        if let Some(rest) = s.strip_prefix("grpc://") {
            let (host, port) = rest
                .rsplit_once(':')
                .ok_or_else(|| bad("expected grpc://HOST:PORT"))?;
            if host.is_empty() || port.parse::<u16>().is_err() {
                return Err(bad("expected grpc://HOST:PORT with a port number"));
            }
            Ok(LearnerAddr::Grpc(rest.to_owned()))
        } else if let Some(run) = s.strip_prefix("shm://") {
            valid_run_id(run).map_err(|r| bad(&r))?;
            Ok(LearnerAddr::Shm(run.to_owned()))
        } else {
            Err(bad("expected grpc://HOST:PORT or shm://RUN_ID"))
        }
    }
}

/// A run id names shared-memory services: letters, digits, `-`, `_`, `.`; 1–64 long.
pub fn valid_run_id(id: &str) -> Result<(), String> {
    if id.is_empty() || id.len() > 64 {
        return Err(format!("run id {id:?} must be 1 to 64 characters"));
    }
    if let Some(c) = id
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.')))
    {
        return Err(format!(
            "run id {id:?} holds {c:?}; use letters, digits, '-', '_' or '.'"
        ));
    }
    Ok(())
}

/// The actor side of a transport.
pub trait ActorLink: Send {
    /// Sends a batch; blocks while the learner is behind.
    fn send(&mut self, batch: &v1::RecordBatch) -> Result<(), TransportError>;
    /// The newest snapshot not yet returned, if one arrived (does not block).
    fn poll_policy(&mut self) -> Result<Option<Arc<v1::PolicySnapshot>>, TransportError>;
    /// Waits up to `timeout` for a snapshot newer than any returned so far.
    fn wait_policy(
        &mut self,
        timeout: Duration,
    ) -> Result<Option<Arc<v1::PolicySnapshot>>, TransportError> {
        let deadline = std::time::Instant::now() + timeout;
        loop {
            if let Some(s) = self.poll_policy()? {
                return Ok(Some(s));
            }
            if std::time::Instant::now() >= deadline {
                return Ok(None);
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }
}

/// The learner side of a transport: records arrive through its [`Hub`].
pub trait LearnerEndpoint: Send {
    /// Publishes a snapshot to every actor and client of this transport.
    fn publish(&mut self, snapshot: &Arc<v1::PolicySnapshot>) -> Result<(), TransportError>;
    /// Housekeeping the learner calls every few milliseconds (shared memory: connect
    /// new actors and hand them the newest snapshot).
    fn maintain(&mut self) -> Result<(), TransportError> {
        Ok(())
    }
    /// The transport's name (`inproc`, `shm`, `grpc`) for logs.
    fn name(&self) -> &'static str;
}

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
}

/// Counters every endpoint of a learner adds to.
#[derive(Debug, Default)]
pub struct Counters {
    /// Batches taken.
    pub batches: AtomicU64,
    /// Records taken.
    pub records: AtomicU64,
    /// Batches refused (any [`Rejection`]).
    pub rejected_batches: AtomicU64,
    /// Of those: malformed, wrong width or out of order.
    pub malformed: AtomicU64,
    /// Of those: unknown run id.
    pub unknown_run: AtomicU64,
    /// Payload bytes taken.
    pub bytes: AtomicU64,
}

impl Counters {
    fn reject(&self, r: &Rejection) {
        self.rejected_batches.fetch_add(1, Ordering::Relaxed);
        match r {
            Rejection::UnknownRun { .. } => &self.unknown_run,
            _ => &self.malformed,
        }
        .fetch_add(1, Ordering::Relaxed);
    }
}

/// What every endpoint of one learner shares: the spec, the queue into the learner,
/// the counters, and the newest snapshot (for late joiners and `GetPolicy`).
#[derive(Debug, Clone)]
pub struct Hub {
    /// What is accepted.
    pub spec: Arc<IngestSpec>,
    /// The bounded queue into the learner.
    pub tx: crossbeam_channel::Sender<Inbound>,
    /// Counters.
    pub counters: Arc<Counters>,
    /// The latest snapshots published (newest last, a few kept).
    pub policies: Arc<PolicyStore>,
    /// Cancelled when the learner stops taking records: an endpoint waiting for room
    /// in the queue gives up instead of waiting forever.
    pub closed: tokio_util::sync::CancellationToken,
    /// Senders waiting for room are served in the order they came.
    pub turns: Arc<Turns>,
}

/// First come, first served among senders waiting for room in the queue: a ticket
/// each, served in ticket order (a thread that happens to be running when a slot
/// frees cannot take it ahead of those already waiting).
#[derive(Debug, Default)]
pub struct Turns {
    /// (next ticket to hand out, ticket being served)
    state: Mutex<(u64, u64)>,
    cv: std::sync::Condvar,
}

impl Turns {
    fn ticket(&self) -> u64 {
        let mut s = self.state.lock().unwrap_or_else(|p| p.into_inner());
        s.0 += 1;
        s.0 - 1
    }

    /// Waits until `ticket` is served (true), or until `give_up` says so (false).
    fn wait(&self, ticket: u64, give_up: impl Fn() -> bool) -> bool {
        let mut s = self.state.lock().unwrap_or_else(|p| p.into_inner());
        while s.1 != ticket {
            if give_up() {
                return false;
            }
            s = self
                .cv
                .wait_timeout(s, Duration::from_millis(50))
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
        true
    }

    /// The current ticket is done: serve the next.
    fn done(&self) {
        let mut s = self.state.lock().unwrap_or_else(|p| p.into_inner());
        s.1 += 1;
        self.cv.notify_all();
    }
}

impl Hub {
    /// Checks a batch that arrived as bytes and hands it on. `Err` when refused
    /// (counted); `Ok(false)` when the learner is gone.
    pub fn take_bytes(
        &self,
        check: &mut StreamCheck,
        bytes: &[u8],
        via: &'static str,
    ) -> Result<bool, Rejection> {
        let limit = self.spec.max_batch_bytes;
        let batch = if bytes.len() > limit {
            Err(Rejection::Malformed(WireError::TooLarge {
                what: "RecordBatch",
                size: bytes.len(),
                limit,
            }))
        } else {
            use prost::Message;
            v1::RecordBatch::decode(bytes).map_err(|e| {
                Rejection::Malformed(WireError::Decode {
                    what: "RecordBatch",
                    reason: e.to_string(),
                })
            })
        };
        match batch {
            Ok(b) => self.take(check, b, bytes.len(), via),
            Err(r) => {
                self.counters.reject(&r);
                Err(r)
            }
        }
    }

    /// Checks a decoded batch (`size`: its encoded bytes) and hands it on.
    pub fn take(
        &self,
        check: &mut StreamCheck,
        batch: v1::RecordBatch,
        size: usize,
        via: &'static str,
    ) -> Result<bool, Rejection> {
        let inbound = match check.check(&self.spec, batch, size, via) {
            Ok(i) => i,
            Err(r) => {
                self.counters.reject(&r);
                return Err(r);
            }
        };
        let c = &self.counters;
        c.batches.fetch_add(1, Ordering::Relaxed);
        c.records
            .fetch_add(inbound.records.len() as u64, Ordering::Relaxed);
        c.bytes.fetch_add(size as u64, Ordering::Relaxed);
        Ok(self.deliver(inbound))
    }

    /// Waits for room in the queue, senders served in the order they came ([`Turns`]);
    /// false when the learner is gone or closing.
    fn deliver(&self, mut inbound: Inbound) -> bool {
        use crossbeam_channel::SendTimeoutError;
        let ticket = self.turns.ticket();
        if !self.turns.wait(ticket, || self.closed.is_cancelled()) {
            // Closing: every waiting sender gives up, so the turn need not move on.
            return false;
        }
        let delivered = loop {
            match self.tx.send_timeout(inbound, Duration::from_millis(50)) {
                Ok(()) => break true,
                Err(SendTimeoutError::Disconnected(_)) => break false,
                Err(SendTimeoutError::Timeout(back)) => {
                    if self.closed.is_cancelled() {
                        break false;
                    }
                    inbound = back;
                }
            }
        };
        self.turns.done();
        delivered
    }
}

/// The newest snapshots a learner published, for late joiners and `GetPolicy`.
#[derive(Debug, Default)]
pub struct PolicyStore {
    kept: Mutex<Vec<Arc<v1::PolicySnapshot>>>,
}

/// How many past versions a [`PolicyStore`] answers for.
pub const POLICY_VERSIONS_KEPT: usize = 8;

impl PolicyStore {
    /// Adds a snapshot (versions must increase).
    pub fn put(&self, s: Arc<v1::PolicySnapshot>) {
        let mut kept = self.kept.lock().unwrap_or_else(|p| p.into_inner());
        kept.push(s);
        if kept.len() > POLICY_VERSIONS_KEPT {
            kept.remove(0);
        }
    }

    /// The newest snapshot.
    pub fn latest(&self) -> Option<Arc<v1::PolicySnapshot>> {
        self.kept
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .last()
            .cloned()
    }

    /// The snapshot of `version` (0: the newest), if still held.
    pub fn get(&self, version: u64) -> Option<Arc<v1::PolicySnapshot>> {
        let kept = self.kept.lock().unwrap_or_else(|p| p.into_inner());
        if version == 0 {
            return kept.last().cloned();
        }
        kept.iter().find(|s| s.version == version).cloned()
    }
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

    fn check(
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
                    !ended && r.step == last + 1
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
            seen.insert(slot, (r.key.episode_id, r.step, r.is_final()));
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

/// Connects an actor to the learner at `addr`; `token`: the bearer token a gRPC
/// learner requires (shared memory needs none: only the same user can open it).
pub fn connect(
    addr: &LearnerAddr,
    actor_id: u32,
    token: Option<&str>,
) -> Result<Box<dyn ActorLink>, TransportError> {
    Ok(match addr {
        LearnerAddr::Grpc(hp) => {
            Box::new(grpc::GrpcActor::connect_with_token(hp, actor_id, token)?)
        }
        LearnerAddr::Shm(run) => Box::new(shm::ShmActor::connect(run, actor_id)?),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses_parse_or_say_what_is_wrong() {
        assert_eq!(
            "grpc://127.0.0.1:50051".parse::<LearnerAddr>(),
            Ok(LearnerAddr::Grpc("127.0.0.1:50051".into()))
        );
        assert_eq!(
            "shm://run-1".parse::<LearnerAddr>(),
            Ok(LearnerAddr::Shm("run-1".into()))
        );
        for bad in [
            "http://x:1",
            "grpc://host",
            "grpc://:5",
            "shm://a b",
            "shm://",
        ] {
            let e = bad.parse::<LearnerAddr>().expect_err(bad).to_string();
            assert!(e.contains(bad), "{e}");
        }
    }

    #[test]
    fn the_store_answers_by_version() {
        let store = PolicyStore::default();
        assert!(store.latest().is_none());
        for v in 1..=10 {
            store.put(Arc::new(v1::PolicySnapshot {
                version: v,
                ..Default::default()
            }));
        }
        assert_eq!(store.get(0).map(|s| s.version), Some(10));
        assert_eq!(store.get(3).map(|s| s.version), Some(3));
        assert!(store.get(2).is_none(), "only the newest 8 are kept");
    }
}
