//! The run directory and the one-process training run.
//!
//! [`train`] drives the [`Trainer`] with an in-process actor component: each
//! iteration the actor acts on every env (uniform random actions during the warm-up,
//! the policy after), its records go through the reconciler into the replay, and the
//! agent makes as many updates as `update_ratio` × (env steps after warm-up) asks
//! for. Every `eval_every` env steps: `eval_episodes` deterministic episodes under the
//! same delay, a `metrics.csv` row, TensorBoard scalars, the learning curve, and a
//! checkpoint (written to a temporary folder, then renamed). This module also holds
//! what both drivers write: [`RunLog`], checkpoints, [`evaluate`].
//!
//! The run directory:
//!
//! ```text
//! config.toml                    the resolved configuration
//! provenance.json                what made the run (crate::provenance)
//! metrics.csv                    one row per evaluation
//! events.out.tfevents.*          the same scalars for TensorBoard
//! learning_curve.png             evaluation return over env steps
//! checkpoints/step-<N>/          agent (safetensors) + state.json; `latest` names the newest
//! ```

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use delayrl_actor::{Actor, Policy};
use delayrl_common::env::EnvError;
use delayrl_common::seed::{self, Stream};
use serde::{Deserialize, Serialize};

use crate::agent::{Agent, Losses};
use crate::config::TrainConfig;
use crate::nets::Dims;
use crate::replay::Replay;
use crate::tensorboard::EventWriter;
use crate::trainer::Trainer;

/// Errors of a training run.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// An environment error.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// A file in the run directory.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// libtorch refused to save or load.
    #[error("checkpoint {}: {source}", path.display())]
    Checkpoint {
        /// The checkpoint folder.
        path: PathBuf,
        /// tch's error.
        #[source]
        source: tch::TchError,
    },
    /// The run directory holds nothing to resume or evaluate.
    #[error("{0}")]
    Missing(String),
    /// An actor process kept dying; the run was stopped.
    #[error(transparent)]
    ActorsFailed(#[from] crate::launch::ActorFailure),
    /// The launcher's actor supervisor panicked (its actors may not have been stopped).
    #[error("the actor supervisor failed (a bug); actor processes may still be running")]
    Supervisor,
    /// A new run was pointed at a run directory that holds a run.
    #[error(
        "run directory {} already holds a run: --resume continues it, --overwrite starts it anew, or choose another --run-dir",
        .0.display()
    )]
    RunDirTaken(PathBuf),
    /// The configured device cannot be used here.
    #[error(transparent)]
    Hardware(#[from] crate::hardware::HardwareError),
    /// The run's `provenance.json` could not be kept.
    #[error(transparent)]
    Provenance(#[from] crate::provenance::ProvenanceError),
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.to_owned(),
        source,
    }
}

/// One row of `metrics.csv`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MetricsRow {
    /// Env steps so far.
    pub step: u64,
    /// Seconds since the run started.
    pub wall_time: f64,
    /// Mean deterministic evaluation return.
    pub eval_return: f64,
    /// Its standard deviation.
    pub eval_return_std: f64,
    /// Mean return of the last 10 training episodes (NaN before the first).
    pub train_return: f64,
    /// Last critic loss.
    pub critic_loss: f64,
    /// Last actor loss.
    pub actor_loss: f64,
    /// Last prediction / encoding loss.
    pub aux_loss: f64,
    /// Entropy temperature α.
    pub alpha: f64,
    /// Mean Q of the last batch.
    pub q: f64,
    /// Env steps per second since the start.
    pub env_steps_per_s: f64,
    /// Gradient updates so far.
    pub updates: u64,
    /// Training episodes finished.
    pub episodes: u64,
    /// Reconciler gaps + duplicates + malformed records so far (0 in a healthy run).
    pub record_faults: u64,
}

const CSV_HEADER: &str = "step,wall_time,eval_return,eval_return_std,train_return,critic_loss,actor_loss,aux_loss,alpha,q,env_steps_per_s,updates,episodes,record_faults";

impl MetricsRow {
    fn csv(&self) -> String {
        format!(
            "{},{:.3},{},{},{},{},{},{},{},{},{:.1},{},{},{}",
            self.step,
            self.wall_time,
            self.eval_return,
            self.eval_return_std,
            self.train_return,
            self.critic_loss,
            self.actor_loss,
            self.aux_loss,
            self.alpha,
            self.q,
            self.env_steps_per_s,
            self.updates,
            self.episodes,
            self.record_faults
        )
    }
}

