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

use std::collections::{HashMap, HashSet};
use std::io::Write;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use delayrl_common::record::EpisodeKey;
use delayrl_common::transport::grpc::{ActSession, GrpcEndpoint, LearnerServices};
use delayrl_common::transport::shm::{ShmEndpoint, ShmLimits};
use delayrl_common::transport::{
    Counters, Hub, Inbound, IngestSpec, LearnerEndpoint, PolicyStore, TransportError,
};
use delayrl_proto::v1;
use prost::Message;
use rand::SeedableRng;
use rand_pcg::Pcg64;
use tokio_util::sync::CancellationToken;

use crate::config::TrainConfig;
use crate::reconcile::{ReconciledStep, Reconciler};
use crate::replay::Replay;
use crate::snapshot::{SnapshotMeta, SnapshotPolicy, snapshot};
use crate::train::{RunLog, RunState, TrainError, TrainOptions, TrainSummary, build_agent};

pub mod act;
pub mod metrics;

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
    /// Serve Prometheus text (`GET /metrics`) here.
    pub metrics: Option<SocketAddr>,
    /// Actor processes on this host (they share its cores with the learner; what
    /// `torch_threads = "auto"` leaves them).
    pub local_actors: usize,
}

impl std::fmt::Debug for ServeOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ServeOptions")
            .field("listen", &self.listen)
            .field("shm", &self.shm)
            .field("run_id", &self.run_id)
            .field("dump", &self.dump)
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
    /// The metrics address bound, if any.
    pub metrics: Option<SocketAddr>,
    /// Shared memory is served.
    pub shm: bool,
}

/// What the gRPC services read: a status board the training thread refreshes, and
/// the policy store for `Act`.
#[derive(Debug)]
struct Board {
    status: Mutex<v1::StatusResponse>,
    store: Arc<PolicyStore>,
    seed: u64,
    sessions: AtomicU64,
}

