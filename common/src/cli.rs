//! The `delayrl-env` tool: list, roll out, benchmark and report the tasks.
//!
//! The interface is a contract other checks rely on (see the README):
//!
//! - `delayrl-env list` — one line per task: `id obs=N act=M`.
//! - `delayrl-env rollout --env ID [--seed N] [--init-state FILE] --actions FILE [--steps N]
//!   [WRAPPERS]` — JSON lines on stdout (see [`crate::rollout`]).
//! - `delayrl-env bench --env ID [--steps N] [--gymnasium] [--python PATH] [WRAPPERS]` —
//!   env steps/s of a bare mujoco-rs `mj_step` loop and of the task's `step`, side by
//!   side with their ratio; with wrapper options, of the whole delayed stack too; and
//!   optionally of Gymnasium's own step, all in the same run.
//!
//! `WRAPPERS`: `--delay fixed:T|unfixed:T`, `--action-delay K`, `--start
//! repeat-first|zeros`, `--obs-noise S`, `--noisy-action S`, `--sticky-action P`,
//! `--wrapper-seed N` (see [`crate::spec`]).
//! - `delayrl-env report [--episodes N] [--seed N]` — every task under a uniform
//!   random policy: mean return, episode length and env steps/s.
//! - `delayrl-env random-score [--env ID]... [--episodes N] [--seed N]` — the return of
//!   the uniform random policy per task, as CSV (`env,episodes,seed,return_mean,
//!   return_sem,return_std,length_mean`): every step's action drawn afresh from one
//!   seeded stream, episode k reset with seed + k. The `R_random` of a report's
//!   normalised score (`delayrl-learner report --random FILE`).
//!
//! Bad input ends in one `error: …` line on stderr and exit code 1 (usage errors:
//! clap's message and exit code 2); never a panic trace.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use clap::{Parser, Subcommand};
use rand::SeedableRng;
use rand_pcg::Pcg64;

use crate::delay::StartPolicy;
use crate::env::{self, Env, EnvError, mujoco};
use crate::rollout::{self, RolloutError, RolloutSpec};
use crate::spec::{DelaySpec, EnvSpec, SpecError};

/// The log filter when `RUST_LOG` is unset. MuJoCo's own messages start at `error`:
/// every load of Gymnasium's HalfCheetah/Ant/Humanoid XML warns that
/// `settotalmass` is deprecated, which no user can act on. `RUST_LOG=warn` shows
/// them (and MuJoCo's instability warnings) again.
pub const DEFAULT_LOG_FILTER: &str = "warn,mujoco=error";

/// The same at `info` for delayrl's own crates (the training binaries).
pub const DEFAULT_LOG_FILTER_INFO: &str =
    "warn,delayrl_learner=info,delayrl_actor=info,mujoco=error";