/// The `[run]` table: how long, how often, seeded how, on how many threads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunSettings {
    /// Seed of every random stream (see `delayrl_common::seed`).
    pub seed: u64,
    /// Env steps to train for, all envs together.
    pub total_steps: u64,
    /// Env steps of uniform random actions before learning starts.
    pub warmup_steps: u64,
    /// Gradient updates per inserted env step.
    pub update_ratio: f64,
    /// Env steps between evaluations.
    pub eval_every: u64,
    /// Deterministic episodes per evaluation.
    pub eval_episodes: u32,
    /// Env steps between checkpoints; default: with every evaluation.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub checkpoint_every: Option<u64>,
    /// The learner's threads (`"auto"` or N; see [`crate::hardware::ThreadsChoice`]).
    pub learner_threads: crate::hardware::ThreadsChoice,
    /// The old name of `learner_threads`, still read (as `learner_threads`, with a
    /// note) so configs written before the rename load; never written.
    #[serde(default, skip_serializing)]
    pub torch_threads: Option<crate::hardware::ThreadsChoice>,
    /// Envs per actor (M).
    pub num_envs: u32,
    /// A one-process run (`train --in-process`); recorded in the run's config.
    pub in_process: bool,
}

impl Default for RunSettings {
    fn default() -> Self {
        Self {
            seed: 0,
            total_steps: 1_000_000,
            warmup_steps: 10_000,
            update_ratio: 1.0,
            eval_every: 5_000,
            eval_episodes: 10,
            checkpoint_every: None,
            learner_threads: crate::hardware::ThreadsChoice::Auto,
            torch_threads: None,
            num_envs: 1,
            in_process: false,
        }
    }
}

/// Counters a checkpoint carries beyond the agent.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RunState {
    /// Env steps done.
    pub env_steps: u64,
    /// Training episodes finished.
    pub episodes: u64,
    /// Next evaluation at this env step.
    pub next_eval: u64,
    /// The last policy version published (`serve`; 0 for one-process runs), so a
    /// resumed service numbers its versions on from it.
    #[serde(default)]
    pub policy_version: u64,
    /// The trainer's own state (with `replay.bin` beside it); none in checkpoints
    /// written before the replay was kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trainer: Option<TrainerState>,
}

/// What a trainer needs beyond the agent and the replay buffer to go on as if it had
/// not stopped.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainerState {
    /// The replay sampler's (and warm-up actions') generator.
    pub rng: rand_pcg::Pcg64,
    /// The last training returns (what `train_return` averages).
    pub train_returns: Vec<f64>,
    /// The env step the warm-up ends at.
    pub warmup_end: u64,
    /// The rate limiter: updates at its start, and the step learning started from.
    pub limiter: (u64, u64),
}

/// How a run is driven.
#[derive(Debug, Clone, Default)]
pub struct TrainOptions {
    /// Show a progress bar (on a terminal).
    pub progress: bool,
    /// Continue from the run directory's latest checkpoint.
    pub resume: bool,
    /// Start anew in a run directory that holds a run (its files are removed first).
    pub overwrite: bool,
    /// Cancelled to stop a one-process run early, with a checkpoint (the CLI's
    /// SIGINT/SIGTERM); `serve` takes its own stop token.
    pub stop: Option<tokio_util::sync::CancellationToken>,
}

/// What a finished run reports.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainSummary {
    /// Every evaluation row.
    pub rows: Vec<MetricsRow>,
    /// Env steps per second over the run.
    pub env_steps_per_s: f64,
    /// Env steps per second after the warm-up (acting with the policy, updating; the
    /// evaluations' time included).
    pub learning_steps_per_s: f64,
    /// The run directory.
    pub run_dir: PathBuf,
}

/// Evaluation: `episodes` deterministic episodes (one per env, run together).
pub fn evaluate(
    agent: &mut Agent,
    cfg: &TrainConfig,
    episodes: u32,
    seed: u64,
) -> Result<(f64, f64), EnvError> {
    let n = episodes.max(1) as usize;
    let mut actor = Actor::new(1, &cfg.env, n, seed, cfg.history_len(), cfg.window_len())?;
    let mut returns: Vec<Option<f64>> = vec![None; n];
    while returns.iter().any(Option::is_none) {
        let actions = agent.act(&actor.inputs(), true);
        let out = actor.step(&actions, agent.version())?;
        for ep in out.finished {
            let slot = &mut returns[ep.key.env_id as usize];
            if slot.is_none() {
                *slot = Some(ep.ret);
            }
        }
    }
    let r: Vec<f64> = returns.into_iter().flatten().collect();
    let mean = r.iter().sum::<f64>() / r.len() as f64;
    let std = (r.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / r.len() as f64).sqrt();
    Ok((mean, std))
}

