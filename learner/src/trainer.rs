//! The training core both drivers share: the one-process run (`train::train`, an
//! actor component feeding it) and the service (`serve::serve`, transports feeding it).
//!
//! A [`Trainer`] owns the agent, the reconciler, the replay buffer, the run directory's
//! log and the run's counters; it is fed record batches ([`Trainer::ingest`]), asked for
//! updates ([`Trainer::update`], as many as the [`RateLimiter`] says are owed), for
//! evaluations (which write `metrics.csv`, TensorBoard events, the curve and a
//! checkpoint) and for policy snapshots. Two pure rule types sit beside it:
//!
//! - [`RateLimiter`]: `update_ratio` gradient updates per inserted env step after the
//!   warm-up (Reverb's samples-per-insert), and what a driver may take in while it
//!   owes updates (`rate_slack`);
//! - [`LagFilter`]: records chosen by a policy more than `max_policy_lag` versions
//!   older than the newest are dropped with the rest of their episode, counted.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::time::Instant;

use delayrl_common::env::BoxSpace;
use delayrl_common::record::{EpisodeKey, StepRecord};
use delayrl_proto::v1;
use rand::SeedableRng;
use rand_pcg::Pcg64;

use crate::agent::Agent;
use crate::config::TrainConfig;
use crate::reconcile::{ReconcileStats, ReconciledStep, Reconciler};
use crate::replay::{Batch, Replay, put_le, take};
use crate::snapshot::{SnapshotMeta, snapshot};
use crate::train::{
    RunLog, RunState, TrainError, TrainOptions, TrainSummary, TrainerState, build_agent,
    load_checkpoint_from, save_checkpoint_with,
};

/// The replay buffer's file in a checkpoint folder.
pub const REPLAY_FILE: &str = "replay.bin";
/// The one-process run's actor log in a checkpoint folder.
pub const ACTOR_LOG_FILE: &str = "actor_log.bin";

/// A one-process run's actor as a log that rebuilds it: the seed it was built with and
/// every action it was given, with the policy version stamped on its records. An actor
/// built with that seed and given the same actions is the same actor — envs, wrappers,
/// delay processes, agent memories and episode ids are deterministic under the seed and
/// the actions — and sends the same records, which rebuild what the reconciler held.
#[derive(Debug, Clone, PartialEq)]
pub struct ActorLog {
    /// The seed the actor was built with.
    pub seed: u64,
    /// Envs (M).
    pub num_envs: usize,
    /// Action width.
    pub action_dim: usize,
    /// The policy version of every step.
    pub versions: Vec<u64>,
    /// The actions of every step (`num_envs × action_dim` each), in order.
    pub actions: Vec<f64>,
}

const ACTOR_LOG_MAGIC: &[u8; 8] = b"DRLACT01";

impl ActorLog {
    /// An empty log of an actor built with `seed`.
    pub fn new(seed: u64, num_envs: usize, action_dim: usize) -> Self {
        Self {
            seed,
            num_envs,
            action_dim,
            versions: Vec::new(),
            actions: Vec::new(),
        }
    }

    /// Notes one step's actions.
    pub fn push(&mut self, actions: &[f64], version: u64) {
        debug_assert_eq!(actions.len(), self.num_envs * self.action_dim);
        self.versions.push(version);
        self.actions.extend_from_slice(actions);
    }

    /// The logged steps: (actions, version).
    pub fn steps(&self) -> impl Iterator<Item = (&[f64], u64)> {
        let width = (self.num_envs * self.action_dim).max(1);
        self.actions
            .chunks(width)
            .zip(self.versions.iter().copied())
    }

    /// Writes the log.
    pub fn write_to(&self, w: &mut impl std::io::Write) -> std::io::Result<()> {
        w.write_all(ACTOR_LOG_MAGIC)?;
        let head = [
            self.seed,
            self.num_envs as u64,
            self.action_dim as u64,
            self.versions.len() as u64,
        ];
        put_le(w, &head, u64::to_le_bytes)?;
        put_le(w, &self.versions, u64::to_le_bytes)?;
        put_le(w, &self.actions, f64::to_le_bytes)
    }

