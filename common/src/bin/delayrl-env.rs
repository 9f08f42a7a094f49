//! `delayrl-env`: list, roll out, benchmark and report delayrl's MuJoCo tasks.
//! The logic lives in [`delayrl_common::cli`]; this file parses, runs, reports.

use std::io::{self, BufWriter};
use std::process::ExitCode;

use clap::Parser;
use delayrl_common::cli::{self, Cli};

fn main() -> ExitCode {
    let args = Cli::parse();
    tracing_subscriber::fmt()
        .with_writer(io::stderr)
        // Colours on a terminal only: not in log files, `docker logs`, CI output.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(cli::DEFAULT_LOG_FILTER)),
        )
        .init();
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