/// Builds the agent a config describes, on its device and in its precision.
pub fn build_agent(cfg: &TrainConfig) -> Result<Agent, TrainError> {
    let device = cfg.agent.device.resolve()?;
    let precision = cfg.agent.precision.resolve(device);
    let probe = cfg.env.build(0)?;
    let dims = Dims {
        obs: probe.observation_space().dim() as i64,
        action: probe.action_space().dim() as i64,
        history: cfg.history_len() as i64,
        window: cfg.window_len() as i64,
    };
    Ok(Agent::new(
        cfg.agent(device, precision),
        dims,
        probe.action_space(),
        cfg.run.seed,
    ))
}

/// The newest checkpoint folder of a run directory.
pub fn latest_checkpoint(run_dir: &Path) -> Result<PathBuf, TrainError> {
    let pointer = run_dir.join("checkpoints").join("latest");
    let name = fs::read_to_string(&pointer).map_err(|_| {
        TrainError::Missing(format!(
            "{} has no checkpoint (no {})",
            run_dir.display(),
            pointer.display()
        ))
    })?;
    Ok(run_dir.join("checkpoints").join(name.trim()))
}

#[cfg(test)]
pub(crate) fn save_checkpoint(
    run_dir: &Path,
    agent: &Agent,
    state: &RunState,
) -> Result<PathBuf, TrainError> {
    save_checkpoint_with(run_dir, agent, state, &mut |_| Ok(()))
}

/// As [`save_checkpoint`], `extra` writing more files into the checkpoint folder (they
/// are checksummed with the rest).
pub(crate) fn save_checkpoint_with(
    run_dir: &Path,
    agent: &Agent,
    state: &RunState,
    extra: &mut dyn FnMut(&Path) -> Result<(), TrainError>,
) -> Result<PathBuf, TrainError> {
    let root = run_dir.join("checkpoints");
    fs::create_dir_all(&root).map_err(io_err(&root))?;
    let name = format!("step-{}", state.env_steps);
    let tmp = root.join(format!(".{name}.tmp"));
    let dir = root.join(&name);
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
    }
    fs::create_dir_all(&tmp).map_err(io_err(&tmp))?;
    agent.save(&tmp).map_err(|source| TrainError::Checkpoint {
        path: tmp.clone(),
        source,
    })?;
    let json = serde_json::to_string_pretty(state).expect("invariant: state serialises");
    fs::write(tmp.join("state.json"), json).map_err(io_err(&tmp))?;
    extra(&tmp)?;
    write_checksums(&tmp)?;
    if dir.exists() {
        fs::remove_dir_all(&dir).map_err(io_err(&dir))?;
    }
    fs::rename(&tmp, &dir).map_err(io_err(&dir))?;
    // Point `latest` at it atomically, then drop all but the two newest.
    let pointer = root.join("latest");
    let pointer_tmp = root.join(".latest.tmp");
    fs::write(&pointer_tmp, &name).map_err(io_err(&pointer_tmp))?;
    fs::rename(&pointer_tmp, &pointer).map_err(io_err(&pointer))?;
    // Keep the one just written (what `latest` names) and the newest other one.
    for (_, path) in checkpoints_by_step(&root)?
        .iter()
        .rev()
        .filter(|(n, _)| *n != state.env_steps)
        .skip(1)
    {
        let _ = fs::remove_dir_all(path);
    }
    Ok(dir)
}

/// What a run writes into its directory (`actors/` logs aside, which a new run's
/// actors overwrite).
const RUN_FILES: [&str; 9] = [
    "config.toml",
    crate::provenance::FILE,
    crate::serve::EXTERNAL_NOTE,
    "learner.log",
    "metrics.csv",
    "checkpoints",
    "learning_curve.png",
    "ingest.pb",
    "transitions.jsonl",
];

/// True when `run_dir` holds (part of) a run: its config, metrics, checkpoints or events.
pub fn holds_a_run(run_dir: &Path) -> bool {
    RUN_FILES.iter().any(|f| run_dir.join(f).exists())
        || fs::read_dir(run_dir).is_ok_and(|entries| {
            entries.flatten().any(|e| {
                e.file_name()
                    .to_string_lossy()
                    .starts_with("events.out.tfevents.")
            })
        })
}