    /// Reads a log [`ActorLog::write_to`] wrote.
    pub fn read_from(bytes: &[u8]) -> Result<Self, String> {
        let Some(mut r) = bytes.strip_prefix(&ACTOR_LOG_MAGIC[..]) else {
            return Err("not an actor log (wrong magic bytes)".into());
        };
        let mut head = [0u64; 4];
        take(&mut r, &mut head, u64::from_le_bytes).map_err(|_| "cut short".to_owned())?;
        let [seed, m, a, steps] = head;
        let width = m.checked_mul(a).ok_or("impossible shape")?;
        let want = steps
            .checked_mul(8)
            .and_then(|v| steps.checked_mul(width)?.checked_mul(8)?.checked_add(v))
            .and_then(|body| body.checked_add(40))
            .ok_or("impossible length")?;
        if bytes.len() as u64 != want {
            return Err(format!("{} bytes where {want} were expected", bytes.len()));
        }
        // The length is right: what follows holds exactly these.
        let mut versions = vec![0u64; steps as usize];
        let mut actions = vec![0f64; (steps * width) as usize];
        take(&mut r, &mut versions, u64::from_le_bytes).map_err(|e| e.to_string())?;
        take(&mut r, &mut actions, f64::from_le_bytes).map_err(|e| e.to_string())?;
        Ok(Self {
            seed,
            num_envs: m as usize,
            action_dim: a as usize,
            versions,
            actions,
        })
    }
}

/// The update rate rule: `ratio` updates per env step inserted after `learning_from`
/// (the end of the warm-up, or the step a resumed run started at), on top of the
/// updates the agent had then; none during the warm-up. Pure.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateLimiter {
    ratio: f64,
    slack: u64,
    updates_at_start: u64,
    learning_from: u64,
}

/// What a driver may take in now (see [`RateLimiter::admit`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Admit {
    /// Nothing: it owes too many updates (or every step is in), so actors wait.
    Nothing,
    /// At most one batch, without waiting (it just updated: what is owed stays near
    /// the slack).
    One,
    /// Wait for a batch (it owes no update it could make).
    Wait,
}

impl RateLimiter {
    /// The rule for a run.
    pub fn new(ratio: f64, slack: u64, updates_at_start: u64, learning_from: u64) -> Self {
        Self {
            ratio,
            slack,
            updates_at_start,
            learning_from,
        }
    }

    /// The updates it started from and the step learning started at (what a
    /// checkpoint keeps to rebuild it).
    pub fn start(&self) -> (u64, u64) {
        (self.updates_at_start, self.learning_from)
    }

    /// The updates due after `env_steps` inserted steps; `None` during the warm-up.
    pub fn due(&self, env_steps: u64) -> Option<u64> {
        (env_steps >= self.learning_from).then(|| {
            self.updates_at_start + ((env_steps - self.learning_from) as f64 * self.ratio) as u64
        })
    }

    /// Updates owed after `env_steps` inserted steps with `updates` done.
    pub fn owed(&self, env_steps: u64, updates: u64) -> u64 {
        self.due(env_steps)
            .map_or(0, |due| due.saturating_sub(updates))
    }

    /// What may be taken in, given what was owed before this round (`owed`), whether
    /// an update was made in it, and whether every step of the run is in.
    pub fn admit(&self, owed: u64, updated: bool, all_in: bool) -> Admit {
        if all_in || (updated && owed > self.slack) {
            Admit::Nothing
        } else if updated {
            Admit::One
        } else {
            Admit::Wait
        }
    }
}

/// What [`LagFilter::check`] says of a record.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LagVerdict {
    /// Use it.
    Keep,
    /// Drop it (its episode was abandoned before).
    Drop,
    /// Drop it and abandon its episode from here on (the caller forgets what it holds
    /// of the episode).
    Abandon,
}

/// The policy-lag rule: a record chosen by a policy more than `max_lag` versions older
/// than the newest published is dropped, and so is the rest of its episode (whose
/// transitions could not be reconciled without it). Pure; counts what it drops and
/// the mean lag of what it keeps.
#[derive(Debug, Clone, Default)]
pub struct LagFilter {
    max_lag: u64,
    abandoned: HashSet<EpisodeKey>,
    /// The abandoned episodes in the order they were abandoned, to forget the oldest
    /// beyond `max_abandoned` (episode keys are the sender's choice).
    order: std::collections::VecDeque<EpisodeKey>,
    max_abandoned: usize,
    stale: u64,
    lag_sum: u64,
    lag_count: u64,
}

impl LagFilter {
    /// The rule for `max_lag` versions.
    pub fn new(max_lag: u64) -> Self {
        Self {
            max_lag,
            max_abandoned: crate::reconcile::MAX_OPEN_EPISODES,
            ..Self::default()
        }
    }

