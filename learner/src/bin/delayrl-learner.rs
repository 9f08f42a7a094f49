//! `delayrl-learner`: train and evaluate. The logic lives in [`delayrl_learner::cli`].

use std::process::ExitCode;

use clap::Parser;
use delayrl_learner::cli::{self, Cli};

fn main() -> ExitCode {
    let args = Cli::parse();
    delayrl_common::process::init_tracing();
    match cli::run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
