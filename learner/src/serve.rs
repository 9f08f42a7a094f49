//! `delayrl-learner serve`: the learner as a service.
//!
//! Actors on this host (iceoryx2 shared memory) and on any host (gRPC) stream their
//! records in; one training thread takes them from the shared bounded queue, drops
//! records whose policy is more than `max_policy_lag` versions old (with the rest of
//! their episode, counted), reconciles them, fills the replay and trains.
//!
//! **Rate limiting.** The trainer owes `update_ratio × (inserted env steps − warm-up)`
//! updates. While it owes more than `rate_slack` it takes no records, so the queue
//! fills and every actor's `send` waits; while it owes none it waits for records.
//! The ratio of updates to inserted steps therefore holds whatever the number of
//! actors: more actors make training faster only while the learner has time to spare.
//!
//! **Policies.** Snapshot 1 holds the initial weights with `warmup` set (actors act
//! uniformly at random); the end of the warm-up publishes one at once, then one every
//! `publish_every` updates, on every transport; the last has `run_finished` set.
//!
//! The run directory is the one-process trainer's (`config.toml`, `metrics.csv`,
//! TensorBoard events, `learning_curve.png`, `checkpoints/`), evaluations included;
//! a run stopped by its token (SIGINT/SIGTERM) writes a checkpoint before it returns.

use std::collections::HashMap;
use std::io::Write;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use delayrl_common::record::EpisodeKey;
use delayrl_common::transport::grpc::{ActSession, GrpcEndpoint, GrpcOptions, LearnerServices};
use delayrl_common::transport::shm::{ShmEndpoint, ShmLimits};
use delayrl_common::transport::{
    Counters, ExternalSlot, Hub, Inbound, IngestSpec, LearnerEndpoint, PolicyStore, ServerTls,
    TransportError,
};
use delayrl_common::wire::EnvDescription;
use delayrl_proto::v1;
use prost::Message;
use tokio_util::sync::CancellationToken;

use crate::config::TrainConfig;
use crate::reconcile::ReconciledStep;
use crate::train::{TrainError, TrainOptions, TrainSummary};
use crate::trainer::{Admit, LagFilter, LagVerdict, Trainer};
use delayrl_actor::policy::SnapshotPolicy;

pub mod act;
pub mod metrics;

/// The `[distributed]` table: actor processes, batches, publication, lag, rate.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DistributedSettings {
    /// Actor processes the launcher (`train`) starts; 0: one per core.
    pub actors: u32,
    /// Records an actor sends per batch.
    pub actor_batch: u32,
    /// Gradient updates between published policy snapshots.
    pub publish_every: u64,
    /// Records chosen by a policy more than this many versions older than the newest
    /// published are dropped (with the rest of their episode), counted.
    pub max_policy_lag: u64,
    /// How many updates the trainer may owe (update ratio × inserted steps − updates
    /// done) before it stops taking records, so actors wait.
    pub rate_slack: u64,
    /// `Act` streams served at once (each holds a policy network); more are refused
    /// with `RESOURCE_EXHAUSTED` until one ends.
    pub max_act_sessions: u32,
    /// Seconds an actor may send nothing before what the learner holds of its open
    /// episodes is freed (counted in `evicted`): an actor that stopped mid-episode.
    pub actor_timeout_s: u64,
    /// gRPC connections served at once; more are closed as they come (counted).
    pub max_connections: u32,
    /// Seconds a gRPC call has until its answer starts (a unary call's answer, a
    /// stream's opening); then it is cut.
    pub call_timeout_s: u64,
    /// Record batches a gRPC actor may have sent and not yet seen acknowledged: what a
    /// slow learner can have waiting from each actor (lag), against what one stream
    /// carries over a long round trip (at most this × `actor_batch` records per RTT).
    pub actor_in_flight: u32,
}

impl Default for DistributedSettings {
    fn default() -> Self {
        Self {
            actors: 0,
            actor_batch: 32,
            publish_every: 100,
            max_policy_lag: 50,
            rate_slack: 256,
            max_act_sessions: 64,
            actor_timeout_s: 60,
            max_connections: 256,
            call_timeout_s: 30,
            actor_in_flight: delayrl_common::transport::grpc::MAX_IN_FLIGHT_BATCHES as u32,
        }
    }
}

/// The largest record batch taken, in bytes.
pub const MAX_BATCH_BYTES: usize = 16 << 20;

/// Batches the ingest queue holds before actors wait. Small on purpose: every batch
/// waiting anywhere between an actor and the trainer was chosen by an older policy
/// (with 16 here and 16 per actor in shared memory, a 2-actor InvertedPendulum run
/// trained on data ≈ 1 500 updates old and learned visibly slower).
pub const INGEST_QUEUE: usize = 4;

/// Batches each actor may have in the shared-memory buffer (same reason).
pub const SHM_BUFFER: usize = 2;

/// Called once the transports are up.
pub type OnReady = Box<dyn FnOnce(&Ready) + Send>;

