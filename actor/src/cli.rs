//! The `delayrl-actor` tool (also `delayrl-learner actor`): an actor process against
//! a learner, with a JSON report on stdout when it ends.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use delayrl_common::process::{TokenError, read_token, shutdown_on_signals};
use delayrl_common::transport::{LearnerAddr, TransportError};

use crate::run::{ActorError, ActorOptions};

/// The actor process's arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct ActorArgs {
    /// The learner: grpc://HOST:PORT or shm://RUN_ID.
    #[arg(long)]
    pub learner: String,
    /// This actor's id, unique within the run (default: the process id).
    #[arg(long)]
    pub actor_id: Option<u32>,
    /// Envs in this actor (default: the run's num_envs).
    #[arg(long)]
    pub envs: Option<usize>,
    /// Records per batch (default: the run's actor_batch).
    #[arg(long)]
    pub batch: Option<usize>,
    /// Seed (default: the run's seed and the actor id).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Stop after this many env steps.
    #[arg(long)]
    pub max_steps: Option<u64>,
    /// Give up when no learner answers for this many seconds (default: never).
    #[arg(long)]
    pub give_up_after: Option<u64>,
    /// A file holding the learner's bearer token (gRPC; default: $DELAYRL_TOKEN).
    #[arg(long)]
    pub token_file: Option<PathBuf>,
}

/// Why an actor process failed.
#[derive(Debug, thiserror::Error)]
pub enum ActorCliError {
    /// `--learner` is not an address.
    #[error("--learner: {0}")]
    Address(TransportError),
    /// The token cannot be read.
    #[error(transparent)]
    Token(#[from] TokenError),
    /// The actor stopped short.
    #[error("actor: {0}")]
    Actor(#[from] ActorError),
}

/// Runs an actor process until its learner's run ends or SIGINT/SIGTERM, then prints
/// its report as one JSON line.
pub fn run_actor(args: ActorArgs) -> Result<(), ActorCliError> {
    let learner: LearnerAddr = args.learner.parse().map_err(ActorCliError::Address)?;
    tch::set_num_threads(1);
    let opts = ActorOptions {
        learner,
        actor_id: args.actor_id.unwrap_or_else(std::process::id),
        num_envs: args.envs,
        batch: args.batch,
        seed: args.seed,
        max_steps: args.max_steps,
        give_up_after: args.give_up_after.map(Duration::from_secs),
        token: read_token(args.token_file.as_deref())?,
        stop: shutdown_on_signals(),
    };
    let started = Instant::now();
    let report = crate::run::run(&opts)?;
    println!(
        "{}",
        serde_json::json!({
            "actor_id": opts.actor_id,
            "env_steps": report.env_steps,
            "episodes": report.episodes,
            "batches": report.batches,
            "records": report.records,
            "swaps": report.swaps,
            "versions": report.versions,
            "connections": report.connections,
            "lost_records": report.lost_records,
            "run_finished": report.run_finished,
            "seconds": started.elapsed().as_secs_f64(),
            "stepping_seconds": report.stepping_seconds,
            "env_steps_per_s": report.env_steps as f64 / report.stepping_seconds.max(1e-9),
        })
    );
    Ok(())
}
