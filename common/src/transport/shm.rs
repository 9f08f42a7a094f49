//! The shared-memory transport (iceoryx2, same host, same uid).
//!
//! Two publish–subscribe services per run, both carrying `[u8]` slices of the
//! `delayrl.v1` protobuf encoding:
//!
//! - `delayrl/<run>/actor_to_learner`: every actor publishes its [`v1::RecordBatch`]es,
//!   the learner subscribes. The service does not overflow and publishers retry until
//!   delivered: when the learner's buffer is full, an actor's `send` waits (flow
//!   control; nothing is dropped).
//! - `delayrl/<run>/learner_to_actor`: the learner publishes [`v1::PolicySnapshot`]s with
//!   a history of one, so an actor that joins late gets the newest at once; it
//!   overflows (an actor that did not read an old snapshot has no use for it).
//!
//! Batches are checked like gRPC's (run id, widths, finite numbers, delays) except for
//! step order, which the reconciler checks: see [`StreamCheck::unordered`].
//!
//! iceoryx2 keeps its state in `/dev/shm` and `/tmp/iceoryx2/`; every process of a run
//! must run as the same user.

use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use delayrl_proto::v1;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use prost::Message;
use tokio_util::sync::CancellationToken;

use super::{ActorLink, Hub, LearnerEndpoint, PolicyStore, StreamCheck, TransportError};

type Svc = ipc_threadsafe::Service;

/// Sizes of a run's shared-memory services.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ShmLimits {
    /// Actors that may be connected at once.
    pub max_actors: usize,
    /// Batches an actor may have in the learner's buffer before its `send` waits.
    pub buffer: usize,
}

impl Default for ShmLimits {
    fn default() -> Self {
        Self {
            max_actors: 32,
            buffer: 16,
        }
    }
}

fn shm_err(op: &'static str) -> impl FnOnce(&dyn std::fmt::Debug) -> TransportError {
    move |e| TransportError::Shm {
        op,
        cause: format!("{e:?}"),
    }
}

fn node() -> Result<Node<Svc>, TransportError> {
    // iceoryx2 reports its own failures on stderr; ours carry the context instead
    // (IOX2_LOG_LEVEL=warn shows them).
    set_log_level_from_env_or(LogLevel::Fatal);
    NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(|e| shm_err("creating an iceoryx2 node")(&e))
}

/// Removes what processes that died without cleaning up (a learner or actor killed
/// with SIGKILL) left of their iceoryx2 nodes, ports included, so a restarted learner
/// can take its run's services over while its actors still hold them.
fn remove_dead_nodes() {
    let _ = Node::<Svc>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state
            && let Err(e) = view.try_remove_stale_resources()
        {
            tracing::debug!("shm: a dead node's resources stay: {e:?}");
        }
        CallbackProgression::Continue
    });
}

fn service_name(run_id: &str, direction: &str) -> Result<ServiceName, TransportError> {
    super::valid_run_id(run_id).map_err(|cause| TransportError::Shm {
        op: "naming the run's services",
        cause,
    })?;
    ServiceName::new(&format!("delayrl/{run_id}/{direction}"))
        .map_err(|e| shm_err("service name")(&e))
}

/// The learner side: a thread that takes actors' batches into the hub, and the
/// publisher of snapshots.
#[derive(Debug)]
pub struct ShmEndpoint {
    // Field order is drop order: the publisher before the node that owns it.
    publisher: Publisher<Svc, [u8], ()>,
    /// Where snapshots come from, and the version last handed on.
    policies: Arc<PolicyStore>,
    published: u64,
    _policy_service: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, [u8], ()>,
    _node: Node<Svc>,
    stop: CancellationToken,
    closed: CancellationToken,
    ingest: Option<JoinHandle<()>>,
}