/// What a learner serving a run was told.
pub struct ServeOptions {
    /// gRPC address to listen on (port 0: any free port); none: no gRPC.
    pub listen: Option<SocketAddr>,
    /// Serve actors on this host over shared memory.
    pub shm: bool,
    /// The run id actors and clients name.
    pub run_id: String,
    /// Progress bar, resume.
    pub train: TrainOptions,
    /// Cancelled: finish the current step, checkpoint, stop.
    pub stop: CancellationToken,
    /// Called once the transports are up.
    pub on_ready: Option<OnReady>,
    /// Debugging and tests: write every record taken (`ingest.pb`, length-delimited
    /// `RecordBatch`es) and every reconciled step (`transitions.jsonl`) to the run dir.
    pub dump: bool,
    /// The bearer token every gRPC call must carry (none: no check).
    pub token: Option<String>,
    /// Serve gRPC over TLS (mutual TLS with a client CA); none: plain HTTP/2.
    pub tls: Option<ServerTls>,
    /// Serve Prometheus text (`GET /metrics`) here.
    pub metrics: Option<SocketAddr>,
    /// Also serve the gRPC health service alone, in plain text, here.
    pub health_listen: Option<SocketAddr>,
    /// Once the run is over, go on serving its final policy (`GetPolicy`, `Act`,
    /// `Status`, health) until `stop`, instead of returning.
    pub keep_serving: bool,
    /// Actor processes on this host (they share its cores with the learner; what
    /// `learner_threads = "auto"` leaves them).
    pub local_actors: usize,
}

impl std::fmt::Debug for ServeOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ServeOptions")
            .field("listen", &self.listen)
            .field("shm", &self.shm)
            .field("run_id", &self.run_id)
            .field("dump", &self.dump)
            .field("tls", &self.tls.is_some())
            .finish_non_exhaustive()
    }
}

/// Where a learner is reachable.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Ready {
    /// The run id.
    pub run_id: String,
    /// The gRPC address bound, if any.
    pub grpc: Option<SocketAddr>,
    /// That gRPC is served over TLS (`grpcs://`).
    pub tls: bool,
    /// The metrics address bound, if any.
    pub metrics: Option<SocketAddr>,
    /// The plain-text health address bound, if any.
    pub health: Option<SocketAddr>,
    /// Shared memory is served.
    pub shm: bool,
}

/// What the gRPC services read: a status board the training thread refreshes, and
/// the policy store for `Act`.
#[derive(Debug)]
struct Board {
    /// Refreshed by the training thread every 250 ms (and the policy version at
    /// every publication).
    status: Mutex<v1::StatusResponse>,
    /// The transports' own counters, read live by [`Board::status`] (a refusal shows
    /// at once, not at the next refresh); the refresh writes only the training
    /// thread's.
    counters: Arc<Counters>,
    store: Arc<PolicyStore>,
    seed: u64,
    sessions: AtomicU64,
    /// `Act` sessions open now, and the most allowed.
    open: Arc<AtomicU64>,
    max_open: u64,
}

/// One open `Act` session's place; freed when the session (and its stream) ends.
#[derive(Debug)]
pub(crate) struct SessionSlot(Arc<AtomicU64>);

impl SessionSlot {
    /// A place among at most `max` open ones, if one is free.
    fn take(open: &Arc<AtomicU64>, max: u64) -> Option<Self> {
        open.fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| {
            (n < max).then_some(n + 1)
        })
        .ok()
        .map(|_| Self(open.clone()))
    }
}

impl Drop for SessionSlot {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

impl LearnerServices for Board {
    fn status(&self) -> v1::StatusResponse {
        let mut st = self
            .status
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone();
        let c = &self.counters;
        let counters = st.counters.get_or_insert_with(Default::default);
        counters.records = c.records.load(Ordering::Relaxed);
        counters.rejected_batches = c.rejected_batches.load(Ordering::Relaxed);
        counters.internal_errors = c.internal_errors.load(Ordering::Relaxed);
        counters.refused_connections = c.refused_connections.load(Ordering::Relaxed);
        // The refresh holds the reconciler's malformed records; the transports' add.
        counters.malformed += c.malformed.load(Ordering::Relaxed);
        st
    }

    fn act_session(&self, start: &v1::ActStart) -> Result<Box<dyn ActSession>, tonic::Status> {
        let snap = self.store.get(start.policy_version).ok_or_else(|| {
            tonic::Status::not_found(format!(
                "policy version {} is not held",
                start.policy_version
            ))
        })?;
        let slot = SessionSlot::take(&self.open, self.max_open).ok_or_else(|| {
            tonic::Status::resource_exhausted(format!(
                "{} Act sessions are open, the most this learner serves (distributed.max_act_sessions)",
                self.max_open
            ))
        })?;
        let n = self.sessions.fetch_add(1, Ordering::Relaxed);
        let policy = SnapshotPolicy::from_snapshot(
            &snap,
            delayrl_common::seed::derive(self.seed, delayrl_common::seed::Stream::ActSession(n)),
        )
        .map_err(|e| tonic::Status::internal(e.to_string()))?;
        Ok(Box::new(
            act::Session::new(
                policy,
                self.store.clone(),
                start.policy_version == 0,
                start.deterministic,
            )
            .holding(slot),
        ))
    }
}

fn transport_err(e: TransportError) -> TrainError {
    TrainError::Missing(format!("transport: {e}"))
}

/// Files for `dump`.
struct Dump {
    ingest: std::io::BufWriter<std::fs::File>,
    transitions: std::io::BufWriter<std::fs::File>,
    path: PathBuf,
}

impl Dump {
    fn open(run_dir: &Path) -> Result<Self, TrainError> {
        let open = |name: &str| {
            let path = run_dir.join(name);
            std::fs::File::create(&path)
                .map(std::io::BufWriter::new)
                .map_err(|source| TrainError::Io { path, source })
        };
        Ok(Self {
            ingest: open("ingest.pb")?,
            transitions: open("transitions.jsonl")?,
            path: run_dir.to_owned(),
        })
    }