    /// The same remembering at most `n` abandoned episodes (the oldest are forgotten:
    /// their later records then reach the reconciler, which has forgotten the episode
    /// too and counts them as gaps).
    pub fn remembering(mut self, n: usize) -> Self {
        self.max_abandoned = n.max(1);
        self
    }

    /// Abandoned episodes remembered.
    pub fn abandoned(&self) -> usize {
        self.abandoned.len()
    }

    /// The verdict on `r` when `newest` is the newest published version.
    pub fn check(&mut self, r: &StepRecord, newest: u64) -> LagVerdict {
        if self.abandoned.contains(&r.key) {
            self.stale += 1;
            if r.is_final() {
                self.abandoned.remove(&r.key);
            }
            return LagVerdict::Drop;
        }
        let lag = newest.saturating_sub(r.policy_version);
        if lag > self.max_lag {
            self.stale += 1;
            if !r.is_final() && self.abandoned.insert(r.key) {
                self.order.push_back(r.key);
                while self.abandoned.len() > self.max_abandoned {
                    let Some(old) = self.order.pop_front() else {
                        break;
                    };
                    self.abandoned.remove(&old);
                }
                if self.order.len() > 2 * self.max_abandoned {
                    // Keys whose episode ended since: forget them here too.
                    let held = &self.abandoned;
                    self.order.retain(|k| held.contains(k));
                }
            }
            return LagVerdict::Abandon;
        }
        if r.action.is_some() {
            self.lag_sum += lag;
            self.lag_count += 1;
        }
        LagVerdict::Keep
    }

    /// Records dropped so far.
    pub fn stale(&self) -> u64 {
        self.stale
    }

    /// The mean lag (versions) of the decisions kept since the last call; resets it.
    pub fn take_mean_lag(&mut self) -> f64 {
        let mean = self.lag_sum as f64 / self.lag_count.max(1) as f64;
        (self.lag_sum, self.lag_count) = (0, 0);
        mean
    }
}

/// The training core (see the module docs).
#[derive(Debug)]
pub struct Trainer {
    cfg: TrainConfig,
    run_dir: PathBuf,
    agent: Agent,
    reconciler: Reconciler,
    replay: Replay,
    batch: Batch,
    /// Replay sampling, and the warm-up actions of a one-process run.
    rng: Pcg64,
    log: RunLog,
    state: RunState,
    limiter: RateLimiter,
    reconciled: Vec<ReconciledStep>,
    train_returns: Vec<f64>,
    warmup_end: u64,
    learning_since: Option<(Instant, u64)>,
    start_steps: u64,
    /// With `run.checkpoint_every`: the env step of the next checkpoint, and the step
    /// of the last one written.
    checkpoints: Option<(u64, u64)>,
    obs_dim: usize,
    action_space: BoxSpace,
    /// A one-process run's actor log (written with every checkpoint).
    actor_log: Option<ActorLog>,
    /// The actor log of the checkpoint resumed from, for the driver to replay.
    resumed_actor: Option<ActorLog>,
}

