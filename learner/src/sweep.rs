//! `delayrl-learner sweep`: a grid of runs, expanded, run in parallel, resumable.
//!
//! A grid file (TOML):
//!
//! ```toml
//! base = "../configs/paper.toml"   # optional, relative to the grid file
//! seeds = [0, 1, 2]                # run.seed of every cell (default [0])
//!
//! [set]                            # every run
//! "run.total_steps" = 100000
//!
//! [axes]                           # crossed with each other and with every cell
//! "env.id" = ["Hopper-v4", "Walker2d-v4"]
//!
//! [[cells]]                        # one group of runs each; a list expands
//! "agent.method" = "vanilla"
//! "env.delay.max" = 0
//! [[cells]]
//! "agent.method" = ["vanilla", "augmented-mlp"]
//! "env.delay.kind" = ["fixed", "unfixed"]
//! "env.delay.max" = 4
//! seeds = [0]                      # this cell's own seeds (default: the grid's)
//! ```
//!
//! (`order = "cell"` at the top runs each cell on every seed before the next cell;
//! the default, `order = "seed"`, runs every cell's first seed before any second.)
//!
//! Every key is a config key as `--set` takes it. Each run is the base config with
//! `set`, one value of every axis, one expansion of one cell and one seed on top, in
//! `OUT/<name>`, where the name is readable and stable: env, delay, method, then any
//! other key the grid varies, then the seed (`Hopper-v4-fixed4-augmented-mlp-seed0`).
//! Every config is built and checked before anything runs. They run seed by seed
//! (every run of the first seed before any of the second; with `order = "cell"`,
//! each cell on every seed before the next cell), cell by cell in the grid's order,
//! each cell expansion on every axis value in turn, so a long sweep fills whole rows
//! of its table first (or, by cell, its first rows with error bars): list the cells
//! that matter most first. The order does not change the runs, only when each runs,
//! so a sweep under way may change it and resume. Runs are
//! `delayrl-learner train` child processes (`--in-process` unless `--distributed`),
//! at most `--parallel` at once, each with its share of the cores as
//! `run.learner_threads` (the cores over `--parallel`, at least 1) unless the grid
//! sets it, its output in `OUT/<name>.log`. The thread count is not part of a run's identity (a run
//! may resume with another share; records that name the key's old name,
//! `run.torch_threads`, compare the same). A run whose `metrics.csv` reaches
//! its `run.total_steps` is skipped; one with a checkpoint resumes from it; anything
//! else starts afresh. A failed run is reported and the sweep goes on; SIGINT/SIGTERM
//! stops the runs (each writes a checkpoint) and the sweep, which a second invocation
//! resumes. Each run is a process group of its own, so a terminal's Ctrl-C reaches
//! the sweep alone and each run gets one SIGTERM from it; runs also get SIGTERM when
//! the sweep dies. `OUT/sweep.json` lists every run with its overrides. With
//! `--max-runs N` a command starts at most N runs (the first N not finished, in
//! order) and stops when they end, so a session with time for one long run starts
//! exactly one.

use std::collections::BTreeMap;
use std::fs;
use std::io::Write;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::config::{ConfigError, TrainConfig};

/// What to sweep.
#[derive(Debug, Clone, clap::Args)]
pub struct SweepArgs {
    /// The grid file.
    #[arg(long)]
    pub grid: PathBuf,
    /// The folder of the runs.
    #[arg(long)]
    pub out: PathBuf,
    /// Runs at once (default: one per core).
    #[arg(long)]
    pub parallel: Option<usize>,
    /// Distributed runs (a learner and its actor processes each) instead of
    /// one-process runs; these do not regenerate bit for bit.
    #[arg(long)]
    pub distributed: bool,
    /// List the runs and what would be done with each, and stop.
    #[arg(long)]
    pub dry_run: bool,
    /// Start at most N runs (the first N not finished, in the sweep's order), wait for
    /// them and stop: the rest wait for a later command.
    #[arg(long, value_name = "N")]
    pub max_runs: Option<usize>,
}