/// `delayrl-env`: the Gymnasium-parity MuJoCo tasks of delayrl.
#[derive(Debug, Parser)]
#[command(name = "delayrl-env", version, about)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Cmd,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Cmd {
    /// One line per task: id, observation and action dimension.
    List,
    /// Roll a task out with scripted actions, as JSON lines on stdout.
    Rollout {
        /// Task id, e.g. HalfCheetah-v4.
        #[arg(long)]
        env: String,
        /// Seed of the reset.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// JSON file {"qpos": [...], "qvel": [...]} replacing the reset noise.
        #[arg(long)]
        init_state: Option<PathBuf>,
        /// CSV file, one action per line.
        #[arg(long)]
        actions: PathBuf,
        /// Steps to take at most (the actions repeat); default: one per action.
        #[arg(long)]
        steps: Option<usize>,
        /// Delay and noise wrappers.
        #[command(flatten)]
        wrappers: WrapperArgs,
    },
    /// Env steps/s: bare mj_step loop vs the task's step (vs Gymnasium).
    Bench {
        /// Task id.
        #[arg(long)]
        env: String,
        /// Steps per measurement.
        #[arg(long, default_value_t = 20_000)]
        steps: usize,
        /// Measurement rounds; each reports its best round.
        #[arg(long, default_value_t = 3)]
        rounds: usize,
        /// Also measure Gymnasium's own step rate, in the same run.
        #[arg(long)]
        gymnasium: bool,
        /// Python with gymnasium installed (default: $DELAYRL_PYTHON, the project's .venv).
        #[arg(long)]
        python: Option<PathBuf>,
        /// Delay and noise wrappers: when any is set, the delayed stack is measured too.
        #[command(flatten)]
        wrappers: WrapperArgs,
    },
    /// Every task under a uniform random policy: returns and env steps/s.
    Report {
        /// Episodes per task.
        #[arg(long, default_value_t = 5)]
        episodes: usize,
        /// Base seed (episode k of a task resets with seed + k).
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// The uniform random policy's return per task, as CSV: the R_random of a
    /// report's normalised score.
    RandomScore {
        /// Task ids (default: every task).
        #[arg(long = "env")]
        envs: Vec<String>,
        /// Episodes per task.
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        /// Seed: episode k resets with seed + k; the actions come from one stream
        /// seeded with it.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

/// The delay and noise wrapper options, shared by `rollout` and `bench`.
#[derive(Debug, Clone, clap::Args)]
pub struct WrapperArgs {
    /// Observation delay: fixed:T or unfixed:T.
    #[arg(long, default_value = "fixed:0")]
    pub delay: String,
    /// Action delay in steps.
    #[arg(long, default_value_t = 0, allow_negative_numbers = true)]
    pub action_delay: i64,
    /// What the agent sees before the first packet: repeat-first or zeros.
    #[arg(long, default_value = "repeat-first")]
    pub start: String,
    /// σ of Gaussian observation noise.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub obs_noise: f64,
    /// σ of action noise, relative to the action half-range.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub noisy_action: f64,
    /// Probability of applying the previous action again.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub sticky_action: f64,
    /// Seed of the wrappers' random streams (delay walk, noise, stickiness).
    #[arg(long, default_value_t = 0)]
    pub wrapper_seed: u64,
}

impl WrapperArgs {
    /// Whether any wrapper is active.
    pub fn any(&self) -> bool {
        self.delay != "fixed:0"
            || self.action_delay != 0
            || self.obs_noise != 0.0
            || self.noisy_action != 0.0
            || self.sticky_action != 0.0
    }

    /// The validated spec of task `id` with these wrappers; errors name the flag.
    pub fn spec(&self, id: &str) -> Result<EnvSpec, CliError> {
        let flag = |e: SpecError| {
            let flag = match e.field.as_str() {
                "id" => "--env",
                "delay" | "delay.max" => "--delay",
                "action_delay" => "--action-delay",
                "obs_noise" => "--obs-noise",
                "noisy_action" => "--noisy-action",
                "sticky_action" => "--sticky-action",
                _ => "options",
            };
            CliError::Flag {
                flag,
                reason: e.reason,
            }
        };
        let delay: DelaySpec = self.delay.parse().map_err(flag)?;
        let start: StartPolicy = self.start.parse().map_err(|reason| CliError::Flag {
            flag: "--start",
            reason,
        })?;
        let action_delay = u32::try_from(self.action_delay).map_err(|_| CliError::Flag {
            flag: "--action-delay",
            reason: format!("must be ≥ 0, got {}", self.action_delay),
        })?;
        EnvSpec {
            id: id.to_owned(),
            delay,
            action_delay,
            obs_noise: self.obs_noise,
            noisy_action: self.noisy_action,
            sticky_action: self.sticky_action,
            start,
            default_action: None,
            external: None,
        }
        .validated()
        .map_err(flag)
    }
}

/// Errors of the tool.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    /// An environment error.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// A rollout input or output error.
    #[error(transparent)]
    Rollout(#[from] RolloutError),
    /// Writing to stdout failed.
    #[error("cannot write output: {0}")]
    Write(#[from] std::io::Error),
    /// The Gymnasium measurement failed.
    #[error("gymnasium benchmark failed: {0}")]
    Gymnasium(String),
    /// A command-line option has a bad value.
    #[error("{flag}: {reason}")]
    Flag {
        /// The option.
        flag: &'static str,
        /// What is wrong.
        reason: String,
    },
}

/// Runs the tool, writing results to `out`.
pub fn run(cli: Cli, out: &mut dyn Write) -> Result<(), CliError> {
    match cli.command {
        Cmd::List => {
            for task in env::TASKS {
                writeln!(out, "{task}")?;
            }
            Ok(())
        }
        Cmd::Rollout {
            env,
            seed,
            init_state,
            actions,
            steps,
            wrappers,
        } => {
            // The id first: an unknown task is the error to report, whatever else is wrong.
            env::task(&env)?;
            let mut task = wrappers.spec(&env)?.build(wrappers.wrapper_seed)?;
            let spec = RolloutSpec {
                seed,
                init_state: init_state
                    .as_deref()
                    .map(rollout::read_init_state)
                    .transpose()?,
                actions: rollout::read_actions(&actions)?,
                steps,
                actions_path: actions,
            };
            rollout::rollout(&mut task, &spec, |line| {
                serde_json::to_writer(&mut *out, line)?;
                out.write_all(b"\n")
            })?;
            out.flush()?;
            Ok(())
        }
        Cmd::Bench {
            env,
            steps,
            rounds,
            gymnasium,
            python,
            wrappers,
        } => {
            env::task(&env)?;
            let stack = if wrappers.any() {
                Some((wrappers.spec(&env)?, wrappers.wrapper_seed))
            } else {
                None
            };
            let opts = BenchOptions {
                steps,
                rounds: rounds.max(1),
                gymnasium,
                python,
                stack,
            };
            bench(&env, &opts, out)
        }
        Cmd::Report { episodes, seed } => report(episodes.max(1), seed, out),
        Cmd::RandomScore {
            envs,
            episodes,
            seed,
        } => random_score(&envs, episodes, seed, out),
    }
}

/// `random-score`: per task, `episodes` episodes of uniform random actions, each drawn
/// afresh (one stream for the whole command, seeded with `seed`), as CSV.
fn random_score(
    envs: &[String],
    episodes: usize,
    seed: u64,
    out: &mut dyn Write,
) -> Result<(), CliError> {
    if episodes < 2 {
        return Err(CliError::Flag {
            flag: "--episodes",
            reason: format!("{episodes}: give at least 2 (the S.E.M. needs two)"),
        });
    }
    let ids: Vec<&str> = if envs.is_empty() {
        env::TASKS.iter().map(|t| t.id).collect()
    } else {
        for id in envs {
            env::task(id)?;
        }
        envs.iter().map(String::as_str).collect()
    };
    writeln!(
        out,
        "env,episodes,seed,return_mean,return_sem,return_std,length_mean"
    )?;
    for id in ids {
        let mut env = env::make(id)?;
        let mut rng = Pcg64::seed_from_u64(seed);
        let mut returns = Vec::with_capacity(episodes);
        let mut steps = 0usize;
        for k in 0..episodes {
            env.reset(Some(seed + k as u64))?;
            let mut ret = 0.0;
            loop {
                let action = env.action_space().sample(&mut rng);
                let step = env.step(&action)?;
                ret += step.reward;
                steps += 1;
                if step.terminated || step.truncated {
                    break;
                }
            }
            returns.push(ret);
        }
        let n = returns.len() as f64;
        let mean = returns.iter().sum::<f64>() / n;
        let var = returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (n - 1.0);
        writeln!(
            out,
            "{id},{episodes},{seed},{mean:.3},{:.3},{:.3},{:.1}",
            (var / n).sqrt(),
            var.sqrt(),
            steps as f64 / n
        )?;
    }
    out.flush()?;
    Ok(())
}

/// A fixed table of uniform random actions, so every loop pays the same for them.
fn action_table(space: &env::BoxSpace, seed: u64) -> Vec<Vec<f64>> {
    let mut rng = Pcg64::seed_from_u64(seed);
    (0..1000).map(|_| space.sample(&mut rng)).collect()
}

/// The episode starts of a task run: before step `i`, the physics state reset to.
type Schedule = Vec<(usize, env::PhysicsState)>;

/// Runs the task once, untimed, to record where its episodes start and from which
/// state, so the bare loop can replay exactly the same physics.
fn episode_schedule(id: &str, actions: &[Vec<f64>], steps: usize) -> Result<Schedule, EnvError> {
    let mut env = env::make(id)?;
    env.reset(Some(0))?;
    let state = |env: &env::TimeLimit<Box<dyn Env>>| {
        env.physics_state()
            .expect("invariant: MuJoCo tasks expose their state")
    };
    let mut schedule = vec![(0, state(&env))];
    for i in 0..steps {
        let step = env.step(&actions[i % actions.len()])?;
        if step.terminated || step.truncated {
            env.reset(None)?;
            schedule.push((i + 1, state(&env)));
        }
    }
    Ok(schedule)
}

/// Steps/s of the bare loop: `ctrl = action`, `frame_skip` × `mj_step`, nothing
/// else, except that it resets to the same states at the same steps as the task
/// run did (`mj_resetData`, `qpos`/`qvel`, `mj_forward`), so both loops simulate the
/// very same trajectory and the ratio is the task wrapper's own cost.
fn bare_rate(
    task: &env::TaskInfo,
    actions: &[Vec<f64>],
    steps: usize,
    schedule: &Schedule,
) -> Result<f64, EnvError> {
    let model = mujoco::load_model(task.xml)?;
    let mut data = mujoco_rs::prelude::MjData::new(model);
    let mut resets = schedule.iter().peekable();
    let start = Instant::now();
    for i in 0..steps {
        if let Some((_, state)) = resets.next_if(|(at, _)| *at == i) {
            data.reset();
            data.qpos_mut().copy_from_slice(&state.qpos);
            data.qvel_mut().copy_from_slice(&state.qvel);
            data.forward();
        }
        data.ctrl_mut().copy_from_slice(&actions[i % actions.len()]);
        for _ in 0..task.frame_skip {
            data.step();
        }
    }
    Ok(steps as f64 / start.elapsed().as_secs_f64())
}

/// A one-line description of a spec's wrappers.
fn describe(spec: &EnvSpec) -> String {
    format!(
        "delay {}, action delay {}, obs noise {}, noisy action {}, sticky {}, start {}",
        spec.delay,
        spec.action_delay,
        spec.obs_noise,
        spec.noisy_action,
        spec.sticky_action,
        spec.start
    )
}

/// Steps/s of the task's `step` (with its time limit), resetting at episode ends.
fn task_rate(id: &str, actions: &[Vec<f64>], steps: usize) -> Result<f64, EnvError> {
    let mut env = env::make(id)?;
    env.reset(Some(0))?;
    let start = Instant::now();
    for i in 0..steps {
        let step = env.step(&actions[i % actions.len()])?;
        if step.terminated || step.truncated {
            env.reset(None)?;
        }
    }
    Ok(steps as f64 / start.elapsed().as_secs_f64())
}

/// The project's Python: `--python`, else `$DELAYRL_PYTHON`, else the one the
/// build saw, else `python3`.
pub fn python_path(explicit: Option<&Path>) -> PathBuf {
    explicit
        .map(Path::to_path_buf)
        .or_else(|| std::env::var_os("DELAYRL_PYTHON").map(PathBuf::from))
        .or_else(|| option_env!("DELAYRL_PYTHON").map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from("python3"))
}

/// The Gymnasium oracle script (`tests/gym_oracle.py`), embedded.
pub const GYM_ORACLE: &str = include_str!("../../tests/gym_oracle.py");

fn gymnasium_rate(python: &Path, id: &str, steps: usize) -> Result<f64, CliError> {
    let output = Command::new(python)
        .args(["-c", GYM_ORACLE, "bench", "--env", id, "--steps"])
        .arg(steps.to_string())
        .output()
        .map_err(|e| CliError::Gymnasium(format!("cannot run {}: {e}", python.display())))?;
    if !output.status.success() {
        let stderr = String::from_utf8_lossy(&output.stderr);
        let last = stderr.lines().last().unwrap_or("no message");
        return Err(CliError::Gymnasium(format!(
            "{} exited with {}: {last}",
            python.display(),
            output.status
        )));
    }
    let value: serde_json::Value = serde_json::from_slice(&output.stdout)
        .map_err(|e| CliError::Gymnasium(format!("unreadable output: {e}")))?;
    value["steps_per_s"]
        .as_f64()
        .ok_or_else(|| CliError::Gymnasium("output has no steps_per_s".into()))
}

/// Steps/s of the whole delayed stack of `spec`, resetting at episode ends.
fn stack_rate(
    spec: &EnvSpec,
    seed: u64,
    actions: &[Vec<f64>],
    steps: usize,
) -> Result<f64, EnvError> {
    let mut env = spec.build(seed)?;
    env.reset(Some(0))?;
    let start = Instant::now();
    for i in 0..steps {
        let step = env.step(&actions[i % actions.len()])?;
        if step.done() {
            env.reset(None)?;
        }
    }
    Ok(steps as f64 / start.elapsed().as_secs_f64())
}

/// What `bench` measures.
#[derive(Debug)]
struct BenchOptions {
    steps: usize,
    rounds: usize,
    gymnasium: bool,
    python: Option<PathBuf>,
    /// The delayed stack to measure as well, with its wrapper seed.
    stack: Option<(EnvSpec, u64)>,
}

fn bench(id: &str, opts: &BenchOptions, out: &mut dyn Write) -> Result<(), CliError> {
    let &BenchOptions { steps, rounds, .. } = opts;
    let task = env::task(id)?;
    let actions = action_table(env::make(id)?.action_space(), 1);
    let schedule = episode_schedule(id, &actions, steps)?;
    // Warm up caches and the CPU clock, then alternate the loops round by round so
    // drift on a noisy machine hits both alike; report each loop's best round.
    bare_rate(task, &actions, steps / 10 + 1, &schedule)?;
    task_rate(id, &actions, steps / 10 + 1)?;
    let (mut bare, mut stepped, mut stacked) = (0.0f64, 0.0f64, 0.0f64);
    for _ in 0..rounds {
        bare = bare.max(bare_rate(task, &actions, steps, &schedule)?);
        stepped = stepped.max(task_rate(id, &actions, steps)?);
        if let Some((spec, seed)) = &opts.stack {
            stacked = stacked.max(stack_rate(spec, *seed, &actions, steps)?);
        }
    }
    writeln!(
        out,
        "{id}: {steps} steps x {rounds} rounds (best), frame_skip {}, {} episode starts",
        task.frame_skip,
        schedule.len()
    )?;
    writeln!(out, "  bare mj_step loop     {bare:>10.0} steps/s")?;
    writeln!(
        out,
        "  delayrl task step     {stepped:>10.0} steps/s   {:.3}x bare",
        stepped / bare
    )?;
    if let Some((spec, _)) = &opts.stack {
        writeln!(
            out,
            "  delayed stack         {stacked:>10.0} steps/s   {:.3}x task step ({})",
            stacked / stepped,
            describe(spec)
        )?;
    }
    if opts.gymnasium {
        let python = python_path(opts.python.as_deref());
        let mut gym = 0.0f64;
        for _ in 0..rounds {
            gym = gym.max(gymnasium_rate(&python, id, steps)?);
        }
        writeln!(
            out,
            "  gymnasium (python)    {gym:>10.0} steps/s   task step is {:.2}x gymnasium",
            stepped / gym
        )?;
    }
    Ok(())
}

fn report(episodes: usize, seed: u64, out: &mut dyn Write) -> Result<(), CliError> {
    writeln!(
        out,
        "delayrl-env report: {episodes} episodes per task, uniform random actions, seed {seed}"
    )?;
    writeln!(
        out,
        "{:<20} {:>4} {:>4} {:>12} {:>10} {:>8} {:>12}",
        "task", "obs", "act", "return", "std", "length", "steps/s"
    )?;
    for task in env::TASKS {
        let mut env = env::make(task.id)?;
        let actions = action_table(env.action_space(), seed);
        let mut returns = Vec::with_capacity(episodes);
        let mut total_steps = 0usize;
        let start = Instant::now();
        for k in 0..episodes {
            env.reset(Some(seed + k as u64))?;
            let mut ret = 0.0;
            for i in 0.. {
                let step = env.step(&actions[(i + 37 * k) % actions.len()])?;
                ret += step.reward;
                total_steps += 1;
                if step.terminated || step.truncated {
                    break;
                }
            }
            returns.push(ret);
        }
        let rate = total_steps as f64 / start.elapsed().as_secs_f64();
        let n = returns.len() as f64;
        let mean = returns.iter().sum::<f64>() / n;
        let std = (returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
        writeln!(
            out,
            "{:<20} {:>4} {:>4} {:>12.2} {:>10.2} {:>8.1} {:>12.0}",
            task.id,
            task.obs_dim,
            task.action_dim,
            mean,
            std,
            total_steps as f64 / n,
            rate
        )?;
    }
    Ok(())
}