impl Trainer {
    /// Opens a run: resolves the config for this machine (`local_actors`: actor
    /// processes sharing the host), writes the run directory's `config.toml`, builds
    /// the agent (from the latest checkpoint with `opts.resume`), the reconciler, the
    /// replay buffer and the run log.
    pub fn open(
        cfg: &TrainConfig,
        run_dir: &Path,
        opts: &TrainOptions,
        local_actors: usize,
    ) -> Result<Self, TrainError> {
        // Device, precision and threads made concrete once; config.toml records them,
        // so a run is reproducible from its own config.
        let cfg = cfg.resolved(local_actors)?;
        tch::set_num_threads(cfg.torch_threads());
        let io = |path: &Path| {
            let path = path.to_owned();
            move |source| TrainError::Io { path, source }
        };
        crate::train::prepare_run_dir(run_dir, opts)?;
        std::fs::create_dir_all(run_dir).map_err(io(run_dir))?;
        // The process's log goes into the run directory too (as its actors' do).
        let log = run_dir.join("learner.log");
        delayrl_common::process::log_to_file(&log).map_err(io(&log))?;
        let config_path = run_dir.join("config.toml");
        std::fs::write(&config_path, cfg.to_toml()).map_err(io(&config_path))?;
        let mut agent = build_agent(&cfg)?;
        let mut state = RunState {
            next_eval: cfg.run.eval_every.min(cfg.run.total_steps),
            ..RunState::default()
        };
        let mut from = None;
        if opts.resume {
            let (s, dir) = load_checkpoint_from(run_dir, &mut agent)?;
            state = s;
            tracing::info!(
                env_steps = state.env_steps,
                checkpoint = %dir.display(),
                "resumed from the latest checkpoint"
            );
            from = Some(dir);
        }
        crate::provenance::started(run_dir, &cfg, from.as_ref().map(|_| state.env_steps))?;
        let probe = cfg.env.build(0)?;
        let obs_dim = probe.observation_space().dim();
        let action_space = probe.action_space().clone();
        let action_dim = action_space.dim();
        let mut replay = Replay::new(cfg.replay_config(obs_dim, action_dim));
        let mut rng = Pcg64::seed_from_u64(delayrl_common::seed::derive(
            cfg.run.seed,
            delayrl_common::seed::Stream::Replay,
        ));
        let mut train_returns = Vec::new();
        let mut resumed_actor = None;
        // A checkpoint with the trainer's state and replay goes on exactly; an older
        // one (no replay kept) goes on with an empty replay and no second warm-up.
        let (warmup_end, limiter) = match (&from, state.trainer.take()) {
            (Some(dir), Some(ts)) => {
                let path = dir.join(REPLAY_FILE);
                let file = std::fs::File::open(&path).map_err(|e| TrainError::Io {
                    path: path.clone(),
                    source: e,
                })?;
                replay
                    .read_from(&mut std::io::BufReader::with_capacity(1 << 20, file))
                    .map_err(|e| TrainError::Missing(format!("{}: {e}", path.display())))?;
                let log = dir.join(ACTOR_LOG_FILE);
                if log.exists() {
                    let bytes = std::fs::read(&log).map_err(|e| TrainError::Io {
                        path: log.clone(),
                        source: e,
                    })?;
                    resumed_actor = Some(
                        ActorLog::read_from(&bytes)
                            .map_err(|e| TrainError::Missing(format!("{}: {e}", log.display())))?,
                    );
                }
                rng = ts.rng;
                train_returns = ts.train_returns;
                let (at_start, learning_from) = ts.limiter;
                let limiter = RateLimiter::new(
                    cfg.run.update_ratio,
                    cfg.distributed.rate_slack,
                    at_start,
                    learning_from,
                );
                (ts.warmup_end, limiter)
            }
            _ => {
                let warmup_end = if opts.resume {
                    state.env_steps
                } else {
                    cfg.run.warmup_steps
                };
                let limiter = RateLimiter::new(
                    cfg.run.update_ratio,
                    cfg.distributed.rate_slack,
                    agent.updates(),
                    warmup_end.max(state.env_steps),
                );
                (warmup_end, limiter)
            }
        };
        let at = state.env_steps;
        let checkpoints = cfg
            .run
            .checkpoint_every
            .map(|every| ((at / every + 1) * every, at));
        Ok(Self {
            reconciler: Reconciler::new(obs_dim, action_dim, cfg.env.delay.max),
            replay,
            log: RunLog::open(&cfg, run_dir, opts, &state)?,
            rng,
            batch: Batch::default(),
            start_steps: state.env_steps,
            state,
            limiter,
            reconciled: Vec::new(),
            train_returns,
            actor_log: None,
            resumed_actor,
            warmup_end,
            learning_since: None,
            checkpoints,
            obs_dim,
            action_space,
            run_dir: run_dir.to_owned(),
            agent,
            cfg,
        })
    }

    /// The resolved configuration.
    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// The agent.
    pub fn agent(&self) -> &Agent {
        &self.agent
    }

    /// The agent, to act with.
    pub fn agent_mut(&mut self) -> &mut Agent {
        &mut self.agent
    }

    /// The run's counters.
    pub fn state(&self) -> &RunState {
        &self.state
    }

    /// The replay buffer.
    pub fn replay(&self) -> &Replay {
        &self.replay
    }

    /// The reconciler's fault counters.
    pub fn reconciler_stats(&self) -> ReconcileStats {
        self.reconciler.stats()
    }

    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// The env's action space.
    pub fn action_space(&self) -> &BoxSpace {
        &self.action_space
    }

    /// The update rule.
    pub fn limiter(&self) -> &RateLimiter {
        &self.limiter
    }