/// Readies the run directory of a run that does not resume: a directory that holds a
/// run is refused ([`TrainError::RunDirTaken`]) unless `opts.overwrite`, which removes
/// that run's files (and nothing else) first.
pub fn prepare_run_dir(run_dir: &Path, opts: &TrainOptions) -> Result<(), TrainError> {
    if opts.resume || !holds_a_run(run_dir) {
        return Ok(());
    }
    if !opts.overwrite {
        return Err(TrainError::RunDirTaken(run_dir.to_owned()));
    }
    for f in RUN_FILES {
        let path = run_dir.join(f);
        let removed = if path.is_dir() {
            fs::remove_dir_all(&path)
        } else {
            fs::remove_file(&path)
        };
        match removed {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                return Err(TrainError::Io { path, source: e });
            }
            _ => {}
        }
    }
    remove_events(run_dir)
}

/// Removes the TensorBoard event files of `run_dir`.
fn remove_events(run_dir: &Path) -> Result<(), TrainError> {
    for entry in fs::read_dir(run_dir).map_err(io_err(run_dir))?.flatten() {
        if entry
            .file_name()
            .to_string_lossy()
            .starts_with("events.out.tfevents.")
        {
            fs::remove_file(entry.path()).map_err(io_err(&entry.path()))?;
        }
    }
    Ok(())
}

/// Loads the run's latest checkpoint into `agent`; returns its counters.
pub fn load_checkpoint(run_dir: &Path, agent: &mut Agent) -> Result<RunState, TrainError> {
    load_checkpoint_from(run_dir, agent).map(|(state, _)| state)
}

/// As [`load_checkpoint`], also saying which checkpoint folder was used (the newest
/// good one), so the rest of its files are read from the same one.
pub fn load_checkpoint_from(
    run_dir: &Path,
    agent: &mut Agent,
) -> Result<(RunState, PathBuf), TrainError> {
    let latest = latest_checkpoint(run_dir)?;
    // The newest first; a torn or corrupted one falls back to the one before.
    let mut candidates = vec![latest.clone()];
    candidates.extend(
        checkpoints_by_step(&run_dir.join("checkpoints"))?
            .into_iter()
            .rev()
            .map(|(_, p)| p)
            .filter(|p| *p != latest),
    );
    let mut failures = Vec::new();
    for dir in candidates {
        match load_one(&dir, agent) {
            Ok(state) => {
                if !failures.is_empty() {
                    tracing::warn!(
                        "checkpoint {} used instead of the newest: {}",
                        dir.display(),
                        failures.join("; ")
                    );
                }
                return Ok((state, dir));
            }
            Err(e) => failures.push(e.to_string()),
        }
    }
    Err(TrainError::Missing(format!(
        "no usable checkpoint in {}: {}",
        run_dir.join("checkpoints").display(),
        failures.join("; ")
    )))
}

/// Loads the checkpoint the run wrote at env step `step` into `agent`; the error
/// lists the steps the run has checkpoints of.
pub fn load_checkpoint_at(
    run_dir: &Path,
    step: u64,
    agent: &mut Agent,
) -> Result<(RunState, PathBuf), TrainError> {
    let root = run_dir.join("checkpoints");
    let found = if root.is_dir() {
        checkpoints_by_step(&root)?
    } else {
        Vec::new()
    };
    let Some((_, dir)) = found.iter().find(|(n, _)| *n == step) else {
        let held: Vec<String> = found.iter().map(|(n, _)| n.to_string()).collect();
        return Err(TrainError::Missing(format!(
            "{} has no checkpoint at env step {step} (it has: {})",
            run_dir.display(),
            if held.is_empty() {
                "none".to_owned()
            } else {
                held.join(", ")
            }
        )));
    };
    Ok((load_one(dir, agent)?, dir.clone()))
}

/// The `step-N` checkpoint folders under `root`, by step (oldest first).
fn checkpoints_by_step(root: &Path) -> Result<Vec<(u64, PathBuf)>, TrainError> {
    let mut found: Vec<(u64, PathBuf)> = fs::read_dir(root)
        .map_err(io_err(root))?
        .flatten()
        .filter_map(|e| {
            let n = e
                .file_name()
                .to_string_lossy()
                .strip_prefix("step-")?
                .parse()
                .ok()?;
            Some((n, e.path()))
        })
        .collect();
    found.sort();
    Ok(found)
}