impl ShmEndpoint {
    /// Creates the run's services and starts taking batches into `hub`.
    pub fn start(hub: Hub, limits: ShmLimits) -> Result<Self, TransportError> {
        let run_id = hub.spec.run_id.clone();
        let policies_store = hub.policies.clone();
        remove_dead_nodes();
        let node = node()?;
        // Opened when it exists: the actors of a learner that crashed still hold the
        // services; a second live learner is refused at its publisher (one allowed).
        let policy_service = node
            .service_builder(&service_name(&run_id, "learner_to_actor")?)
            .publish_subscribe::<[u8]>()
            .max_publishers(1)
            .max_subscribers(limits.max_actors + 8)
            .max_nodes(limits.max_actors + 8)
            .history_size(1)
            .subscriber_max_buffer_size(1)
            .subscriber_max_borrowed_samples(1)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| shm_err("opening the learner_to_actor service")(&e))?;
        let publisher = policy_service
            .publisher_builder()
            .initial_max_slice_len(1 << 20)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(1)
            .create()
            .map_err(|e| {
                shm_err("creating the policy publisher (is another learner running this run id?)")(
                    &e,
                )
            })?;

        let stop = CancellationToken::new();
        let closed = hub.closed.clone();
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let token = stop.clone();
        let ingest = std::thread::Builder::new()
            .name("shm-ingest".into())
            .spawn(move || ingest_loop(hub, limits, token, ready_tx))
            .map_err(|e| TransportError::Shm {
                op: "starting the ingest thread",
                cause: e.to_string(),
            })?;
        match ready_rx.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return Err(e),
            Err(_) => {
                return Err(TransportError::Shm {
                    op: "starting the ingest thread",
                    cause: "the thread died before it was ready".into(),
                });
            }
        }
        Ok(Self {
            publisher,
            policies: policies_store,
            published: 0,
            _policy_service: policy_service,
            _node: node,
            stop,
            closed,
            ingest: Some(ingest),
        })
    }
}

fn ingest_loop(
    hub: Hub,
    limits: ShmLimits,
    stop: CancellationToken,
    ready: std::sync::mpsc::Sender<Result<(), TransportError>>,
) {
    let setup = || -> Result<_, TransportError> {
        let node = node()?;
        let service = node
            .service_builder(&service_name(&hub.spec.run_id, "actor_to_learner")?)
            .publish_subscribe::<[u8]>()
            .max_publishers(limits.max_actors)
            .max_subscribers(1)
            .max_nodes(limits.max_actors + 8)
            .history_size(0)
            .subscriber_max_buffer_size(limits.buffer)
            // One borrowed sample per actor: see the fairness note in the loop.
            .subscriber_max_borrowed_samples(1)
            .enable_safe_overflow(false)
            .open_or_create()
            .map_err(|e| shm_err("opening the actor_to_learner service")(&e))?;
        let subscriber: Subscriber<Svc, [u8], ()> = service
            .subscriber_builder()
            .buffer_size(limits.buffer)
            .create()
            .map_err(|e| shm_err("creating the record subscriber")(&e))?;
        Ok((node, service, subscriber))
    };
    let (_node, _service, subscriber) = match setup() {
        Ok(parts) => {
            let _ = ready.send(Ok(()));
            parts
        }
        Err(e) => {
            let _ = ready.send(Err(e));
            return;
        }
    };
    let mut check = StreamCheck::unordered();
    let mut idle = 0u32;
    // Fairness: iceoryx2's `receive` takes from the first connection that has data,
    // so one busy actor would starve the others. Each sample is kept (borrowed) after
    // it is taken; a connection at its borrow limit (one) is skipped, so the next
    // `receive` serves another actor. When every actor with data has been served
    // once, or none has data, the round's samples are released.
    let mut held = Vec::new();
    while !stop.is_cancelled() {
        match subscriber.receive() {
            Ok(Some(sample)) => {
                idle = 0;
                match hub.take_bytes(&mut check, sample.payload(), "shm") {
                    Ok(true) => {}
                    Ok(false) => return,
                    Err(r) => tracing::warn!("shm: refused a batch: {r}"),
                }
                held.push(sample);
            }
            Ok(None) if !held.is_empty() => held.clear(),
            Err(iceoryx2::port::ReceiveError::ExceedsMaxBorrows) => {
                held.clear();
            }
            Ok(None) => {
                idle = idle.saturating_add(1);
                match idle_pause(idle) {
                    None => std::hint::spin_loop(),
                    Some(pause) => std::thread::sleep(pause),
                }
            }
            Err(e) => {
                held.clear();
                tracing::warn!("shm: receive failed: {e:?}");
                std::thread::sleep(Duration::from_millis(1));
            }
        }
    }
}