    /// True while the run warms up (actions uniformly at random, no updates).
    pub fn warming_up(&self) -> bool {
        self.state.env_steps < self.warmup_end
    }

    /// Notes that learning has begun (true the first time it is called after the
    /// warm-up): the learning-rate clock of the summary starts here.
    pub fn learning_started(&mut self) -> bool {
        if self.learning_since.is_none() && !self.warming_up() {
            self.learning_since = Some((Instant::now(), self.state.env_steps));
            return true;
        }
        false
    }

    /// Warm-up actions for `envs` envs, from the trainer's generator (the one-process
    /// run's actor has none of its own).
    pub fn random_actions(&mut self, envs: usize) -> Vec<f64> {
        (0..envs)
            .flat_map(|_| self.action_space.sample(&mut self.rng))
            .collect()
    }

    /// Takes records, in arrival order: each decision (a record with an action) is an
    /// inserted env step; the reconciled steps go into the replay, each shown to
    /// `on_step` first.
    pub fn ingest(
        &mut self,
        records: Vec<StepRecord>,
        on_step: &mut dyn FnMut(&ReconciledStep) -> Result<(), TrainError>,
    ) -> Result<(), TrainError> {
        for r in records {
            if r.action.is_some() {
                self.state.env_steps += 1;
            }
            self.reconciler.push(r, &mut self.reconciled);
        }
        for s in self.reconciled.drain(..) {
            on_step(&s)?;
            self.replay.insert(&s);
        }
        Ok(())
    }

    /// Passes records the reconciler saw before the run stopped (a one-process run's
    /// actor replaying its log): the reconciler takes them again, so it holds what it
    /// held; what it reconciles is in the replay already, and nothing is counted.
    pub fn refeed(&mut self, records: Vec<StepRecord>) {
        for r in records {
            self.reconciler.push(r, &mut self.reconciled);
        }
        self.reconciled.clear();
    }

    /// The actor log of the checkpoint this run resumed from (a one-process run), once.
    pub fn take_resumed_actor(&mut self) -> Option<ActorLog> {
        self.resumed_actor.take()
    }

    /// Keeps `log` (a one-process run's actor) and writes it with every checkpoint.
    pub fn keep_actor_log(&mut self, log: ActorLog) {
        self.actor_log = Some(log);
    }

    /// Notes a step's actions in the kept actor log.
    pub fn log_actions(&mut self, actions: &[f64], version: u64) {
        if let Some(log) = &mut self.actor_log {
            log.push(actions, version);
        }
    }

    /// Forgets what the reconciler holds of every open episode of `actor_id` (it
    /// stopped); returns (episodes, records waiting) freed.
    pub fn forget_actor(&mut self, actor_id: u32) -> (u64, u64) {
        self.reconciler.forget_actor(actor_id)
    }

    /// Open episodes of `actor_id` that its next new episode would cut short.
    pub fn unfinished_of(&self, actor_id: u32) -> usize {
        self.reconciler.unfinished_of(actor_id)
    }

    /// Forgets what the reconciler holds of an episode (its records will not come).
    pub fn abandon(&mut self, key: &EpisodeKey) {
        self.reconciler.abandon(key);
    }

    /// A training episode ended with return `ret`.
    pub fn episode_finished(&mut self, ret: f64) {
        self.train_returns.push(ret);
        self.state.episodes += 1;
    }

    /// Updates owed now.
    pub fn owed(&self) -> u64 {
        self.limiter
            .owed(self.state.env_steps, self.agent.updates())
    }

    /// True once every env step of the run is in.
    pub fn all_in(&self) -> bool {
        self.state.env_steps >= self.cfg.run.total_steps
    }

    /// One gradient update from a sampled batch; false when the replay cannot give one.
    pub fn update(&mut self) -> bool {
        if !self.replay.sample_into(
            self.cfg.agent.batch_size as usize,
            &mut self.rng,
            &mut self.batch,
        ) {
            return false;
        }
        self.agent.update(&self.batch);
        true
    }

    /// Every update owed (while the replay gives batches).
    pub fn catch_up(&mut self) {
        while self.owed() > 0 && self.update() {}
    }

    /// Moves the progress bar.
    pub fn progress(&self) {
        self.log.progress(self.state.env_steps);
    }

    /// True when an evaluation is due.
    pub fn eval_due(&self) -> bool {
        self.state.env_steps >= self.state.next_eval
    }