/// Loads one checkpoint folder after checking its files against its checksums.
fn load_one(dir: &Path, agent: &mut Agent) -> Result<RunState, TrainError> {
    verify_checksums(dir)?;
    agent.load(dir).map_err(|source| TrainError::Checkpoint {
        path: dir.to_owned(),
        source,
    })?;
    let path = dir.join("state.json");
    let text = fs::read_to_string(&path).map_err(io_err(&path))?;
    serde_json::from_str(&text).map_err(|e| TrainError::Missing(format!("{}: {e}", path.display())))
}

/// The file in a checkpoint folder that lists its other files' CRC-32C and sizes.
const CHECKSUMS: &str = "CHECKSUMS";

/// `crc32c size name` for every file of `dir`, sorted by name.
fn checksum_lines(dir: &Path) -> Result<Vec<String>, TrainError> {
    let mut names: Vec<String> = fs::read_dir(dir)
        .map_err(io_err(dir))?
        .flatten()
        .filter(|e| e.path().is_file())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n != CHECKSUMS)
        .collect();
    names.sort();
    names
        .into_iter()
        .map(|name| {
            let path = dir.join(&name);
            let bytes = fs::read(&path).map_err(io_err(&path))?;
            Ok(format!(
                "{:08x} {} {name}",
                crate::tensorboard::crc32c(&bytes),
                bytes.len()
            ))
        })
        .collect()
}

fn write_checksums(dir: &Path) -> Result<(), TrainError> {
    let lines = checksum_lines(dir)?;
    let path = dir.join(CHECKSUMS);
    fs::write(&path, lines.join("\n") + "\n").map_err(io_err(&path))
}

/// Checks a checkpoint's files against its `CHECKSUMS` (one written before checksums
/// existed loads unchecked, with a warning).
fn verify_checksums(dir: &Path) -> Result<(), TrainError> {
    let path = dir.join(CHECKSUMS);
    let Ok(want) = fs::read_to_string(&path) else {
        tracing::warn!("{}: no {CHECKSUMS}, loaded unchecked", dir.display());
        return Ok(());
    };
    let got = checksum_lines(dir)?;
    let want: Vec<&str> = want.lines().filter(|l| !l.is_empty()).collect();
    if want != got {
        let bad: Vec<&str> = want
            .iter()
            .filter(|l| !got.iter().any(|g| g == *l))
            .filter_map(|l| l.split(' ').nth(2))
            .collect();
        return Err(TrainError::Missing(format!(
            "checkpoint {} is damaged ({} do not match their checksums)",
            dir.display(),
            if bad.is_empty() {
                "its file list does not".to_owned()
            } else {
                bad.join(", ")
            }
        )));
    }
    Ok(())
}

fn mean_last(returns: &[f64], n: usize) -> f64 {
    if returns.is_empty() {
        return f64::NAN;
    }
    let tail = &returns[returns.len().saturating_sub(n)..];
    tail.iter().sum::<f64>() / tail.len() as f64
}