/// How long the ingest thread waits after its `idle`-th empty `receive` in a row:
/// `None` is a spin. A stream's next batch is usually microseconds away, so it spins,
/// then sleeps 20 µs, then 200 µs; a learner that has heard nothing for about a second
/// (no actor yet, or all of them gone) sleeps 2 ms, so that an idle `serve` costs a
/// fraction of a percent of a core instead of ≈ 4 % (docs/benchmarks.md), for at most
/// 2 ms more latency on the first batch after the silence.
fn idle_pause(idle: u32) -> Option<Duration> {
    match idle {
        0..64 => None,
        64..1024 => Some(Duration::from_micros(20)),
        // ≈ 5000 sleeps of 200 µs (plus their wake-up overhead): about a second.
        1024..6144 => Some(Duration::from_micros(200)),
        _ => Some(Duration::from_millis(2)),
    }
}

impl Drop for ShmEndpoint {
    fn drop(&mut self) {
        self.stop.cancel();
        // The ingest thread may be waiting for room in the learner's queue.
        self.closed.cancel();
        if let Some(t) = self.ingest.take() {
            let _ = t.join();
        }
    }
}

impl LearnerEndpoint for ShmEndpoint {
    fn maintain(&mut self) -> Result<(), TransportError> {
        use iceoryx2::port::update_connections::UpdateConnections;
        self.publisher
            .update_connections()
            .map_err(|e| shm_err("connecting new actors")(&e))?;
        let Some(snapshot) = self.policies.latest() else {
            return Ok(());
        };
        if snapshot.version <= self.published {
            return Ok(());
        }
        let bytes = snapshot.encode_to_vec();
        let sample = self
            .publisher
            .loan_slice_uninit(bytes.len())
            .map_err(|e| shm_err("loaning a policy sample")(&e))?;
        sample
            .write_from_slice(&bytes)
            .send()
            .map_err(|e| shm_err("publishing a policy")(&e))?;
        self.published = snapshot.version;
        Ok(())
    }

    fn name(&self) -> &'static str {
        "shm"
    }
}

/// The actor side of the shared-memory transport.
#[derive(Debug)]
pub struct ShmActor {
    publisher: Publisher<Svc, [u8], ()>,
    subscriber: Subscriber<Svc, [u8], ()>,
    _records: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, [u8], ()>,
    _policies: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, [u8], ()>,
    _node: Node<Svc>,
    run_id: String,
    seen: u64,
    stall_limit: Duration,
    /// Test-only: calls of the publisher's backpressure handler, each a retry against
    /// a full learner buffer (so a test sees that `send` waits, without sleeping).
    #[cfg(test)]
    backpressure: Arc<std::sync::atomic::AtomicU64>,
}

/// How long an actor's `send` waits for a learner that takes nothing before it gives
/// up on it ([`TransportError::Disconnected`]): a learner that crashed leaves its
/// subscriber behind, and waiting for it would be waiting forever.
pub const STALL_LIMIT: Duration = Duration::from_secs(60);

impl ShmActor {
    /// Opens the run's services; [`TransportError::Unreachable`] when no learner runs
    /// `run_id` on this host.
    pub fn connect(run_id: &str, actor_id: u32) -> Result<Self, TransportError> {
        Self::connect_with(run_id, actor_id, STALL_LIMIT)
    }