    fn io(&self) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
        move |source| TrainError::Io {
            path: self.path.clone(),
            source,
        }
    }

    fn records(&mut self, b: &Inbound) -> Result<(), TrainError> {
        let wire = v1::RecordBatch {
            env: None,
            run_id: String::new(),
            actor_id: b.actor_id,
            batch_seq: b.batch_seq,
            records: b.records.iter().map(v1::StepRecord::from).collect(),
        };
        let bytes = wire.encode_length_delimited_to_vec();
        self.ingest.write_all(&bytes).map_err(self.io())
    }

    fn step(&mut self, s: &ReconciledStep) -> Result<(), TrainError> {
        let line = transition_json(s);
        writeln!(self.transitions, "{line}").map_err(self.io())
    }

    fn flush(&mut self) -> Result<(), TrainError> {
        self.ingest.flush().map_err(self.io())?;
        self.transitions.flush().map_err(self.io())
    }
}

/// One reconciled step as a JSON line (the `transitions.jsonl` format).
pub fn transition_json(s: &ReconciledStep) -> String {
    serde_json::json!({
        "actor_id": s.key.actor_id,
        "env_id": s.key.env_id,
        "episode_id": s.key.episode_id,
        "step": s.step,
        "state": s.state,
        "delay": s.delay,
        "action": s.action,
        "reward": s.reward,
        "terminated": s.terminated,
        "truncated": s.truncated,
        "policy_version": s.policy_version,
    })
    .to_string()
}

/// The training thread's side of ingest: the policy-lag filter, the dump, episode
/// returns from the reconciled rewards, when each actor was last heard from.
struct Intake {
    lag: LagFilter,
    dump: Option<Dump>,
    episode_returns: HashMap<EpisodeKey, f64>,
    finished: Vec<f64>,
    last_seen: HashMap<u32, Instant>,
}

impl Intake {
    fn flush(&mut self) -> Result<(), TrainError> {
        self.dump.as_mut().map_or(Ok(()), Dump::flush)
    }

    fn take(&mut self, b: Inbound, trainer: &mut Trainer, version: u64) -> Result<(), TrainError> {
        let (actor_id, batch_seq, batch_records, via) =
            (b.actor_id, b.batch_seq, b.records.len(), b.via);
        self.last_seen.insert(b.actor_id, Instant::now());
        let mut b = b;
        let records = std::mem::take(&mut b.records);
        let mut kept = Inbound {
            records: Vec::with_capacity(records.len()),
            ..b
        };
        for r in records {
            match self.lag.check(&r, version) {
                LagVerdict::Keep => kept.records.push(r),
                LagVerdict::Drop => {}
                LagVerdict::Abandon => {
                    trainer.abandon(&r.key);
                    self.episode_returns.remove(&r.key);
                }
            }
        }
        if let Some(d) = self.dump.as_mut() {
            d.records(&kept)?;
        }
        let (dump, returns, finished) = (
            &mut self.dump,
            &mut self.episode_returns,
            &mut self.finished,
        );
        trainer.ingest(kept.records, &mut |s| {
            if let Some(d) = dump.as_mut() {
                d.step(s)?;
            }
            let ret = returns.entry(s.key).or_insert(0.0);
            *ret += s.reward;
            if s.is_final() {
                finished.push(*ret);
                returns.remove(&s.key);
            }
            Ok(())
        })?;
        for ret in self.finished.drain(..) {
            trainer.episode_finished(ret);
        }
        // After the batch is in: `unfinished` says whether the sender holds an episode
        // here that its next new one would cut short (read by the kill tests).
        tracing::trace!(
            actor_id,
            batch_seq,
            records = batch_records,
            via,
            unfinished = trainer.unfinished_of(actor_id),
            "batch"
        );
        // An actor dropped from the contact map is forgotten as a silent one would be:
        // nothing would free its open episodes later.
        for id in cap_maps(&mut self.episode_returns, &mut self.last_seen) {
            trainer.forget_actor(id);
        }
        Ok(())
    }
}

/// Keeps the maps keyed by the senders' ids bounded: the partial returns of episodes
/// (at most as many as the reconciler holds open: beyond, they go, as the reconciler's
/// own would) and the actors' last contact (beyond [`MAX_TRACKED_ACTORS`], those
/// unheard of for a minute, then the longest silent). Returns the actors dropped.
fn cap_maps(
    returns: &mut HashMap<EpisodeKey, f64>,
    last_seen: &mut HashMap<u32, Instant>,
) -> Vec<u32> {
    if returns.len() > crate::reconcile::MAX_OPEN_EPISODES {
        returns.clear();
    }
    let mut dropped = Vec::new();
    if last_seen.len() > MAX_TRACKED_ACTORS {
        let now = Instant::now();
        last_seen.retain(|id, t| {
            let keep = now.duration_since(*t) < Duration::from_secs(60);
            if !keep {
                dropped.push(*id);
            }
            keep
        });
        if last_seen.len() > MAX_TRACKED_ACTORS {
            let mut by_age: Vec<(Instant, u32)> =
                last_seen.iter().map(|(id, t)| (*t, *id)).collect();
            by_age.sort_unstable();
            for (_, id) in &by_age[..by_age.len() - MAX_TRACKED_ACTORS] {
                last_seen.remove(id);
                dropped.push(*id);
            }
        }
    }
    dropped
}