impl LearnerServices for Board {
    fn status(&self) -> v1::StatusResponse {
        self.status
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    fn act_session(&self, start: &v1::ActStart) -> Result<Box<dyn ActSession>, tonic::Status> {
        let snap = self.store.get(start.policy_version).ok_or_else(|| {
            tonic::Status::not_found(format!(
                "policy version {} is not held",
                start.policy_version
            ))
        })?;
        let n = self.sessions.fetch_add(1, Ordering::Relaxed);
        let policy = SnapshotPolicy::from_snapshot(&snap, self.seed.wrapping_add(7919 * (n + 1)))
            .map_err(|e| tonic::Status::internal(e.to_string()))?;
        Ok(Box::new(act::Session::new(
            policy,
            self.store.clone(),
            start.policy_version == 0,
            start.deterministic,
        )))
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

/// The training thread's side of ingest: policy-lag filter, reconciler, replay.
struct Intake {
    reconciler: Reconciler,
    replay: Replay,
    dump: Option<Dump>,
    max_policy_lag: u64,
    reconciled: Vec<ReconciledStep>,
    train_returns: Vec<f64>,
    episode_returns: HashMap<EpisodeKey, f64>,
    abandoned: HashSet<EpisodeKey>,
    last_seen: HashMap<u32, Instant>,
    stale: u64,
    /// Sum and count of the policy lag of the records taken since the last evaluation.
    lag: (u64, u64),
}

impl Intake {
    fn take(&mut self, b: Inbound, state: &mut RunState, version: u64) -> Result<(), TrainError> {
        tracing::trace!(
            actor_id = b.actor_id,
            batch_seq = b.batch_seq,
            records = b.records.len(),
            via = b.via,
            "batch"
        );
        self.last_seen.insert(b.actor_id, Instant::now());
        let mut b = b;
        let records = std::mem::take(&mut b.records);
        let mut kept = Inbound {
            records: Vec::with_capacity(records.len()),
            ..b
        };
        for r in records {
            if self.abandoned.contains(&r.key) {
                self.stale += 1;
                if r.is_final() {
                    self.abandoned.remove(&r.key);
                }
                continue;
            }
            let lag = version.saturating_sub(r.policy_version);
            if lag > self.max_policy_lag {
                self.stale += 1;
                self.reconciler.abandon(&r.key);
                self.episode_returns.remove(&r.key);
                if !r.is_final() {
                    self.abandoned.insert(r.key);
                }
                continue;
            }
            if r.action.is_some() {
                state.env_steps += 1;
                self.lag.0 += lag;
                self.lag.1 += 1;
            }
            kept.records.push(r);
        }
        if let Some(d) = self.dump.as_mut() {
            d.records(&kept)?;
        }
        for r in kept.records {
            self.reconciler.push(r, &mut self.reconciled);
        }
        for s in self.reconciled.drain(..) {
            if let Some(d) = self.dump.as_mut() {
                d.step(&s)?;
            }
            let ret = self.episode_returns.entry(s.key).or_insert(0.0);
            *ret += s.reward;
            if s.is_final() {
                self.train_returns.push(*ret);
                state.episodes += 1;
                self.episode_returns.remove(&s.key);
            }
            self.replay.insert(&s);
        }
        Ok(())
    }
}

/// Serves a run until `total_steps` env steps are inserted or `stop` is cancelled.
pub fn serve(
    cfg: &TrainConfig,
    run_dir: &Path,
    mut opts: ServeOptions,
) -> Result<TrainSummary, TrainError> {
    let resolved = cfg.resolved(opts.local_actors)?;
    let cfg = &resolved;
    tch::set_num_threads(cfg.threads());
    std::fs::create_dir_all(run_dir).map_err(|source| TrainError::Io {
        path: run_dir.to_owned(),
        source,
    })?;
    let config_path = run_dir.join("config.toml");
    std::fs::write(&config_path, cfg.to_toml()).map_err(|source| TrainError::Io {
        path: config_path.clone(),
        source,
    })?;
    let mut agent = build_agent(cfg)?;
    let mut state = RunState {
        next_eval: cfg.eval_every.min(cfg.total_steps),
        ..RunState::default()
    };
    if opts.train.resume {
        state = crate::train::load_checkpoint(run_dir, &mut agent)?;
        tracing::info!(
            env_steps = state.env_steps,
            "resumed from the latest checkpoint"
        );
    }
    let probe = cfg.env.build(0)?;
    let obs_dim = probe.observation_space().dim();
    let action_space = probe.action_space().clone();
    let action_dim = action_space.dim();
    drop(probe);

    let (tx, rx) = crossbeam_channel::bounded::<Inbound>(INGEST_QUEUE);
    let counters = Arc::new(Counters::default());
    let store = Arc::new(PolicyStore::default());
    let hub = Hub {
        spec: Arc::new(IngestSpec {
            run_id: opts.run_id.clone(),
            obs_dim,
            action_dim,
            max_delay: cfg.env.delay.max,
            max_batch_bytes: MAX_BATCH_BYTES,
        }),
        tx,
        counters: counters.clone(),
        policies: store.clone(),
        closed: CancellationToken::new(),
    };
    let board = Arc::new(Board {
        status: Mutex::new(v1::StatusResponse {
            run_id: opts.run_id.clone(),
            ..Default::default()
        }),
        store: store.clone(),
        seed: cfg.seed,
        sessions: AtomicU64::new(0),
    });

    let mut version = 1u64;
    let warmup_end = if opts.train.resume {
        state.env_steps
    } else {
        cfg.warmup_steps
    };
    let make_snapshot = |agent: &crate::agent::Agent, version: u64, env_steps: u64| {
        Arc::new(snapshot(
            agent,
            cfg,
            SnapshotMeta {
                run_id: &opts.run_id,
                version,
                env_steps,
                warmup: env_steps < warmup_end,
                action_space: &action_space,
                obs_dim,
            },
        ))
    };
    let mut endpoints: Vec<Box<dyn LearnerEndpoint>> = Vec::new();
    if opts.shm {
        let limits = ShmLimits {
            max_actors: (cfg.actors as usize).max(num_cores()).max(8) + 8,
            buffer: SHM_BUFFER,
        };
        endpoints.push(Box::new(
            ShmEndpoint::start(hub.clone(), limits).map_err(transport_err)?,
        ));
    }
    let mut grpc_addr = None;
    if let Some(listen) = opts.listen {
        let e = GrpcEndpoint::start_with_token(
            hub.clone(),
            listen,
            board.clone(),
            opts.token.as_deref(),
        )
        .map_err(transport_err)?;
        grpc_addr = Some(e.local_addr());
        endpoints.push(Box::new(e));
    }
    let closing = hub.closed.clone();
    drop(hub);
    // Into the store (GetPolicy, Act, late gRPC watchers), then out on every transport.
    let publish_all = |endpoints: &mut Vec<Box<dyn LearnerEndpoint>>,
                       snap: &Arc<v1::PolicySnapshot>| {
        store.put(snap.clone());
        for e in endpoints.iter_mut() {
            if let Err(err) = e.publish(snap) {
                tracing::warn!(
                    "{}: publishing policy {} failed: {err}",
                    e.name(),
                    snap.version
                );
            }
        }
    };
    publish_all(
        &mut endpoints,
        &make_snapshot(&agent, version, state.env_steps),
    );
    let metrics_stop = CancellationToken::new();
    let metrics_addr = match opts.metrics {
        Some(listen) => Some(
            metrics::start(listen, board.clone(), metrics_stop.clone()).map_err(|source| {
                TrainError::Io {
                    path: PathBuf::from(format!("metrics listener {listen}")),
                    source,
                }
            })?,
        ),
        None => None,
    };
    let _metrics_guard = metrics_stop.drop_guard();
    let ready = Ready {
        run_id: opts.run_id.clone(),
        grpc: grpc_addr,
        metrics: metrics_addr,
        shm: opts.shm,
    };
    tracing::info!(
        run_id = %ready.run_id,
        grpc = ?ready.grpc,
        shm = ready.shm,
        env = %cfg.env.id, delay = %cfg.env.delay, method = %cfg.method, algo = %cfg.algo,
        device = %cfg.device, precision = ?cfg.precision, torch_threads = cfg.threads(), fast_path = agent.fast(),
        "serving"
    );
    if let Some(cb) = opts.on_ready.take() {
        cb(&ready);
    }

    let reconciler = Reconciler::new(obs_dim, action_dim, cfg.env.delay.max);
    let replay = crate::train::replay_for(cfg, obs_dim, action_dim);
    let mut log = RunLog::open(cfg, run_dir, &opts.train, &state)?;
    let dump = if opts.dump {
        Some(Dump::open(run_dir)?)
    } else {
        None
    };
    let mut rng = Pcg64::seed_from_u64(cfg.seed ^ 0x5EED);
    let mut intake = Intake {
        reconciler,
        replay,
        dump,
        max_policy_lag: cfg.max_policy_lag,
        reconciled: Vec::new(),
        train_returns: Vec::new(),
        episode_returns: HashMap::new(),
        abandoned: HashSet::new(),
        last_seen: HashMap::new(),
        stale: 0,
        lag: (0, 0),
    };
    let mut batch = crate::replay::Batch::default();
    let start_steps = state.env_steps;
    let updates_at_start = agent.updates();
    let mut last_publish_updates = agent.updates();
    let mut warm = state.env_steps < warmup_end;
    let mut last_maintain = Instant::now();
    let mut rate = (Instant::now(), state.env_steps, agent.updates());
    let mut learning_since: Option<(Instant, u64)> = None;

    while !opts.stop.is_cancelled() {
        if last_maintain.elapsed() >= Duration::from_millis(5) {
            last_maintain = Instant::now();
            for e in endpoints.iter_mut() {
                if let Err(err) = e.maintain() {
                    tracing::warn!("{}: {err}", e.name());
                }
            }
            if rate.0.elapsed() >= Duration::from_millis(250) {
                let dt = rate.0.elapsed().as_secs_f64();
                let mut st = board.status.lock().unwrap_or_else(|p| p.into_inner());
                st.env_steps = state.env_steps;
                st.updates = agent.updates();
                st.policy_version = version;
                st.connected_actors = intake
                    .last_seen
                    .values()
                    .filter(|t| t.elapsed() < Duration::from_secs(10))
                    .count() as u32;
                st.env_steps_per_s = (state.env_steps - rate.1) as f64 / dt;
                st.updates_per_s = (agent.updates() - rate.2) as f64 / dt;
                let rs = intake.reconciler.stats();
                st.counters = Some(v1::RecordCounters {
                    records: counters.records.load(Ordering::Relaxed),
                    duplicates: rs.duplicates,
                    gaps: rs.gaps,
                    malformed: rs.malformed + counters.malformed.load(Ordering::Relaxed),
                    stale: intake.stale,
                    rejected_batches: counters.rejected_batches.load(Ordering::Relaxed),
                });
                rate = (Instant::now(), state.env_steps, agent.updates());
            }
        }
        if warm && state.env_steps >= warmup_end {
            warm = false;
            learning_since = Some((Instant::now(), state.env_steps));
            version += 1;
            let snap = make_snapshot(&agent, version, state.env_steps);
            publish_all(&mut endpoints, &snap);
            last_publish_updates = agent.updates();
        }
        let due = crate::train::updates_due(
            cfg.update_ratio,
            updates_at_start,
            state.env_steps,
            warmup_end.max(start_steps),
        )
        .unwrap_or(agent.updates());
        let owed = due.saturating_sub(agent.updates());
        let full = state.env_steps >= cfg.total_steps;
        let mut updated = false;
        if owed > 0
            && intake
                .replay
                .sample_into(cfg.batch_size as usize, &mut rng, &mut batch)
        {
            agent.update(&batch);
            updated = true;
            if agent.updates() - last_publish_updates >= cfg.publish_every {
                last_publish_updates = agent.updates();
                version += 1;
                let snap = make_snapshot(&agent, version, state.env_steps);
                publish_all(&mut endpoints, &snap);
            }
        }
        if full || (updated && owed > cfg.rate_slack) {
            // Owing too much (or all steps are in): take nothing, so actors wait.
        } else if updated {
            // One batch per update at most: what is owed stays near `rate_slack`.
            if let Ok(b) = rx.try_recv() {
                intake.take(b, &mut state, version)?;
            }
        } else {
            match rx.recv_timeout(Duration::from_millis(5)) {
                Ok(b) => intake.take(b, &mut state, version)?,
                Err(crossbeam_channel::RecvTimeoutError::Timeout) => {}
                Err(crossbeam_channel::RecvTimeoutError::Disconnected) => break,
            }
        }
        log.progress(state.env_steps);
        // The run ends once every step is in and every update owed is done (or no
        // update is possible: too little data for a batch).
        let at_end = full && (!updated || due <= agent.updates());
        if (state.env_steps >= state.next_eval && state.env_steps < cfg.total_steps) || at_end {
            let faults = intake.reconciler.stats();
            let losses = agent.losses();
            log.evaluation(
                cfg,
                &mut agent,
                &mut state,
                &intake.train_returns,
                &losses,
                faults.gaps + faults.duplicates + faults.malformed,
            )?;
            log.scalar("charts/policy_version", state.env_steps, version as f64)?;
            log.scalar("charts/stale_records", state.env_steps, intake.stale as f64)?;
            let (sum, n) = std::mem::take(&mut intake.lag);
            let mean_lag = sum as f64 / n.max(1) as f64;
            log.scalar("charts/policy_lag", state.env_steps, mean_lag)?;
            tracing::info!(
                policy_lag = format!("{mean_lag:.1}"),
                version,
                "policy lag (versions, mean since the last evaluation)"
            );
            if let Some(d) = intake.dump.as_mut() {
                d.flush()?;
            }
            if at_end {
                break;
            }
        }
    }
    if opts.stop.is_cancelled() && state.env_steps > 0 {
        // Stopped early (SIGINT/SIGTERM): keep what was learned; `--resume` continues.
        let dir = crate::train::save_checkpoint(run_dir, &agent, &state)?;
        tracing::info!(env_steps = state.env_steps, checkpoint = %dir.display(), "stopped; checkpoint written");
    }
    // The last snapshot tells actors the run is over.
    version += 1;
    let mut last = (*make_snapshot(&agent, version, state.env_steps)).clone();
    last.run_finished = true;
    let last = Arc::new(last);
    publish_all(&mut endpoints, &last);
    if let Some(d) = intake.dump.as_mut() {
        d.flush()?;
    }
    // Give actors a moment to read it before the transports close.
    let linger = Instant::now();
    while linger.elapsed() < Duration::from_millis(300) {
        for e in endpoints.iter_mut() {
            let _ = e.maintain();
        }
        while rx.try_recv().is_ok() {}
        std::thread::sleep(Duration::from_millis(5));
    }
    // Nothing more is taken: ingest threads waiting for room in the queue give up.
    closing.cancel();
    drop(endpoints);
    let (rows, elapsed) = log.finish();
    let learning_steps_per_s = learning_since.map_or(f64::NAN, |(t, at)| {
        (state.env_steps - at) as f64 / t.elapsed().as_secs_f64().max(1e-9)
    });
    tracing::info!(
        env_steps = state.env_steps,
        updates = agent.updates(),
        policy_version = version,
        stale = intake.stale,
        rejected_batches = counters.rejected_batches.load(Ordering::Relaxed),
        "run finished"
    );
    Ok(TrainSummary {
        rows,
        env_steps_per_s: (state.env_steps - start_steps) as f64 / elapsed.max(1e-9),
        learning_steps_per_s,
        run_dir: run_dir.to_owned(),
    })
}

/// Cores of this machine.
pub fn num_cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}