    /// [`ShmActor::connect`] with another stall limit.
    pub fn connect_with(
        run_id: &str,
        _actor_id: u32,
        stall_limit: Duration,
    ) -> Result<Self, TransportError> {
        let node = node()?;
        #[cfg(test)]
        let backpressure = Arc::new(std::sync::atomic::AtomicU64::new(0));
        #[cfg(test)]
        let retries = backpressure.clone();
        let unreachable = |what: &str, e: &dyn std::fmt::Debug| TransportError::Unreachable {
            addr: format!("shm://{run_id}"),
            reason: format!("{what}: {e:?}"),
        };
        let records = node
            .service_builder(&service_name(run_id, "actor_to_learner")?)
            .publish_subscribe::<[u8]>()
            .open()
            .map_err(|e| unreachable("no learner serves this run id on this host", &e))?;
        let policies = node
            .service_builder(&service_name(run_id, "learner_to_actor")?)
            .publish_subscribe::<[u8]>()
            .open()
            .map_err(|e| unreachable("no learner serves this run id on this host", &e))?;
        let publisher = records
            .publisher_builder()
            .initial_max_slice_len(64 << 10)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            // While the learner's buffer is full: retry, yielding the core after a
            // short spin (the learner may need it), until the stall limit.
            .set_backpressure_handler(move |info: &iceoryx2::port::BackpressureInfo| {
                #[cfg(test)]
                retries.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                if info.elapsed_time > stall_limit {
                    return iceoryx2::port::BackpressureAction::DiscardDataAndFail;
                }
                if info.retries > 64 {
                    std::thread::sleep(Duration::from_micros(50));
                }
                iceoryx2::port::BackpressureAction::Retry
            })
            .max_loaned_samples(1)
            .create()
            .map_err(|e| unreachable("creating a record publisher (too many actors?)", &e))?;
        let subscriber = policies
            .subscriber_builder()
            .history_request(1)
            .buffer_size(1)
            .create()
            .map_err(|e| unreachable("creating a policy subscriber (too many actors?)", &e))?;
        Ok(Self {
            publisher,
            subscriber,
            _records: records,
            _policies: policies,
            _node: node,
            run_id: run_id.to_owned(),
            seen: 0,
            stall_limit,
            #[cfg(test)]
            backpressure,
        })
    }

    /// Test-only: calls of the publisher's backpressure handler so far (it is called
    /// over and over while `send` waits for room in the learner's buffer).
    #[cfg(test)]
    // Read by the conformance suite, which is built with both transports.
    #[cfg_attr(not(feature = "grpc"), allow(dead_code))]
    pub(super) fn backpressure_calls(&self) -> Arc<std::sync::atomic::AtomicU64> {
        self.backpressure.clone()
    }

    fn learner_alive(&self) -> bool {
        // The learner is the only subscriber of the records and the only publisher of
        // the snapshots.
        self._records.dynamic_config().number_of_subscribers() > 0
    }
}