impl Intake {
    /// Frees what the learner holds of the open episodes of every actor silent for
    /// `timeout` (an actor that stopped mid-episode): the reconciler's waiting records,
    /// the episodes' partial returns, the actor's entry. Returns the actors forgotten.
    fn forget_silent(&mut self, trainer: &mut Trainer, timeout: Duration) -> Vec<u32> {
        let now = Instant::now();
        let silent: Vec<u32> = self
            .last_seen
            .iter()
            .filter(|(_, t)| now.duration_since(**t) >= timeout)
            .map(|(id, _)| *id)
            .collect();
        for id in &silent {
            let (episodes, records) = trainer.forget_actor(*id);
            self.last_seen.remove(id);
            self.episode_returns.retain(|k, _| k.actor_id != *id);
            tracing::info!(
                actor_id = id,
                episodes,
                records,
                "actor silent for {timeout:?}: its open episodes were freed"
            );
        }
        silent
    }
}

/// Actors whose last contact `Intake` remembers before it forgets the silent ones.
const MAX_TRACKED_ACTORS: usize = 4096;

/// The transports a learner serves on, the policy store they publish from and the
/// status board its gRPC services and `/metrics` read.
struct Service {
    endpoints: Vec<Box<dyn LearnerEndpoint>>,
    store: Arc<PolicyStore>,
    board: Arc<Board>,
    counters: Arc<Counters>,
    rx: crossbeam_channel::Receiver<Inbound>,
    /// Cancelled at the end: ingest threads waiting for room in the queue give up.
    closing: CancellationToken,
    _metrics: tokio_util::sync::DropGuard,
    /// The update and broadcast histograms `/metrics` shows.
    timings: Arc<metrics::Timings>,
    ready: Ready,
    /// The policy store's subscribers that are no client's: the gRPC endpoint's own
    /// (it clones it for each `WatchPolicy` call), one while it serves.
    own_subscribers: usize,
    last_maintain: Instant,
    /// When the status was last refreshed, and the env steps and updates then.
    rate: (Instant, u64, u64),
}

/// How long a closing learner serves the end of its run at most, for its actors to
/// get the last snapshot ([`Service::close`]): a client that keeps a `WatchPolicy`
/// stream open does not hold it longer.
const CLOSE_LINGER_MAX: Duration = Duration::from_secs(10);

/// A closing learner serves until no batch has come for this long (so at least this
/// long): what it takes an actor blocked in `send` to get through, read the last
/// snapshot and send its last records.
const CLOSE_QUIET: Duration = Duration::from_millis(300);

impl Service {
    /// Starts shared memory and gRPC (as `opts` asks) and the metrics listener, for
    /// a run of `cfg` whose env has `dims` (observation, action widths), or whose
    /// external env is described in `external` (now or by its first actor).
    fn start(
        cfg: &TrainConfig,
        dims: (usize, usize),
        external: Option<Arc<ExternalSlot>>,
        opts: &ServeOptions,
    ) -> Result<Self, TrainError> {
        let (tx, rx) = crossbeam_channel::bounded::<Inbound>(INGEST_QUEUE);
        let counters = Arc::new(Counters::default());
        let store = Arc::new(PolicyStore::default());
        let hub = Hub {
            spec: Arc::new(IngestSpec {
                run_id: opts.run_id.clone(),
                obs_dim: dims.0,
                action_dim: dims.1,
                max_delay: cfg.env.delay.max,
                max_batch_bytes: MAX_BATCH_BYTES,
                external,
            }),
            tx,
            counters: counters.clone(),
            policies: store.clone(),
            closed: CancellationToken::new(),
            turns: Default::default(),
        };
        let board = Arc::new(Board {
            status: Mutex::new(v1::StatusResponse {
                run_id: opts.run_id.clone(),
                ..Default::default()
            }),
            counters: counters.clone(),
            store: store.clone(),
            seed: cfg.run.seed,
            sessions: AtomicU64::new(0),
            open: Arc::default(),
            max_open: u64::from(cfg.distributed.max_act_sessions),
        });
        let mut endpoints: Vec<Box<dyn LearnerEndpoint>> = Vec::new();
        if opts.shm {
            let limits = ShmLimits {
                max_actors: (cfg.distributed.actors as usize)
                    .max(crate::hardware::available_cores())
                    .max(8)
                    + 8,
                buffer: SHM_BUFFER,
            };
            endpoints.push(Box::new(
                ShmEndpoint::start(hub.clone(), limits).map_err(transport_err)?,
            ));
        }
        let (mut grpc, mut health) = (None, None);
        if let Some(listen) = opts.listen {
            let e = GrpcEndpoint::start_with(
                hub.clone(),
                listen,
                board.clone(),
                GrpcOptions {
                    token: opts.token.clone(),
                    tls: opts.tls.clone(),
                    max_connections: cfg.distributed.max_connections as usize,
                    call_timeout: Duration::from_secs(cfg.distributed.call_timeout_s),
                    health_listen: opts.health_listen,
                },
            )
            .map_err(transport_err)?;
            grpc = Some(e.local_addr());
            health = e.health_addr();
            endpoints.push(Box::new(e));
        }
        let metrics_stop = CancellationToken::new();
        let timings = Arc::new(metrics::Timings::default());
        let metrics = match opts.metrics {
            Some(listen) => Some(
                metrics::start(listen, board.clone(), timings.clone(), metrics_stop.clone())
                    .map_err(|source| TrainError::Io {
                        path: PathBuf::from(format!("metrics listener {listen}")),
                        source,
                    })?,
            ),
            None => None,
        };
        let now = Instant::now();
        Ok(Self {
            endpoints,
            store,
            board,
            counters,
            rx,
            closing: hub.closed.clone(),
            _metrics: metrics_stop.drop_guard(),
            timings,
            ready: Ready {
                run_id: opts.run_id.clone(),
                grpc,
                tls: opts.tls.is_some(),
                metrics,
                health,
                shm: opts.shm,
            },
            own_subscribers: usize::from(grpc.is_some()),
            last_maintain: now,
            rate: (now, 0, 0),
        })
    }