/// Errors of a sweep.
#[derive(Debug, thiserror::Error)]
pub enum SweepError {
    /// The grid file is wrong.
    #[error("{}: {reason}", path.display())]
    Grid {
        /// The grid file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// One run's config is wrong.
    #[error("{}: run {run}: {source}", path.display())]
    Config {
        /// The grid file.
        path: PathBuf,
        /// The run's name.
        run: String,
        /// The config error.
        #[source]
        source: ConfigError,
    },
    /// A file or process could not be handled.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A run folder holds a run of another config.
    #[error(
        "{}: holds a run of other settings than this grid's ({reason}); remove it or sweep into another folder",
        dir.display()
    )]
    Changed {
        /// The run folder.
        dir: PathBuf,
        /// What differs.
        reason: String,
    },
    /// Some runs failed.
    #[error("{failed} of {total} runs failed: {names}")]
    Failed {
        /// Failed runs.
        failed: usize,
        /// Runs.
        total: usize,
        /// Their names.
        names: String,
    },
    /// The sweep was stopped.
    #[error("stopped: {done} of {total} runs done; run the same command again to go on")]
    Stopped {
        /// Runs finished.
        done: usize,
        /// Runs.
        total: usize,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> SweepError + '_ {
    move |source| SweepError::Io {
        path: path.to_owned(),
        source,
    }
}

/// The grid file as written.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct GridFile {
    #[serde(default)]
    base: Option<PathBuf>,
    #[serde(default)]
    seeds: Option<Vec<u64>>,
    #[serde(default)]
    set: toml::Table,
    #[serde(default)]
    axes: toml::Table,
    #[serde(default)]
    cells: Vec<toml::Table>,
    #[serde(default)]
    order: Option<String>,
}

/// One run of a sweep.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepRun {
    /// Its folder's name under the sweep's folder.
    pub name: String,
    /// The `--set` overrides on top of the base config, in order.
    pub overrides: Vec<String>,
    /// Its `run.total_steps`, from the config the base and overrides make (not
    /// stored: they decide it).
    #[serde(skip)]
    pub total_steps: u64,
}

/// A sweep: the base config and the runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sweep {
    /// The base config file, if any: absolute as read from a grid; in `sweep.json`,
    /// relative to the sweep's folder (so a committed sweep names no machine's path).
    pub base: Option<PathBuf>,
    /// The runs, in grid order.
    pub runs: Vec<SweepRun>,
}

/// A TOML value as `--set` reads it.
fn set_value(v: &toml::Value) -> String {
    v.to_string()
}

/// Every combination of `keys`' values (a list expands, anything else is one value),
/// in key order, the last key varying fastest.
fn product(table: &toml::Table) -> Vec<Vec<(String, toml::Value)>> {
    let mut out = vec![Vec::new()];
    for (key, value) in table {
        let values = match value {
            toml::Value::Array(items) => items.clone(),
            other => vec![other.clone()],
        };
        out = out
            .into_iter()
            .flat_map(|prefix| {
                values.iter().map(move |v| {
                    let mut next = prefix.clone();
                    next.push((key.clone(), v.clone()));
                    next
                })
            })
            .collect();
    }
    out
}