impl ActorLink for ShmActor {
    fn send(&mut self, batch: &v1::RecordBatch) -> Result<(), TransportError> {
        let bytes = batch.encode_to_vec();
        let since = Instant::now();
        loop {
            if !self.learner_alive() {
                return Err(TransportError::Disconnected(format!(
                    "the learner of shm://{} is gone",
                    self.run_id
                )));
            }
            let sample = self
                .publisher
                .loan_slice_uninit(bytes.len())
                .map_err(|e| shm_err("loaning a record sample")(&e))?;
            let delivered = sample.write_from_slice(&bytes).send().map_err(|e| {
                TransportError::Disconnected(format!(
                    "sending records: {e:?} (the learner took nothing for {:?})",
                    self.stall_limit
                ))
            })?;
            if delivered > 0 {
                return Ok(());
            }
            // A learner is there but not yet connected to this (new) publisher: a busy
            // learner attaches it on its next receive. Send again rather than give up
            // the connection (each reconnection restarts every episode).
            if since.elapsed() >= self.stall_limit {
                return Err(TransportError::Disconnected(format!(
                    "the learner of shm://{} took nothing for {:?}",
                    self.run_id, self.stall_limit
                )));
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    fn poll_policy(&mut self) -> Result<Option<Arc<v1::PolicySnapshot>>, TransportError> {
        let mut newest: Option<Arc<v1::PolicySnapshot>> = None;
        loop {
            let sample = self
                .subscriber
                .receive()
                .map_err(|e| TransportError::Disconnected(format!("receiving policies: {e:?}")))?;
            let Some(sample) = sample else { break };
            let snap = v1::PolicySnapshot::decode(sample.payload()).map_err(|e| {
                crate::wire::WireError::Decode {
                    what: "PolicySnapshot",
                    reason: e.to_string(),
                }
            })?;
            if snap.version > self.seen {
                self.seen = snap.version;
                newest = Some(Arc::new(snap));
            }
        }
        Ok(newest)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::transport::{Inbound, IngestSpec};

    #[test]
    fn the_idle_back_off_spins_then_sleeps_longer_and_is_capped() {
        assert_eq!(idle_pause(1), None);
        assert_eq!(idle_pause(63), None);
        assert_eq!(idle_pause(64), Some(Duration::from_micros(20)));
        assert_eq!(idle_pause(1024), Some(Duration::from_micros(200)));
        assert_eq!(idle_pause(6144), Some(Duration::from_millis(2)));
        assert_eq!(idle_pause(u32::MAX), Some(Duration::from_millis(2)));
        // Never shorter after more silence, and about a second of short sleeps before
        // the long ones (so a stream that pauses briefly keeps its low latency).
        let mut slept = Duration::ZERO;
        let mut last = Duration::ZERO;
        for idle in 1..7000u32 {
            let p = idle_pause(idle).unwrap_or_default();
            assert!(p >= last, "idle {idle}: {p:?} after {last:?}");
            if p < Duration::from_millis(2) {
                slept += p;
            }
            last = p;
        }
        assert!(
            slept > Duration::from_millis(900) && slept < Duration::from_millis(1100),
            "{slept:?}"
        );
    }

    /// A hub for run `run_id` of 1-wide observations and actions, feeding `tx`.
    fn hub(run_id: &str, tx: crossbeam_channel::Sender<Inbound>) -> Hub {
        Hub {
            spec: Arc::new(IngestSpec {
                run_id: run_id.to_owned(),
                obs_dim: 1,
                action_dim: 1,
                max_delay: 0,
                max_batch_bytes: 1 << 20,
                external: None,
            }),
            tx,
            counters: Arc::default(),
            policies: Arc::default(),
            closed: Default::default(),
            turns: Default::default(),
        }
    }

    #[test]
    fn an_actor_gives_up_on_a_learner_that_takes_nothing() {
        let run_id = format!("stall-{}", std::process::id());
        // A queue of one that nobody reads: the ingest thread blocks, the shared
        // memory buffer fills, the actor's send waits — then gives up.
        let (tx, _rx) = crossbeam_channel::bounded(1);
        let _learner =
            ShmEndpoint::start(hub(&run_id, tx), ShmLimits::default()).expect("endpoint");
        let mut actor =
            ShmActor::connect_with(&run_id, 1, Duration::from_millis(300)).expect("actor");
        let batch = v1::RecordBatch {
            env: None,
            run_id,
            actor_id: 1,
            batch_seq: 0,
            records: Vec::new(),
        };
        let started = std::time::Instant::now();
        let mut sent = 0;
        let err = loop {
            match actor.send(&batch) {
                Ok(()) => sent += 1,
                Err(e) => break e,
            }
            assert!(sent < 1000, "the buffer never filled");
        };
        assert!(matches!(err, TransportError::Disconnected(_)), "{err}");
        assert!(err.to_string().contains("took nothing"), "{err}");
        assert!(sent >= 16, "the buffer holds {sent}");
        assert!(started.elapsed() >= Duration::from_millis(300));
    }

    #[test]
    fn a_second_live_learner_on_a_run_id_is_refused() {
        let run_id = format!("twice-{}", std::process::id());
        let hub = || hub(&run_id, crossbeam_channel::bounded(1).0);
        let first = ShmEndpoint::start(hub(), ShmLimits::default()).expect("first");
        let Err(e) = ShmEndpoint::start(hub(), ShmLimits::default()) else {
            panic!("a second learner is refused");
        };
        assert!(e.to_string().contains("another learner"), "{e}");
        drop(first);
        // Once the first is gone, the run id is free again.
        ShmEndpoint::start(hub(), ShmLimits::default()).expect("after the first");
    }
}