    /// The endpoints' housekeeping (alone, before there is a trainer).
    fn maintain_endpoints(&mut self) {
        for e in self.endpoints.iter_mut() {
            if let Err(err) = e.maintain() {
                tracing::warn!("{}: {err}", e.name());
            }
        }
    }

    /// Publishes: into the store (the one way to publish: `GetPolicy`, `Act`, gRPC
    /// watchers read it), then every endpoint hands it on at once. `updates` are the
    /// trainer's gradient updates at publication.
    fn publish(&mut self, snap: Arc<v1::PolicySnapshot>, updates: u64) {
        let (version, env_steps) = (snap.version, snap.learner_env_steps);
        let started = Instant::now();
        self.store.put(snap);
        // `Status` says so at once, with the env steps and updates the snapshot was
        // published at (the rest of the board is refreshed every 250 ms): a client
        // that sees this version never sees older counts beside it.
        {
            let mut st = self.board.status.lock().unwrap_or_else(|p| p.into_inner());
            st.policy_version = version;
            st.env_steps = st.env_steps.max(env_steps);
            st.updates = st.updates.max(updates);
        }
        for e in self.endpoints.iter_mut() {
            if let Err(err) = e.maintain() {
                tracing::warn!("{}: publishing policy {version} failed: {err}", e.name());
            }
        }
        self.timings.broadcast.observe(started.elapsed());
    }

    /// Every 5 ms: the endpoints' housekeeping; every 250 ms: the status board.
    fn maintain(&mut self, t: &Trainer, intake: &Intake, version: u64) {
        if self.last_maintain.elapsed() < Duration::from_millis(5) {
            return;
        }
        self.last_maintain = Instant::now();
        self.maintain_endpoints();
        if self.rate.0.elapsed() < Duration::from_millis(250) {
            return;
        }
        let dt = self.rate.0.elapsed().as_secs_f64();
        let (env_steps, updates) = (t.state().env_steps, t.agent().updates());
        let mut st = self.board.status.lock().unwrap_or_else(|p| p.into_inner());
        st.env_steps = env_steps;
        st.updates = updates;
        st.policy_version = version;
        st.connected_actors = intake
            .last_seen
            .values()
            .filter(|t| t.elapsed() < Duration::from_secs(10))
            .count() as u32;
        st.env_steps_per_s = (env_steps - self.rate.1) as f64 / dt;
        st.updates_per_s = (updates - self.rate.2) as f64 / dt;
        let rs = t.reconciler_stats();
        // The training thread's counters; `Board::status` adds the transports' live.
        st.counters = Some(v1::RecordCounters {
            duplicates: rs.duplicates,
            gaps: rs.gaps,
            malformed: rs.malformed,
            stale: intake.lag.stale(),
            evicted_episodes: rs.evicted,
            ..Default::default()
        });
        self.rate = (Instant::now(), env_steps, updates);
    }

    /// Open gRPC `WatchPolicy` streams: clients that may still be waiting for a
    /// snapshot.
    fn policy_watchers(&self) -> usize {
        self.store
            .subscribers()
            .saturating_sub(self.own_subscribers)
    }