/// Runs a one-process training run into `run_dir`: an actor component feeding the
/// [`Trainer`] (warm-up actions from the trainer's generator, then the policy), the
/// owed updates after every step, an evaluation every `eval_every` env steps.
pub fn train(
    cfg: &TrainConfig,
    run_dir: &Path,
    opts: &TrainOptions,
) -> Result<TrainSummary, TrainError> {
    let mut t = Trainer::open(cfg, run_dir, opts, 0)?;
    let cfg = t.config().clone();
    let num_envs = cfg.run.num_envs as usize;
    let build = |seed: u64| {
        Actor::new(
            0,
            &cfg.env,
            num_envs,
            seed,
            cfg.history_len(),
            cfg.window_len(),
        )
    };
    let (mut actor, log) = match t.take_resumed_actor() {
        // The checkpoint's actor log rebuilds the actor as it was, and the reconciler
        // with it: the run goes on as if it had not stopped.
        Some(log) if log.num_envs == num_envs => {
            let started = Instant::now();
            let mut actor = build(log.seed)?;
            for (actions, version) in log.steps() {
                let out = actor.step(actions, version)?;
                t.refeed(out.records);
            }
            tracing::info!(
                steps = log.versions.len(),
                seconds = started.elapsed().as_secs_f64(),
                "actor rebuilt from the checkpoint's log"
            );
            (actor, log)
        }
        other => {
            if other.is_some() {
                tracing::warn!("run.num_envs changed: the envs start new episodes");
            }
            // Env seeds of a run resumed without a log move on, so it does not replay
            // the same episodes.
            let seed = seed::derive(cfg.run.seed, Stream::ResumedEnvs(t.state().env_steps));
            let actor = build(seed)?;
            let log = crate::trainer::ActorLog::new(seed, num_envs, actor.action_dim());
            (actor, log)
        }
    };
    t.keep_actor_log(log);
    let (obs_dim, action_dim) = (actor.obs_dim(), actor.action_dim());
    tracing::info!(
        env = %cfg.env.id, delay = %cfg.env.delay, method = %cfg.agent.method, algo = %cfg.agent.algo,
        history = cfg.history_len(), replay_mib = t.replay().config().capacity * Replay::bytes_per_step(obs_dim, action_dim) / (1 << 20),
        device = %cfg.agent.device, precision = ?cfg.agent.precision, learner_threads = cfg.learner_threads(), torch_threads = cfg.torch_threads(), fast_path = t.agent().fast(),
        "training"
    );
    while !t.all_in() {
        t.learning_started();
        let actions = if t.warming_up() {
            t.random_actions(num_envs)
        } else {
            t.agent_mut().act(&actor.inputs(), false)
        };
        let version = t.agent().version();
        t.log_actions(&actions, version);
        let out = actor.step(&actions, version)?;
        t.ingest(out.records, &mut |_| Ok(()))?;
        for e in &out.finished {
            t.episode_finished(e.ret);
        }
        t.catch_up();
        t.progress();
        if t.eval_due() || t.all_in() {
            t.evaluate()?;
        }
        t.checkpoint_if_due()?;
        if opts.stop.as_ref().is_some_and(|s| s.is_cancelled()) {
            // Stopped early (SIGINT/SIGTERM): keep what was learned; `--resume` goes on.
            let dir = t.checkpoint()?;
            tracing::info!(env_steps = t.state().env_steps, checkpoint = %dir.display(), "stopped; checkpoint written");
            break;
        }
    }
    t.finish()
}

/// The files of a run directory a run writes as it goes: `metrics.csv`, TensorBoard
/// events, the learning curve, checkpoints; and the progress bar.
pub(crate) struct RunLog {
    run_dir: PathBuf,
    metrics_path: PathBuf,
    metrics: fs::File,
    events: EventWriter,
    bar: Option<indicatif::ProgressBar>,
    rows: Vec<MetricsRow>,
    start: Instant,
    start_steps: u64,
}

impl std::fmt::Debug for RunLog {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunLog")
            .field("run_dir", &self.run_dir)
            .field("rows", &self.rows.len())
            .finish_non_exhaustive()
    }
}

impl RunLog {
    /// Opens the run directory's files: a fresh run starts them anew, a resumed one
    /// appends to its own.
    pub(crate) fn open(
        cfg: &TrainConfig,
        run_dir: &Path,
        opts: &TrainOptions,
        state: &RunState,
    ) -> Result<Self, TrainError> {
        let metrics_path = run_dir.join("metrics.csv");
        let append = opts.resume && metrics_path.exists();
        if append {
            // Rows written after the checkpoint resumed from (a run killed between its
            // evaluation and its next checkpoint) are done again: drop them.
            keep_rows_up_to(&metrics_path, state.env_steps)?;
        }
        let mut metrics = fs::OpenOptions::new()
            .create(true)
            .write(true)
            .append(append)
            .truncate(!append)
            .open(&metrics_path)
            .map_err(io_err(&metrics_path))?;
        if !append {
            writeln!(metrics, "{CSV_HEADER}").map_err(io_err(&metrics_path))?;
            // The old run's TensorBoard events would mix with this one's.
            remove_events(run_dir)?;
        }
        let events = EventWriter::create(run_dir).map_err(io_err(run_dir))?;
        let bar = opts
            .progress
            .then(|| progress_bar(cfg.run.total_steps, state.env_steps));
        Ok(Self {
            run_dir: run_dir.to_owned(),
            metrics_path,
            metrics,
            events,
            bar,
            rows: Vec::new(),
            start: Instant::now(),
            start_steps: state.env_steps,
        })
    }

    /// Moves the progress bar.
    pub(crate) fn progress(&self, env_steps: u64) {
        if let Some(bar) = &self.bar {
            bar.set_position(env_steps);
        }
    }

    /// Shows a message beside the progress bar.
    pub(crate) fn message(&self, msg: String) {
        if let Some(bar) = &self.bar {
            bar.set_message(msg);
        }
    }

