//! `delayrl-env`: list, roll out, benchmark and report delayrl's MuJoCo tasks.
//! The logic lives in [`delayrl_common::cli`]; this file parses, runs, reports.

use std::io::{self, BufWriter};
use std::process::ExitCode;

use clap::Parser;
use delayrl_common::cli::{self, Cli};

fn main() -> ExitCode {
    let args = Cli::parse();
    delayrl_common::process::init_tracing_with(cli::DEFAULT_LOG_FILTER);
    let stdout = io::stdout();
    let mut out = BufWriter::new(stdout.lock());
    match cli::run(args, &mut out) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            drop(out);
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