    /// Evaluates: `eval_episodes` deterministic episodes, a `metrics.csv` row,
    /// TensorBoard scalars, the learning curve, and (without `run.checkpoint_every`) a
    /// checkpoint.
    pub fn evaluate(&mut self) -> Result<(), TrainError> {
        let faults = self.reconciler.stats();
        let losses = self.agent.losses();
        self.log.evaluation(
            &self.cfg,
            &mut self.agent,
            &mut self.state,
            &self.train_returns,
            &losses,
            faults.gaps + faults.duplicates + faults.malformed,
        )?;
        if self.checkpoints.is_none() {
            self.checkpoint()?;
        }
        Ok(())
    }

    /// With `run.checkpoint_every = N`: a checkpoint each time the env steps pass a
    /// multiple of N, and one when every step is in.
    pub fn checkpoint_if_due(&mut self) -> Result<(), TrainError> {
        let Some((next, last)) = self.checkpoints else {
            return Ok(());
        };
        let every = self.cfg.run.checkpoint_every.unwrap_or(u64::MAX).max(1);
        let at = self.state.env_steps;
        if at >= next || (self.all_in() && last != at) {
            self.checkpoint()?;
            self.checkpoints = Some(((at / every + 1) * every, at));
        }
        Ok(())
    }

    /// A TensorBoard scalar at the current env step.
    pub fn scalar(&mut self, tag: &str, value: f64) -> Result<(), TrainError> {
        self.log.scalar(tag, self.state.env_steps, value)
    }

    /// Writes a checkpoint now: the agent, the counters, the trainer's state, the
    /// replay buffer and (a one-process run) the actor log.
    pub fn checkpoint(&self) -> Result<PathBuf, TrainError> {
        let tail = self.train_returns.len().saturating_sub(10);
        let state = RunState {
            trainer: Some(TrainerState {
                rng: self.rng.clone(),
                train_returns: self.train_returns[tail..].to_vec(),
                warmup_end: self.warmup_end,
                limiter: self.limiter.start(),
            }),
            ..self.state.clone()
        };
        save_checkpoint_with(&self.run_dir, &self.agent, &state, &mut |dir| {
            let write = |name: &str, f: &dyn Fn(&mut dyn std::io::Write) -> std::io::Result<()>| {
                let path = dir.join(name);
                let file = std::fs::File::create(&path).map_err(|e| TrainError::Io {
                    path: path.clone(),
                    source: e,
                })?;
                let mut w = std::io::BufWriter::with_capacity(1 << 20, file);
                f(&mut w)
                    .and_then(|()| std::io::Write::flush(&mut w))
                    .map_err(|e| TrainError::Io { path, source: e })
            };
            write(REPLAY_FILE, &|w| self.replay.write_to(&mut &mut *w))?;
            if let Some(log) = &self.actor_log {
                write(ACTOR_LOG_FILE, &|w| log.write_to(&mut &mut *w))?;
            }
            Ok(())
        })
    }

    /// The policy as a snapshot: publication `version` of run `run_id` (`warmup` set
    /// while the run warms up); the run's state (and its next checkpoint) records the
    /// version.
    pub fn snapshot(&mut self, run_id: &str, version: u64) -> v1::PolicySnapshot {
        self.state.policy_version = self.state.policy_version.max(version);
        snapshot(
            &self.agent,
            &self.cfg,
            SnapshotMeta {
                run_id,
                version,
                env_steps: self.state.env_steps,
                warmup: self.warming_up(),
            },
        )
    }