    /// Evaluates the agent, writes a metrics row, TensorBoard scalars and the learning
    /// curve, and moves `state.next_eval` on.
    pub(crate) fn evaluation(
        &mut self,
        cfg: &TrainConfig,
        agent: &mut Agent,
        state: &mut RunState,
        train_returns: &[f64],
        losses: &Losses,
        record_faults: u64,
    ) -> Result<(), TrainError> {
        // An external env is stepped by its actors only: no evaluation (the row's
        // eval columns are NaN; train_return is the actors' returns).
        let (eval_return, eval_return_std) = if cfg.env.is_external() {
            (f64::NAN, f64::NAN)
        } else {
            evaluate(
                agent,
                cfg,
                cfg.run.eval_episodes,
                seed::derive(cfg.run.seed, Stream::Evaluation(state.env_steps)),
            )?
        };
        let elapsed = self.start.elapsed().as_secs_f64();
        let row = MetricsRow {
            step: state.env_steps,
            wall_time: elapsed,
            eval_return,
            eval_return_std,
            train_return: mean_last(train_returns, 10),
            critic_loss: losses.critic,
            actor_loss: losses.actor,
            aux_loss: losses.aux,
            alpha: losses.alpha,
            q: losses.q,
            env_steps_per_s: (state.env_steps - self.start_steps) as f64 / elapsed.max(1e-9),
            updates: agent.updates(),
            episodes: state.episodes,
            record_faults,
        };
        let path = &self.metrics_path;
        writeln!(self.metrics, "{}", row.csv()).map_err(io_err(path))?;
        self.metrics.flush().map_err(io_err(path))?;
        for (tag, value) in [
            ("charts/eval_return", row.eval_return),
            ("charts/train_return", row.train_return),
            ("charts/env_steps_per_s", row.env_steps_per_s),
            ("losses/critic", row.critic_loss),
            ("losses/actor", row.actor_loss),
            ("losses/aux", row.aux_loss),
            ("losses/alpha", row.alpha),
            ("losses/q", row.q),
        ] {
            self.events
                .scalar(tag, row.step, value)
                .map_err(io_err(self.events.path()))?;
        }
        self.events.flush().map_err(io_err(&self.run_dir))?;
        tracing::info!(
            step = row.step,
            eval_return = format!("{:.1}", row.eval_return),
            train_return = format!("{:.1}", row.train_return),
            sps = format!("{:.0}", row.env_steps_per_s),
            "evaluation"
        );
        self.message(if row.eval_return.is_nan() {
            format!("train {:.1}", row.train_return)
        } else {
            format!("eval {:.1}", row.eval_return)
        });
        self.rows.push(row);
        while state.next_eval <= state.env_steps {
            state.next_eval += cfg.run.eval_every;
        }
        crate::plot::learning_curve(
            &self.metrics_path,
            &self.run_dir.join("learning_curve.png"),
            &crate::plot::run_title(cfg),
        )
        .unwrap_or_else(|e| tracing::warn!("learning curve not drawn: {e}"));

        Ok(())
    }

    /// Writes a scalar to the TensorBoard events.
    pub(crate) fn scalar(&mut self, tag: &str, step: u64, value: f64) -> Result<(), TrainError> {
        self.events
            .scalar(tag, step, value)
            .map_err(io_err(self.events.path()))
    }

    /// Closes the bar; returns the rows and the seconds since the start.
    pub(crate) fn finish(self) -> (Vec<MetricsRow>, f64) {
        if let Some(bar) = &self.bar {
            bar.finish();
        }
        (self.rows, self.start.elapsed().as_secs_f64())
    }
}

/// Rewrites `metrics.csv` keeping its header and the rows of steps up to `env_steps`.
fn keep_rows_up_to(path: &Path, env_steps: u64) -> Result<(), TrainError> {
    let text = fs::read_to_string(path).map_err(io_err(path))?;
    let kept: Vec<&str> = text
        .lines()
        .enumerate()
        .filter(|(i, line)| {
            *i == 0
                || line
                    .split(',')
                    .next()
                    .and_then(|step| step.parse::<u64>().ok())
                    .is_some_and(|step| step <= env_steps)
        })
        .map(|(_, line)| line)
        .collect();
    if kept.len() == text.lines().count() {
        return Ok(());
    }
    let tmp = path.with_extension("csv.tmp");
    fs::write(&tmp, kept.join("\n") + "\n").map_err(io_err(&tmp))?;
    fs::rename(&tmp, path).map_err(io_err(path))
}

