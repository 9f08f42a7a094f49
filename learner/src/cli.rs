//! The `delayrl-learner` command line: `train` and `eval`.

use std::io::IsTerminal;
use std::path::PathBuf;

use clap::{Parser, Subcommand};

use crate::config::{ConfigError, TrainConfig};
use crate::train::{self, TrainError, TrainOptions};

/// `delayrl-learner`: train and evaluate delay-robust agents.
#[derive(Debug, Parser)]
#[command(name = "delayrl-learner", version, about)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Cmd,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Cmd {
    /// Train in one process (actors and learner as components) into a run directory.
    Train {
        /// A TOML config file; every key is optional.
        #[arg(long)]
        config: Option<PathBuf>,
        /// The run directory (default: runs/<env>-<method>-<algo>-seed<N>).
        #[arg(long)]
        run_dir: Option<PathBuf>,
        /// Override a config key, e.g. --set env.delay.max=4 (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        /// Continue from the run directory's latest checkpoint.
        #[arg(long)]
        resume: bool,
        /// No progress bar even on a terminal.
        #[arg(long)]
        no_progress: bool,
    },
    /// Score a run's latest checkpoint with deterministic episodes.
    Eval {
        /// The run directory.
        #[arg(long)]
        run: PathBuf,
        /// Episodes (default: the run's eval_episodes).
        #[arg(long)]
        episodes: Option<u32>,
        /// Seed of the evaluation episodes.
        #[arg(long, default_value_t = 12345)]
        seed: u64,
    },
}

/// Errors of the tool.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    /// A configuration error.
    #[error("config: {0}")]
    Config(#[from] ConfigError),
    /// A training or evaluation error.
    #[error(transparent)]
    Train(#[from] TrainError),
    /// An environment error.
    #[error(transparent)]
    Env(#[from] delayrl_common::env::EnvError),
}

/// Runs the tool.
pub fn run(cli: Cli) -> Result<(), CliError> {
    match cli.command {
        Cmd::Train {
            config,
            run_dir,
            set,
            resume,
            no_progress,
        } => {
            let cfg = if resume && config.is_none() && set.is_empty() {
                // Resuming: the run's own resolved config.
                let dir = run_dir.clone().ok_or_else(|| ConfigError {
                    key: "--run-dir".into(),
                    reason: "--resume needs the run directory".into(),
                })?;
                TrainConfig::load(Some(&dir.join("config.toml")), &[])?
            } else {
                TrainConfig::load(config.as_deref(), &set)?
            };
            let run_dir = run_dir.unwrap_or_else(|| {
                PathBuf::from("runs").join(format!(
                    "{}-{}-{}-{}-seed{}",
                    cfg.env.id, cfg.env.delay.kind, cfg.env.delay.max, cfg.method, cfg.seed
                ))
            });
            tracing::info!("config:\n{}", cfg.to_toml());
            eprintln!("run directory: {}", run_dir.display());
            let opts = TrainOptions {
                progress: !no_progress && std::io::stderr().is_terminal(),
                resume,
            };
            let summary = train::train(&cfg, &run_dir, &opts)?;
            let last = summary.rows.last();
            println!(
                "trained {} {} on {} ({} delay {}): final evaluation return {:.1} ± {:.1}, {:.0} env steps/s ({:.0} after the warm-up)",
                cfg.method,
                cfg.algo,
                cfg.env.id,
                cfg.env.delay.kind,
                cfg.env.delay.max,
                last.map_or(f64::NAN, |r| r.eval_return),
                last.map_or(f64::NAN, |r| r.eval_return_std),
                summary.env_steps_per_s,
                summary.learning_steps_per_s
            );
            println!("run directory: {}", summary.run_dir.display());
            Ok(())
        }
        Cmd::Eval {
            run,
            episodes,
            seed,
        } => {
            let cfg = TrainConfig::load(Some(&run.join("config.toml")), &[])?;
            tch::set_num_threads(cfg.torch_threads);
            let mut agent = train::build_agent(&cfg)?;
            let state = train::load_checkpoint(&run, &mut agent)?;
            let n = episodes.unwrap_or(cfg.eval_episodes);
            let (mean, std) = train::evaluate(&mut agent, &cfg, n, seed)?;
            println!(
                "{}: checkpoint at {} env steps, {n} deterministic episodes: return {mean:.1} ± {std:.1}",
                run.display(),
                state.env_steps
            );
            Ok(())
        }
    }
}