    /// Serves the end of the run until its actors have the last snapshot (published
    /// before, `run_finished` set; `last_published`), at most [`CLOSE_LINGER_MAX`],
    /// then closes every transport.
    ///
    /// Nothing tells the learner that a snapshot arrived, but it sees who still
    /// listens and who still sends. A gRPC actor ends its `WatchPolicy` stream once it
    /// has read `run_finished` (its link is dropped as its run returns) or once it is
    /// gone, so the learner waits until no such stream is open. Shared memory puts the
    /// snapshot into the buffer of every connected actor at publication, where it
    /// stays readable after the learner is gone (iceoryx2 keeps what a departed
    /// publisher delivered): such an actor needs only that a `send` it is blocked in
    /// gets through. So all the while every transport is maintained
    /// (an actor that connects now still gets the snapshot) and the queue is drained
    /// (blocked sends complete; what comes is not for this run any more), until no
    /// batch has come for [`CLOSE_QUIET`].
    fn close(mut self, last_published: bool) {
        let started = Instant::now();
        let mut last_batch = started;
        loop {
            for e in self.endpoints.iter_mut() {
                let _ = e.maintain();
            }
            while self.rx.try_recv().is_ok() {
                last_batch = Instant::now();
            }
            let watchers = if last_published {
                self.policy_watchers()
            } else {
                0
            };
            if watchers == 0 && last_batch.elapsed() >= CLOSE_QUIET {
                break;
            }
            if started.elapsed() >= CLOSE_LINGER_MAX {
                if watchers > 0 {
                    tracing::warn!(
                        "closing with {watchers} WatchPolicy streams still open after {CLOSE_LINGER_MAX:?}: their clients may not have the end of the run"
                    );
                } else {
                    tracing::warn!(
                        "closing while records still come after {CLOSE_LINGER_MAX:?}: an actor may not have the end of the run"
                    );
                }
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        tracing::debug!(lingered = ?started.elapsed(), "closing the transports");
        self.closing.cancel();
    }
}

/// Serves a run until `total_steps` env steps are inserted or `stop` is cancelled:
/// transports feeding the [`Trainer`], a snapshot at the warm-up's end and every
/// `publish_every` updates, records taken as the [`crate::trainer::RateLimiter`] allows.
pub fn serve(
    cfg: &TrainConfig,
    run_dir: &Path,
    mut opts: ServeOptions,
) -> Result<TrainSummary, TrainError> {
    let (mut t, mut svc) = open(cfg, run_dir, &mut opts)?;
    let cfg = t.config().clone();
    // Versions go on from a resumed run's: its checkpoint holds the last version
    // published before it, and one more (the final `run_finished` snapshot) may have
    // followed, so a resumed service starts two on. Never reused within a run.
    let mut version = match t.state().policy_version {
        0 => 1,
        last => last + 2,
    };
    svc.publish(
        Arc::new(t.snapshot(&opts.run_id, version)),
        t.agent().updates(),
    );
    tracing::info!(
        run_id = %svc.ready.run_id, grpc = ?svc.ready.grpc, shm = svc.ready.shm,
        env = %cfg.env.id, delay = %cfg.env.delay, method = %cfg.agent.method, algo = %cfg.agent.algo,
        device = %cfg.agent.device, precision = ?cfg.agent.precision, learner_threads = cfg.learner_threads(), torch_threads = cfg.torch_threads(), fast_path = t.agent().fast(),
        "serving"
    );
    if let Some(cb) = opts.on_ready.take() {
        cb(&svc.ready);
    }
    svc.rate = (Instant::now(), t.state().env_steps, t.agent().updates());
    let mut intake = Intake {
        lag: LagFilter::new(cfg.distributed.max_policy_lag),
        dump: opts.dump.then(|| Dump::open(run_dir)).transpose()?,
        episode_returns: HashMap::new(),
        finished: Vec::new(),
        last_seen: HashMap::new(),
    };
    let mut last_publish = t.agent().updates();
    let mut warm = t.warming_up();
    let actor_timeout = Duration::from_secs(cfg.distributed.actor_timeout_s);
    let mut last_silence_check = Instant::now();
    let mut last_batch = Instant::now();
    // A finished run started again (a restarted container with --auto-resume) has
    // nothing left to do: no second evaluation of the same policy, no new rows.
    let finished_before = t.all_in();
    if finished_before {
        tracing::info!(
            env_steps = t.state().env_steps,
            "the run had finished: nothing to train"
        );
    }
    while !finished_before && !opts.stop.is_cancelled() {
        svc.maintain(&t, &intake, version);
        if last_silence_check.elapsed() >= Duration::from_millis(500) {
            last_silence_check = Instant::now();
            intake.forget_silent(&mut t, actor_timeout);
        }
        if warm && !t.warming_up() {
            warm = false;
            t.learning_started();
            version += 1;
            svc.publish(
                Arc::new(t.snapshot(&opts.run_id, version)),
                t.agent().updates(),
            );
            last_publish = t.agent().updates();
        }
        let (owed, all_in) = (t.owed(), t.all_in());
        let update_started = Instant::now();
        let updated = owed > 0 && t.update();
        if updated {
            svc.timings.update.observe(update_started.elapsed());
        }
        if updated && t.agent().updates() - last_publish >= cfg.distributed.publish_every {
            last_publish = t.agent().updates();
            version += 1;
            svc.publish(
                Arc::new(t.snapshot(&opts.run_id, version)),
                t.agent().updates(),
            );
        }
        let batch = match t.limiter().admit(owed, updated, all_in) {
            Admit::Nothing => None,
            Admit::One => svc.rx.try_recv().ok(),
            // A batch ends the wait at once; the timeout is the cadence of the loop's
            // housekeeping (transports, status, stop), slower after a second of
            // silence so that an idle `serve` does not wake 200 times a second.
            Admit::Wait => match svc.rx.recv_timeout(idle_wait(last_batch.elapsed())) {
                Ok(b) => Some(b),
                Err(crossbeam_channel::RecvTimeoutError::Timeout) => None,
                Err(crossbeam_channel::RecvTimeoutError::Disconnected) => break,
            },
        };
        if let Some(b) = batch {
            last_batch = Instant::now();
            intake.take(b, &mut t, version)?;
        }
        t.progress();
        // The run ends once every step is in and every update owed is done (or no
        // update is possible: too little data for a batch).
        let at_end = all_in && (!updated || owed <= 1);
        if (t.eval_due() && !t.all_in()) || at_end {
            t.evaluate()?;
            t.scalar("charts/policy_version", version as f64)?;
            t.scalar("charts/stale_records", intake.lag.stale() as f64)?;
            let mean_lag = intake.lag.take_mean_lag();
            t.scalar("charts/policy_lag", mean_lag)?;
            tracing::info!(
                policy_lag = format!("{mean_lag:.1}"),
                version,
                "policy lag (versions, mean since the last evaluation)"
            );
            intake.flush()?;
            if at_end {
                t.checkpoint_if_due()?;
                break;
            }
        }
        t.checkpoint_if_due()?;
    }
    if opts.stop.is_cancelled() && t.state().env_steps > 0 {
        // Stopped early (SIGINT/SIGTERM): keep what was learned; `--resume` continues.
        let dir = t.checkpoint()?;
        tracing::info!(env_steps = t.state().env_steps, checkpoint = %dir.display(), "stopped; checkpoint written");
    }
    // The last snapshot tells actors the run is over.
    version += 1;
    let mut last = t.snapshot(&opts.run_id, version);
    last.run_finished = true;
    svc.publish(Arc::new(last), t.agent().updates());
    intake.flush()?;
    if opts.keep_serving && !opts.stop.is_cancelled() {
        tracing::info!(
            policy_version = version,
            "run finished; serving its final policy until stopped (--keep-serving)"
        );
        while !opts.stop.is_cancelled() {
            svc.maintain(&t, &intake, version);
            // Records that come after the end are not for this run any more.
            while svc.rx.try_recv().is_ok() {}
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    let rejected = svc.counters.rejected_batches.load(Ordering::Relaxed);
    svc.close(true);
    let rs = t.reconciler_stats();
    tracing::info!(
        env_steps = t.state().env_steps,
        updates = t.agent().updates(),
        policy_version = version,
        stale = intake.lag.stale(),
        rejected_batches = rejected,
        // What actors that died mid-episode cost: their episodes cut short, and the
        // steps that were waiting for the rest of them.
        incomplete_episodes = rs.incomplete + rs.evicted,
        dropped_steps = rs.dropped_steps,
        gaps = rs.gaps,
        "run finished"
    );
    t.finish()
}

/// The trainer and the service of a run. A run on an external env that is not
/// described yet serves first (announcing itself through `opts.on_ready`) and waits
/// for an external actor's first push to describe it; the description completes the
/// config (`[env.external]`, the delay model), which the run directory records, so a
/// resumed run knows its env from the start.
fn open(
    cfg: &TrainConfig,
    run_dir: &Path,
    opts: &mut ServeOptions,
) -> Result<(Trainer, Service), TrainError> {
    if !cfg.env.is_external() {
        let t = Trainer::open(cfg, run_dir, &opts.train, opts.local_actors)?;
        let svc = Service::start(
            t.config(),
            (t.obs_dim(), t.action_space().dim()),
            None,
            opts,
        )?;
        return Ok((t, svc));
    }
    // A resumed run knows its env from its own config.toml, whatever config it is
    // resumed with.
    let recorded = if opts.train.resume && cfg.env.external.is_none() {
        let path = run_dir.join("config.toml");
        TrainConfig::load(Some(&path), &[])
            .map_err(|e| TrainError::Missing(format!("{}: {e}", path.display())))?
            .env
    } else {
        cfg.env.clone()
    };
    let known = recorded.external.as_ref().map(|env| EnvDescription {
        env: env.clone(),
        delay: recorded.delay,
        start: recorded.start,
    });
    let slot = Arc::new(ExternalSlot::new(known));
    let mut svc = Service::start(cfg, (0, 0), Some(slot.clone()), opts)?;
    let described = match slot.get() {
        Some(d) => d.clone(),
        None => {
            if let Some(cb) = opts.on_ready.take() {
                cb(&svc.ready);
            }
            tracing::info!("waiting for an external actor to describe the env");
            loop {
                if let Some(d) = slot.get() {
                    break d.clone();
                }
                if opts.stop.is_cancelled() {
                    svc.close(false);
                    return Err(TrainError::Missing(
                        "stopped before any external actor described the env: nothing was trained"
                            .into(),
                    ));
                }
                svc.maintain_endpoints();
                std::thread::sleep(Duration::from_millis(10));
            }
        }
    };
    let mut cfg = cfg.clone();
    cfg.env.external = Some(described.env.clone());
    cfg.env.delay = described.delay;
    cfg.env.start = described.start;
    cfg.env = cfg
        .env
        .validated()
        .map_err(|e| TrainError::Missing(format!("the external env's description: {e}")))?;
    tracing::info!(
        env = %described.env.name,
        obs_dim = described.env.obs_dim,
        action_dim = described.env.action_dim(),
        delay = %described.delay,
        start = %described.start,
        "external env; the learner does not evaluate it (the actors' episode returns are the run's train_return)"
    );
    let t = Trainer::open(&cfg, run_dir, &opts.train, opts.local_actors)?;
    // The run directory says how this run is scored.
    let note = run_dir.join(EXTERNAL_NOTE);
    let text = serde_json::json!({
        "env": described.env,
        "delay": described.delay.to_string(),
        "start": described.start.to_string(),
        "evaluation": "off: the learner cannot step an external env; metrics.csv's eval_return is NaN and train_return is the mean return of the external actors' last 10 episodes (from the rewards their packets carried)",
    });
    std::fs::write(&note, format!("{text:#}\n")).map_err(|source| TrainError::Io {
        path: note.clone(),
        source,
    })?;
    Ok((t, svc))
}

/// How long the training loop waits for a batch when it has nothing else to do, given
/// how long ago the last one came: 5 ms while actors stream, 50 ms after a second of
/// silence (no actor yet, or all of them gone; docs/benchmarks.md, "Idle `serve`").
fn idle_wait(silent_for: Duration) -> Duration {
    if silent_for < Duration::from_secs(1) {
        Duration::from_millis(5)
    } else {
        Duration::from_millis(50)
    }
}

/// The file of an external env's run that describes the env and its scoring.
pub const EXTERNAL_NOTE: &str = "external_env.json";

#[cfg(test)]
mod tests {
    #[test]
    fn the_training_loop_waits_longer_only_after_a_second_of_silence() {
        use super::*;
        assert_eq!(idle_wait(Duration::ZERO), Duration::from_millis(5));
        assert_eq!(
            idle_wait(Duration::from_millis(999)),
            Duration::from_millis(5)
        );
        assert_eq!(idle_wait(Duration::from_secs(1)), Duration::from_millis(50));
        assert_eq!(
            idle_wait(Duration::from_secs(3600)),
            Duration::from_millis(50)
        );
    }

    #[test]
    fn the_maps_keyed_by_sender_ids_stay_bounded() {
        use super::*;
        let mut returns = HashMap::new();
        let mut seen = HashMap::new();
        let t0 = Instant::now();
        // Recent contacts beyond the cap: the longest silent go, the newest stay.
        for id in 0..(MAX_TRACKED_ACTORS as u32 + 100) {
            seen.insert(id, t0 + Duration::from_micros(u64::from(id)));
            for env in 0..20 {
                returns.insert(
                    EpisodeKey {
                        actor_id: id,
                        env_id: env,
                        episode_id: 0,
                    },
                    1.0,
                );
            }
            let dropped = cap_maps(&mut returns, &mut seen);
            assert!(
                dropped.iter().all(|id| !seen.contains_key(id)),
                "reported as dropped"
            );
            assert!(seen.len() <= MAX_TRACKED_ACTORS);
            assert!(returns.len() <= crate::reconcile::MAX_OPEN_EPISODES);
        }
        assert_eq!(seen.len(), MAX_TRACKED_ACTORS);
        assert!(
            seen.contains_key(&(MAX_TRACKED_ACTORS as u32 + 99)),
            "the newest stays"
        );
        assert!(!seen.contains_key(&0), "the longest silent goes");
    }

    use super::*;
    use crate::snapshot::{SnapshotMeta, snapshot};
    use crate::train::build_agent;

    /// What a closing learner waits for: every open `WatchPolicy` stream counts, the
    /// gRPC endpoint's own subscription does not, and a client that hangs up is no
    /// longer counted.
    #[test]
    fn a_closing_learner_counts_the_open_policy_watches() {
        use delayrl_proto::v1::learner_client::LearnerClient;
        let cfg = TrainConfig::from_toml(
            "[agent]\nhidden = [8, 8]\n[env]\nid = \"InvertedPendulum-v4\"\n",
        )
        .expect("config");
        let opts = ServeOptions {
            listen: Some("127.0.0.1:0".parse().expect("an address")),
            shm: false,
            run_id: "watchers".into(),
            train: TrainOptions::default(),
            stop: CancellationToken::new(),
            on_ready: None,
            dump: false,
            token: None,
            tls: None,
            metrics: None,
            health_listen: None,
            keep_serving: false,
            local_actors: 0,
        };
        let svc = Service::start(&cfg, (4, 1), None, &opts).expect("service");
        assert_eq!(svc.policy_watchers(), 0);
        let addr = svc.ready.grpc.expect("gRPC");
        let rt = tokio::runtime::Runtime::new().expect("runtime");
        // The server takes its subscription before it answers the call.
        let watch = rt.block_on(async {
            let mut client = LearnerClient::connect(format!("http://{addr}"))
                .await
                .expect("connect");
            client
                .watch_policy(v1::WatchPolicyRequest::default())
                .await
                .expect("watch")
                .into_inner()
        });
        assert_eq!(svc.policy_watchers(), 1);
        drop(watch);
        let deadline = Instant::now() + Duration::from_secs(60);
        while svc.policy_watchers() > 0 {
            assert!(
                Instant::now() < deadline,
                "the closed stream is still counted"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
        drop(rt);
        svc.close(true);
    }

    #[test]
    fn act_sessions_are_capped_and_an_ended_one_frees_its_place() {
        let cfg = TrainConfig::from_toml(
            "[agent]\nhidden = [8, 8]\n[env]\nid = \"InvertedPendulum-v4\"\n",
        )
        .expect("config");
        let agent = build_agent(&cfg).expect("agent");
        let store = Arc::new(PolicyStore::default());
        store.put(Arc::new(snapshot(
            &agent,
            &cfg,
            SnapshotMeta {
                run_id: "r",
                version: 1,
                env_steps: 0,
                warmup: false,
            },
        )));
        let board = Board {
            status: Mutex::default(),
            counters: Arc::default(),
            store,
            seed: 0,
            sessions: AtomicU64::new(0),
            open: Arc::default(),
            max_open: 2,
        };
        let start = v1::ActStart::default();
        let a = board.act_session(&start).expect("first");
        let _b = board.act_session(&start).expect("second");
        let e = board.act_session(&start).err().expect("a third is refused");
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(e.message().contains("max_act_sessions"), "{}", e.message());
        drop(a);
        board.act_session(&start).expect("a place was freed");
    }
}