/// Characters a run name keeps (others become `_`).
fn clean(text: &str) -> String {
    text.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '-' | '.' | '_') {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// Keys the name shows in its fixed part.
const NAMED: [&str; 5] = [
    "env.id",
    "env.delay.kind",
    "env.delay.max",
    "agent.method",
    "run.seed",
];

/// The run's name from its config and the other keys the grid varies.
fn run_name(cfg: &TrainConfig, varied: &[(String, toml::Value)]) -> String {
    let d = &cfg.env.delay;
    let delay = if d.max == 0 {
        "d0".to_owned()
    } else {
        format!("{}{}", d.kind, d.max)
    };
    let mut name = format!("{}-{delay}-{}", cfg.env.id, cfg.agent.method);
    for (key, value) in varied {
        if NAMED.contains(&key.as_str()) {
            continue;
        }
        let short = key.rsplit('.').next().unwrap_or(key);
        let value = match value {
            toml::Value::String(s) => s.clone(),
            other => other.to_string(),
        };
        name.push_str(&format!("-{short}{value}"));
    }
    clean(&format!("{name}-seed{}", cfg.run.seed))
}

impl Sweep {
    /// Reads and expands a grid file, building and checking every run's config.
    pub fn from_file(path: &Path) -> Result<Self, SweepError> {
        let bad = |reason: String| SweepError::Grid {
            path: path.to_owned(),
            reason,
        };
        let text = fs::read_to_string(path).map_err(io(path))?;
        let grid: GridFile = toml::from_str(&text).map_err(|e| bad(e.message().to_owned()))?;
        let base = grid
            .base
            .as_ref()
            .map(|b| {
                let p = path.parent().unwrap_or(Path::new(".")).join(b);
                p.canonicalize()
                    .map_err(|e| bad(format!("base {}: {e}", p.display())))
            })
            .transpose()?;
        let seeds = grid.seeds.unwrap_or_else(|| vec![0]);
        if seeds.is_empty() {
            return Err(bad("seeds: give at least one".into()));
        }
        for (table, what) in [(&grid.set, "set"), (&grid.axes, "axes")] {
            if let Some((k, _)) = table.iter().find(|(_, v)| v.is_table()) {
                return Err(bad(format!(
                    "{what}.{k}: write keys dotted and quoted (\"env.delay.max\" = 4), not as tables"
                )));
            }
        }
        if grid.set.contains_key("run.seed") || grid.axes.contains_key("run.seed") {
            return Err(bad("run.seed: the seeds list sets it".into()));
        }
        if let Some((k, _)) = grid.axes.iter().find(|(_, v)| !v.is_array()) {
            return Err(bad(format!(
                "axes.{k}: an axis is a list of values (a single value goes in [set])"
            )));
        }
        let cells = if grid.cells.is_empty() {
            vec![toml::Table::new()]
        } else {
            grid.cells
        };
        // A cell's own `seeds` list replaces the grid's for that cell.
        let mut cell_seeds: Vec<(toml::Table, Vec<u64>)> = Vec::new();
        for (i, mut cell) in cells.into_iter().enumerate() {
            let own = match cell.remove("seeds") {
                None => seeds.clone(),
                Some(v) => {
                    let list = v
                        .as_array()
                        .map(|a| {
                            a.iter()
                                .map(|x| x.as_integer().and_then(|n| u64::try_from(n).ok()))
                                .collect::<Option<Vec<u64>>>()
                        })
                        .unwrap_or(None)
                        .filter(|l| !l.is_empty());
                    list.ok_or_else(|| {
                        bad(format!(
                            "cells[{i}].seeds: a cell's seeds are a non-empty list of seeds (0, 1, ...), not {v}"
                        ))
                    })?
                }
            };
            if cell.contains_key("run.seed") {
                return Err(bad(format!(
                    "cells[{i}].run.seed: a seeds list sets it (`seeds = [...]` in the cell)"
                )));
            }
            cell_seeds.push((cell, own));
        }
        // Every seed any cell runs, the grid's first, in order of first appearance.
        let mut all_seeds = seeds.clone();
        for (_, own) in &cell_seeds {
            for s in own {
                if !all_seeds.contains(s) {
                    all_seeds.push(*s);
                }
            }
        }
        let fixed: Vec<String> = grid
            .set
            .iter()
            .map(|(k, v)| format!("{k}={}", set_value(v)))
            .collect();
        TrainConfig::load(base.as_deref(), &[]).map_err(|source| SweepError::Config {
            path: path.to_owned(),
            run: "base".into(),
            source,
        })?;
        let mut runs = Vec::new();
        // Axes innermost: each cell expansion (a row of the table) runs on every axis
        // value (every env) in turn. Outside that, seed by seed (every cell's first
        // seed before any second seed: whole rows early, without error bars) or cell
        // by cell (each cell on every seed before the next: its error bars early).
        let order: Vec<(u64, &toml::Table)> = match grid.order.as_deref() {
            None | Some("seed") => all_seeds
                .iter()
                .flat_map(|s| {
                    cell_seeds
                        .iter()
                        .filter(move |(_, own)| own.contains(s))
                        .map(move |(c, _)| (*s, c))
                })
                .collect(),
            Some("cell") => cell_seeds
                .iter()
                .flat_map(|(c, own)| own.iter().map(move |s| (*s, c)))
                .collect(),
            Some(other) => {
                return Err(bad(format!(
                    "order: \"{other}\" is not an order (\"seed\" or \"cell\")"
                )));
            }
        };
        for (seed, cell) in order {
            for expansion in product(cell) {
                for axis in product(&grid.axes) {
                    let varied: Vec<(String, toml::Value)> =
                        axis.iter().chain(&expansion).cloned().collect();
                    let mut overrides = fixed.clone();
                    overrides.extend(varied.iter().map(|(k, v)| format!("{k}={}", set_value(v))));
                    overrides.push(format!("run.seed={seed}"));
                    let cfg = TrainConfig::load(base.as_deref(), &overrides).map_err(|source| {
                        SweepError::Config {
                            path: path.to_owned(),
                            run: overrides.join(" "),
                            source,
                        }
                    })?;
                    runs.push(SweepRun {
                        name: run_name(&cfg, &varied),
                        overrides,
                        total_steps: cfg.run.total_steps,
                    });
                }
            }
        }
        let mut seen = BTreeMap::new();
        for r in &runs {
            if let Some(other) = seen.insert(r.name.clone(), r) {
                return Err(bad(format!(
                    "two runs would be named {}: [{}] and [{}] (a key the grid sets twice?)",
                    r.name,
                    other.overrides.join(" "),
                    r.overrides.join(" ")
                )));
            }
        }
        Ok(Self { base, runs })
    }
}

/// Where a run stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunState {
    /// Nothing there (or a run that never reached a checkpoint): start it.
    New,
    /// A checkpoint and not all steps: resume it.
    Interrupted,
    /// Its `metrics.csv` reaches `run.total_steps`.
    Finished,
}

