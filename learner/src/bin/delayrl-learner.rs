//! `delayrl-learner`: train and evaluate. The logic lives in [`delayrl_learner::cli`].

use std::io;
use std::process::ExitCode;

use clap::Parser;
use delayrl_learner::cli::{self, Cli};

fn main() -> ExitCode {
    let args = Cli::parse();
    tracing_subscriber::fmt()
        .with_writer(io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
                tracing_subscriber::EnvFilter::new(delayrl_common::cli::DEFAULT_LOG_FILTER_INFO)
            }),
        )
        .init();
    match cli::run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
