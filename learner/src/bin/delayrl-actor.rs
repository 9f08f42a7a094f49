//! `delayrl-actor`: an actor process. Connects to a learner (`--learner
//! grpc://HOST:PORT` or `shm://RUN_ID`), takes the env spec and weights from its
//! policy snapshots, and streams records until the run ends or SIGINT/SIGTERM.
//! The logic lives in [`delayrl_actor::run`] and [`delayrl_learner::cli::run_actor`].

use std::process::ExitCode;

use clap::Parser;
use delayrl_learner::cli::{self, ActorArgs};

/// `delayrl-actor`: step delayed envs for a learner.
#[derive(Debug, Parser)]
#[command(name = "delayrl-actor", version, about)]
struct Cli {
    #[command(flatten)]
    args: ActorArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    cli::init_tracing();
    match cli::run_actor(cli.args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
