//! `delayrl-actor`: an actor process. Connects to a learner (`--learner
//! grpc://HOST:PORT` or `shm://RUN_ID`), takes the env spec and the policy from its
//! snapshots, and streams records until the run ends or SIGINT/SIGTERM. The logic
//! lives in [`delayrl_actor::run`] and [`delayrl_actor::cli`].

use std::process::ExitCode;

use clap::Parser;
use delayrl_actor::cli::{ActorArgs, run_actor};

/// `delayrl-actor`: step delayed envs for a learner.
#[derive(Debug, Parser)]
#[command(name = "delayrl-actor", version, about)]
struct Cli {
    #[command(flatten)]
    args: ActorArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    delayrl_common::process::init_tracing();
    match run_actor(cli.args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