/// The last evaluated env step of `metrics.csv` and its evaluation return.
fn last_row(metrics: &Path) -> Option<(u64, f64)> {
    let text = fs::read_to_string(metrics).ok()?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next()?.split(',').collect();
    let step = header.iter().position(|h| *h == "step")?;
    let ret = header.iter().position(|h| *h == "eval_return")?;
    let last = lines.rfind(|l| !l.trim().is_empty())?;
    let f: Vec<&str> = last.split(',').collect();
    Some((f.get(step)?.parse().ok()?, f.get(ret)?.parse().ok()?))
}

/// Whether an override sets the learner's threads (under either name: records
/// written before the rename say `run.torch_threads`).
pub fn sets_threads(o: &str) -> bool {
    o.starts_with("run.learner_threads=") || o.starts_with("run.torch_threads=")
}

/// Whether two lists of overrides make the same run: the thread count is how a run
/// computes (it may resume with another share of another machine's cores), not what.
fn same_run(a: &[String], b: &[String]) -> bool {
    let what =
        |o: &[String]| -> Vec<String> { o.iter().filter(|o| !sets_threads(o)).cloned().collect() };
    what(a) == what(b)
}

/// What the sweep finds in `dir` for `run`.
fn state(dir: &Path, run: &SweepRun) -> Result<RunState, SweepError> {
    let record = dir.join("sweep-run.json");
    if let Ok(text) = fs::read_to_string(&record) {
        let held: SweepRun = serde_json::from_str(&text).map_err(|e| SweepError::Changed {
            dir: dir.to_owned(),
            reason: format!("{}: {e}", record.display()),
        })?;
        if !same_run(&held.overrides, &run.overrides) {
            return Err(SweepError::Changed {
                dir: dir.to_owned(),
                reason: format!(
                    "it was run with [{}], the grid now says [{}]",
                    held.overrides.join(" "),
                    run.overrides.join(" ")
                ),
            });
        }
    } else if crate::train::holds_a_run(dir) {
        return Err(SweepError::Changed {
            dir: dir.to_owned(),
            reason: "it has no sweep-run.json: not a run of a sweep".into(),
        });
    }
    if last_row(&dir.join("metrics.csv")).is_some_and(|(step, _)| step >= run.total_steps) {
        return Ok(RunState::Finished);
    }
    if crate::train::latest_checkpoint(dir).is_ok_and(|c| c.is_dir()) {
        return Ok(RunState::Interrupted);
    }
    Ok(RunState::New)
}