    /// Ends the run: the summary (and, every env step in, the end time in its
    /// `provenance.json`).
    pub fn finish(self) -> Result<TrainSummary, TrainError> {
        if self.all_in() {
            crate::provenance::finished(&self.run_dir)?;
        }
        let (rows, elapsed) = self.log.finish();
        let env_steps = self.state.env_steps;
        let learning_steps_per_s = self.learning_since.map_or(f64::NAN, |(t, at)| {
            (env_steps - at) as f64 / t.elapsed().as_secs_f64().max(1e-9)
        });
        Ok(TrainSummary {
            rows,
            env_steps_per_s: (env_steps - self.start_steps) as f64 / elapsed.max(1e-9),
            learning_steps_per_s,
            run_dir: self.run_dir,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use delayrl_common::delay::Packet;

    #[test]
    fn updates_follow_the_ratio_after_the_warm_up() {
        let r = RateLimiter::new(0.5, 4, 10, 100);
        assert_eq!(r.due(99), None, "warming up");
        assert_eq!(r.owed(99, 10), 0);
        assert_eq!(r.due(100), Some(10));
        assert_eq!(r.due(110), Some(15));
        assert_eq!(r.owed(110, 12), 3);
        assert_eq!(r.owed(110, 20), 0, "ahead is not negative");
        let one = RateLimiter::new(1.0, 0, 0, 0);
        assert_eq!(one.due(7), Some(7));
    }

    #[test]
    fn intake_waits_while_too_much_is_owed() {
        let r = RateLimiter::new(1.0, 4, 0, 0);
        assert_eq!(
            r.admit(0, false, false),
            Admit::Wait,
            "nothing to do: wait for data"
        );
        assert_eq!(
            r.admit(3, true, false),
            Admit::One,
            "within the slack: one batch per update"
        );
        assert_eq!(r.admit(4, true, false), Admit::One);
        assert_eq!(
            r.admit(5, true, false),
            Admit::Nothing,
            "beyond the slack: actors wait"
        );
        assert_eq!(r.admit(0, false, true), Admit::Nothing, "every step is in");
        // Owed but no batch could be sampled (too little data): take more.
        assert_eq!(r.admit(9, false, false), Admit::Wait);
    }

    fn record(episode: u64, step: u64, version: u64, last: bool) -> StepRecord {
        StepRecord {
            key: EpisodeKey {
                actor_id: 1,
                env_id: 0,
                episode_id: episode,
            },
            step,
            action: (!last).then(|| vec![0.0]),
            packets: vec![Packet {
                origin_step: step,
                sensed_at: 0,
                obs: vec![0.0],
                reward: 0.0,
            }],
            delay: 0,
            terminated: false,
            truncated: last,
            policy_version: version,
        }
    }

    #[test]
    fn a_stale_record_drops_the_rest_of_its_episode() {
        let mut f = LagFilter::new(2);
        assert_eq!(f.check(&record(1, 0, 5, false), 6), LagVerdict::Keep);
        assert_eq!(
            f.check(&record(1, 1, 4, false), 6),
            LagVerdict::Keep,
            "lag 2 is allowed"
        );
        assert_eq!(
            f.check(&record(1, 2, 3, false), 6),
            LagVerdict::Abandon,
            "lag 3 is not"
        );
        // The rest of the episode goes, whatever its version, up to its final record.
        assert_eq!(f.check(&record(1, 3, 6, false), 6), LagVerdict::Drop);
        assert_eq!(f.check(&record(1, 4, 6, true), 6), LagVerdict::Drop);
        // Then the key is forgotten: a new episode of it is judged afresh.
        assert_eq!(f.check(&record(1, 0, 6, false), 6), LagVerdict::Keep);
        // Another episode was never affected.
        assert_eq!(f.check(&record(2, 0, 6, false), 6), LagVerdict::Keep);
        assert_eq!(f.stale(), 3);
        // Lags of the kept decisions: 1, 2, 0, 0.
        assert!((f.take_mean_lag() - 0.75).abs() < 1e-12);
        assert_eq!(f.take_mean_lag(), 0.0, "reset");
        // A stale final record abandons nothing further.
        assert_eq!(f.check(&record(3, 9, 0, true), 6), LagVerdict::Abandon);
        assert_eq!(f.check(&record(3, 0, 6, false), 6), LagVerdict::Keep);
    }

    #[test]
    fn the_lag_filter_remembers_a_bounded_number_of_abandoned_episodes() {
        let mut f = LagFilter::new(0).remembering(3);
        // Ten episodes abandoned (stale at their first record), none ever finishing.
        for ep in 0..10 {
            assert_eq!(f.check(&record(ep, 0, 0, false), 5), LagVerdict::Abandon);
        }
        assert_eq!(f.abandoned(), 3);
        // The newest three are still dropped; the oldest were forgotten.
        assert_eq!(f.check(&record(9, 1, 5, false), 5), LagVerdict::Drop);
        assert_eq!(f.check(&record(0, 1, 5, false), 5), LagVerdict::Keep);
        // Episodes that end are forgotten at once, and their order entries with them.
        for ep in 100..200 {
            f.check(&record(ep, 0, 0, false), 5);
            f.check(&record(ep, 1, 5, true), 5);
        }
        assert!(f.abandoned() <= 3);
        assert!(f.order.len() <= 6 + 1, "{}", f.order.len());
    }
}