fn progress_bar(total: u64, at: u64) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(total);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} steps {per_sec} {msg} ETA {eta}",
        )
        .expect("invariant: a valid template"),
    );
    bar.set_position(at);
    bar
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An empty scratch run directory, a tiny config and its agent.
    fn scratch(name: &str) -> (PathBuf, TrainConfig, Agent) {
        let dir = std::env::temp_dir().join(format!("delayrl-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        let cfg = TrainConfig::from_toml(
            "[agent]\nhidden = [8, 8]\n[env]\nid = \"InvertedPendulum-v4\"\n",
        )
        .expect("config");
        let agent = build_agent(&cfg).expect("agent");
        (dir, cfg, agent)
    }

    /// A checkpoint of `agent` at `env_steps`.
    fn save_at(dir: &Path, agent: &Agent, env_steps: u64) -> PathBuf {
        let state = RunState {
            env_steps,
            ..RunState::default()
        };
        save_checkpoint(dir, agent, &state).expect("save")
    }

    #[test]
    fn the_checkpoint_latest_names_is_never_pruned() {
        let (dir, cfg, agent) = scratch("prune");
        // An older run's checkpoints numbered above the new one's.
        for n in [300, 400] {
            save_at(&dir, &agent, n);
        }
        let written = save_at(&dir, &agent, 100);
        assert!(written.exists(), "the checkpoint just written stays");
        assert_eq!(
            latest_checkpoint(&dir).expect("latest"),
            dir.join("checkpoints/step-100")
        );
        let mut other = build_agent(&cfg).expect("agent");
        assert_eq!(
            load_checkpoint(&dir, &mut other).expect("load").env_steps,
            100
        );
        // It and the newest other one are kept.
        assert!(dir.join("checkpoints/step-400").exists());
        assert!(!dir.join("checkpoints/step-300").exists());
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn overwriting_removes_only_the_runs_files() {
        let dir = std::env::temp_dir().join(format!("delayrl-overwrite-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(dir.join("checkpoints/step-5")).expect("dir");
        fs::create_dir_all(dir.join("actors")).expect("dir");
        for f in [
            "metrics.csv",
            "config.toml",
            "events.out.tfevents.1.host",
            "notes.txt",
        ] {
            fs::write(dir.join(f), "x").expect("file");
        }
        let fresh = TrainOptions::default();
        assert!(matches!(
            prepare_run_dir(&dir, &fresh),
            Err(TrainError::RunDirTaken(_))
        ));
        assert!(
            dir.join("metrics.csv").exists(),
            "a refusal removes nothing"
        );
        let resume = TrainOptions {
            resume: true,
            ..TrainOptions::default()
        };
        prepare_run_dir(&dir, &resume).expect("resuming is allowed");
        let overwrite = TrainOptions {
            overwrite: true,
            ..TrainOptions::default()
        };
        prepare_run_dir(&dir, &overwrite).expect("overwrite");
        assert!(!holds_a_run(&dir));
        assert!(dir.join("notes.txt").exists() && dir.join("actors").exists());
        prepare_run_dir(&dir, &fresh).expect("an empty directory takes a new run");
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_damaged_newest_checkpoint_falls_back_to_the_one_before() {
        let (dir, cfg, agent) = scratch("torn");
        for n in [100, 200] {
            save_at(&dir, &agent, n);
        }
        let newest = dir.join("checkpoints/step-200");
        assert!(newest.join(CHECKSUMS).exists());
        let mut other = build_agent(&cfg).expect("agent");
        assert_eq!(
            load_checkpoint(&dir, &mut other).expect("load").env_steps,
            200
        );
        // Flip one byte of the newest's weights: the one before is used.
        let flip = |ckpt: &Path| {
            let file = fs::read_dir(ckpt)
                .expect("dir")
                .flatten()
                .map(|e| e.path())
                .find(|p| p.extension().is_some_and(|x| x == "safetensors"))
                .expect("a weights file");
            let mut bytes = fs::read(&file).expect("read");
            let i = bytes.len() - 3;
            bytes[i] ^= 0x5a;
            fs::write(&file, bytes).expect("write");
        };
        flip(&newest);
        assert_eq!(
            load_checkpoint(&dir, &mut other)
                .expect("fallback")
                .env_steps,
            100
        );
        // Both damaged: one error naming the damage.
        flip(&dir.join("checkpoints/step-100"));
        let e = load_checkpoint(&dir, &mut other)
            .expect_err("nothing usable")
            .to_string();
        assert!(
            e.contains("no usable checkpoint") && e.contains("damaged"),
            "{e}"
        );
        let _ = fs::remove_dir_all(&dir);
    }
}