fn elapsed(d: Duration) -> String {
    let s = d.as_secs();
    if s >= 3600 {
        format!("{}h{:02}m", s / 3600, s % 3600 / 60)
    } else {
        format!("{}m{:02}s", s / 60, s % 60)
    }
}

/// The last `error:` line (or the last line) of a run's log.
fn last_error(log: &Path) -> String {
    let text = fs::read_to_string(log).unwrap_or_default();
    text.lines()
        .rev()
        .find(|l| l.starts_with("error:"))
        .or_else(|| text.lines().rev().find(|l| !l.trim().is_empty()))
        .unwrap_or("(no output)")
        .to_owned()
}

struct Running {
    index: usize,
    child: Child,
    started: Instant,
}

/// Runs the sweep; `stop` ends it early (the runs checkpoint).
pub fn sweep(
    args: &SweepArgs,
    stop: &tokio_util::sync::CancellationToken,
) -> Result<(), SweepError> {
    let plan = Sweep::from_file(&args.grid)?;
    let total = plan.runs.len();
    fs::create_dir_all(&args.out).map_err(io(&args.out))?;
    let mut todo = Vec::new();
    let mut done = 0;
    for (i, run) in plan.runs.iter().enumerate() {
        let dir = args.out.join(&run.name);
        let st = state(&dir, run)?;
        if args.dry_run {
            println!(
                "{:<11} {}  [{}]",
                format!("{st:?}"),
                run.name,
                run.overrides.join(" ")
            );
        }
        match st {
            RunState::Finished => done += 1,
            s => todo.push((i, s)),
        }
    }
    let listing = args.out.join("sweep.json");
    let listed = Sweep {
        base: plan
            .base
            .as_deref()
            .map(|b| crate::report::relative(b, &args.out)),
        runs: plan.runs.clone(),
    };
    let text = serde_json::to_string_pretty(&listed).expect("invariant: the plan serialises");
    if args.dry_run {
        return Ok(());
    }
    fs::write(&listing, text + "\n").map_err(io(&listing))?;
    let parallel = args
        .parallel
        .unwrap_or_else(crate::hardware::available_cores)
        .max(1);
    // Each run's share of the cores, so parallel runs never oversubscribe (a
    // distributed run's actor processes act at its learner's pace and take little of
    // them: its learner gets the same share, `hardware::ThreadsChoice::resolve`).
    let share = (crate::hardware::available_cores() / parallel).max(1);
    println!(
        "sweep: {total} runs, {done} finished before, {} to run, {parallel} at a time, into {}",
        todo.len(),
        args.out.display()
    );
    let cpu = crate::hardware::cpu_kind();
    let exe = std::env::current_exe().map_err(io(Path::new("the delayrl-learner binary")))?;
    let left_for_later = args.max_runs.map_or(0, |n| todo.len().saturating_sub(n));
    let mut queue = todo.into_iter().take(args.max_runs.unwrap_or(usize::MAX));
    let mut running: Vec<Running> = Vec::new();
    let mut failed: Vec<String> = Vec::new();
    let mut last_report = Instant::now();
    let mut stopping = false;
    loop {
        while !stopping && !stop.is_cancelled() && running.len() < parallel {
            let Some((index, st)) = queue.next() else {
                break;
            };
            let run = &plan.runs[index];
            let dir = args.out.join(&run.name);
            fs::create_dir_all(&dir).map_err(io(&dir))?;
            let record = dir.join("sweep-run.json");
            // The run and the CPU it runs on (an f32 run regenerates bit for bit on
            // the same kind of CPU; `state` reads only the run back).
            let mut held = serde_json::to_value(run).expect("invariant: a run serialises");
            held["cpu"] = cpu.as_str().into();
            let json = serde_json::to_string_pretty(&held).expect("invariant: a value serialises");
            fs::write(&record, json + "\n").map_err(io(&record))?;
            let log = args.out.join(format!("{}.log", run.name));
            let file = fs::File::create(&log).map_err(io(&log))?;
            let err = file.try_clone().map_err(io(&log))?;
            let mut cmd = Command::new(&exe);
            cmd.arg("train")
                .arg("--no-progress")
                .arg("--run-dir")
                .arg(&dir);
            if !args.distributed {
                cmd.arg("--in-process");
            }
            match st {
                RunState::Interrupted => {
                    cmd.arg("--resume");
                }
                _ => {
                    cmd.arg("--overwrite");
                }
            }
            if let Some(base) = &plan.base {
                cmd.arg("--config").arg(base);
            }
            if !run.overrides.iter().any(|o| sets_threads(o)) {
                cmd.arg("--set").arg(format!("run.learner_threads={share}"));
            }
            for o in &run.overrides {
                cmd.arg("--set").arg(o);
            }
            cmd.stdin(Stdio::null())
                .stdout(Stdio::from(file))
                .stderr(Stdio::from(err))
                // Its own process group: a terminal's Ctrl-C reaches the sweep alone,
                // which stops each run with exactly one SIGTERM (a second signal would
                // make the run exit at once, without its last checkpoint).
                .process_group(0);
            // SAFETY: prctl is async-signal-safe; the closure allocates nothing. A
            // sweep that dies (even by SIGKILL) stops its runs, which checkpoint.
            unsafe {
                cmd.pre_exec(|| {
                    libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                    Ok(())
                });
            }
            let child = cmd.spawn().map_err(io(&exe))?;
            println!(
                "[{}/{total}] {} {}",
                done + failed.len() + running.len() + 1,
                if st == RunState::Interrupted {
                    "resume"
                } else {
                    "start "
                },
                run.name
            );
            running.push(Running {
                index,
                child,
                started: Instant::now(),
            });
        }
        if running.is_empty() {
            break;
        }
        if stop.is_cancelled() && !stopping {
            stopping = true;
            println!(
                "sweep: stopping {} running runs (each writes a checkpoint)",
                running.len()
            );
            for r in &running {
                // SAFETY: kill(2) on a child this process spawned and has not reaped.
                unsafe {
                    libc::kill(r.child.id() as libc::pid_t, libc::SIGTERM);
                }
            }
        }
        let mut i = 0;
        while i < running.len() {
            let status = running[i]
                .child
                .try_wait()
                .map_err(io(Path::new("a run")))?;
            let Some(status) = status else {
                i += 1;
                continue;
            };
            let r = running.swap_remove(i);
            let run = &plan.runs[r.index];
            let dir = args.out.join(&run.name);
            let took = elapsed(r.started.elapsed());
            let last = last_row(&dir.join("metrics.csv"));
            if let Some((step, ret)) =
                last.filter(|(step, _)| status.success() && *step >= run.total_steps)
            {
                done += 1;
                println!(
                    "[{done}/{total}] done   {}: eval return {ret:.1} at {step} steps ({took})",
                    run.name
                );
            } else if stopping {
                println!("         stopped {} ({took})", run.name);
            } else {
                let log = args.out.join(format!("{}.log", run.name));
                println!(
                    "         FAILED {} ({status}, {took}): {} (log: {})",
                    run.name,
                    last_error(&log),
                    log.display()
                );
                failed.push(run.name.clone());
            }
        }
        if !running.is_empty() && last_report.elapsed() >= Duration::from_secs(60) {
            last_report = Instant::now();
            let now: Vec<String> = running
                .iter()
                .map(|r| {
                    let run = &plan.runs[r.index];
                    let at = last_row(&args.out.join(&run.name).join("metrics.csv"))
                        .map_or(0, |(s, _)| s);
                    format!("{} at {at}", run.name)
                })
                .collect();
            println!(
                "sweep: {done}/{total} done, {} failed, running: {}",
                failed.len(),
                now.join(", ")
            );
        }
        let _ = std::io::stdout().flush();
        // Look again in 200 ms, or as soon as a stop is asked for.
        let until = Instant::now() + Duration::from_millis(200);
        while (stopping || !stop.is_cancelled()) && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    if stopping {
        return Err(SweepError::Stopped { done, total });
    }
    if !failed.is_empty() {
        return Err(SweepError::Failed {
            failed: failed.len(),
            total,
            names: failed.join(", "),
        });
    }
    if left_for_later > 0 {
        println!(
            "sweep: {done}/{total} done; --max-runs: {left_for_later} left for a later command"
        );
        return Ok(());
    }
    println!("sweep: all {total} runs done");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(text: &str) -> Result<Sweep, SweepError> {
        let dir = std::env::temp_dir().join(format!("delayrl-grid-{}", std::process::id()));
        fs::create_dir_all(&dir).expect("dir");
        let path = dir.join(format!("g{}.toml", text.len()));
        fs::write(&path, text).expect("grid");
        Sweep::from_file(&path)
    }

    #[test]
    fn a_grid_expands_axes_cells_and_seeds_into_named_runs() {
        let s = grid(
            r#"
seeds = [0, 1]
[set]
"run.total_steps" = 500
[axes]
"env.id" = ["InvertedPendulum-v4", "Hopper-v4"]
[[cells]]
"agent.method" = "vanilla"
"env.delay.max" = 0
[[cells]]
"agent.method" = ["augmented-mlp", "delay-aware"]
"env.delay.kind" = ["fixed", "unfixed"]
"env.delay.max" = 4
"agent.actor_lr" = 0.001
"#,
        )
        .expect("grid");
        // 2 envs × (1 + 2 × 2) cell expansions × 2 seeds.
        assert_eq!(s.runs.len(), 20);
        let names: Vec<&str> = s.runs.iter().map(|r| r.name.as_str()).collect();
        // Seeds outermost (all ten runs of seed 0 first), axes innermost (each cell
        // expansion on both envs before the next).
        assert_eq!(names[0], "InvertedPendulum-v4-d0-vanilla-seed0");
        assert_eq!(names[1], "Hopper-v4-d0-vanilla-seed0");
        assert!(
            names[..10].iter().all(|n| n.ends_with("-seed0")),
            "{names:?}"
        );
        assert_eq!(names[10], "InvertedPendulum-v4-d0-vanilla-seed1");
        assert!(
            names.contains(&"Hopper-v4-unfixed4-delay-aware-actor_lr0.001-seed1"),
            "{names:?}"
        );
        let r = &s.runs[2];
        assert_eq!(
            r.overrides,
            [
                "run.total_steps=500",
                "env.id=\"InvertedPendulum-v4\"",
                "agent.actor_lr=0.001",
                "agent.method=\"augmented-mlp\"",
                "env.delay.kind=\"fixed\"",
                "env.delay.max=4",
                "run.seed=0"
            ]
        );
    }

    #[test]
    fn the_thread_count_is_not_part_of_a_run() {
        let o = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let held = o(&["run.total_steps=500", "run.torch_threads=1", "run.seed=0"]);
        assert!(same_run(&held, &o(&["run.total_steps=500", "run.seed=0"])));
        assert!(same_run(
            &held,
            &o(&["run.total_steps=500", "run.learner_threads=8", "run.seed=0"])
        ));
        assert!(!same_run(&held, &o(&["run.total_steps=600", "run.seed=0"])));
    }

    #[test]
    fn a_cell_may_name_its_own_seeds() {
        let text = r#"
seeds = [0, 1]
[[cells]]
"agent.method" = "vanilla"
"env.delay.max" = 0
[[cells]]
"agent.method" = "vanilla"
"env.delay.max" = 8
seeds = [0]
[[cells]]
"agent.method" = "augmented-mlp"
"env.delay.max" = 8
seeds = [2]
"#;
        let names = |s: &Sweep| s.runs.iter().map(|r| r.name.clone()).collect::<Vec<_>>();
        assert_eq!(
            names(&grid(text).expect("grid")),
            [
                "HalfCheetah-v4-d0-vanilla-seed0",
                "HalfCheetah-v4-fixed8-vanilla-seed0",
                "HalfCheetah-v4-d0-vanilla-seed1",
                "HalfCheetah-v4-fixed8-augmented-mlp-seed2",
            ],
            "seed by seed over every seed any cell runs"
        );
        assert_eq!(
            names(&grid(&format!("order = \"cell\"\n{text}")).expect("grid")),
            [
                "HalfCheetah-v4-d0-vanilla-seed0",
                "HalfCheetah-v4-d0-vanilla-seed1",
                "HalfCheetah-v4-fixed8-vanilla-seed0",
                "HalfCheetah-v4-fixed8-augmented-mlp-seed2",
            ]
        );
        for (cell, said) in [
            ("seeds = []", "cells[0].seeds"),
            ("seeds = [-1]", "cells[0].seeds"),
            ("seeds = 3", "cells[0].seeds"),
            ("\"run.seed\" = 3", "cells[0].run.seed"),
        ] {
            let e = grid(&format!(
                "[[cells]]\n\"agent.method\" = \"vanilla\"\n{cell}\n"
            ))
            .expect_err(cell);
            assert!(e.to_string().contains(said), "{cell}: {e}");
        }
    }

    #[test]
    fn a_grid_in_cell_order_runs_each_cell_on_every_seed_first() {
        let text = r#"
seeds = [0, 1]
[axes]
"env.id" = ["InvertedPendulum-v4", "Hopper-v4"]
[[cells]]
"agent.method" = "vanilla"
"env.delay.max" = 0
[[cells]]
"agent.method" = "augmented-mlp"
"env.delay.max" = 4
"#;
        let by_seed = grid(text).expect("grid");
        let by_cell = grid(&format!("order = \"cell\"\n{text}")).expect("grid");
        let names = |s: &Sweep| s.runs.iter().map(|r| r.name.clone()).collect::<Vec<_>>();
        assert_eq!(
            names(&by_cell),
            [
                "InvertedPendulum-v4-d0-vanilla-seed0",
                "Hopper-v4-d0-vanilla-seed0",
                "InvertedPendulum-v4-d0-vanilla-seed1",
                "Hopper-v4-d0-vanilla-seed1",
                "InvertedPendulum-v4-fixed4-augmented-mlp-seed0",
                "Hopper-v4-fixed4-augmented-mlp-seed0",
                "InvertedPendulum-v4-fixed4-augmented-mlp-seed1",
                "Hopper-v4-fixed4-augmented-mlp-seed1",
            ]
        );
        // The same runs, with the same configs, as in seed order: only the order differs
        // (so a sweep under way can change its order and resume).
        let mut a = by_seed.runs.clone();
        let mut b = by_cell.runs.clone();
        a.sort_by(|x, y| x.name.cmp(&y.name));
        b.sort_by(|x, y| x.name.cmp(&y.name));
        assert_eq!(a, b);
        assert_ne!(names(&by_seed), names(&by_cell));
        let e = grid(&format!("order = \"env\"\n{text}")).expect_err("no such order");
        assert!(
            e.to_string().contains("order: \"env\" is not an order"),
            "{e}"
        );
    }

    #[test]
    fn a_wrong_grid_is_named() {
        let e = grid("[axes]\n\"env.id\" = \"Hopper-v4\"\n").expect_err("not a list");
        assert!(
            e.to_string().contains("axes.env.id: an axis is a list"),
            "{e}"
        );
        let e = grid("[set]\n\"agent.methd\" = \"vanilla\"\n").expect_err("unknown key");
        assert!(
            e.to_string().contains("agent.methd") && e.to_string().contains("did you mean"),
            "{e}"
        );
        let e = grid("[[cells]]\n\"env.delay.max\" = -1\n").expect_err("bad value");
        assert!(e.to_string().contains("delay"), "{e}");
        let e = grid("seeds = []\n").expect_err("no seeds");
        assert!(e.to_string().contains("seeds"), "{e}");
        let e = grid("[set]\n\"run.seed\" = 3\n").expect_err("seed twice");
        assert!(e.to_string().contains("the seeds list sets it"), "{e}");
        let e = grid("typo = 1\n").expect_err("unknown field");
        assert!(e.to_string().contains("typo"), "{e}");
        let e =
            grid("[[cells]]\n\"agent.actor_lr\" = 0.001\n[[cells]]\n\"agent.actor_lr\" = 0.001\n")
                .expect_err("same name twice");
        assert!(e.to_string().contains("two runs would be named"), "{e}");
    }
}
