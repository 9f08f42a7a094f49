//! What every delayrl process does at its start: log to stderr, stop on SIGINT /
//! SIGTERM, read the bearer token of a gRPC learner.

use std::path::Path;

use tokio_util::sync::CancellationToken;

/// Logs to stderr (in colour on a terminal only) with `RUST_LOG`'s filter, or
/// [`crate::cli::DEFAULT_LOG_FILTER_INFO`].
pub fn init_tracing() {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        // Colours on a terminal only: not in log files, `docker logs`, CI output.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
                tracing_subscriber::EnvFilter::new(crate::cli::DEFAULT_LOG_FILTER_INFO)
            }),
        )
        .init();
}

/// A token cancelled by SIGINT or SIGTERM; a second signal exits the process at once
/// with status 130.
pub fn shutdown_on_signals() -> CancellationToken {
    let token = CancellationToken::new();
    let t = token.clone();
    let spawned = std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            let Ok(rt) = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
            else {
                return;
            };
            rt.block_on(async {
                use tokio::signal::unix::{SignalKind, signal};
                let (Ok(mut term), Ok(mut int)) = (
                    signal(SignalKind::terminate()),
                    signal(SignalKind::interrupt()),
                ) else {
                    return;
                };
                tokio::select! {
                    _ = term.recv() => {},
                    _ = int.recv() => {},
                }
                tracing::info!("stopping (signal; a second one exits at once)");
                t.cancel();
                // A second signal while stopping: out now, as shells expect of Ctrl-C.
                tokio::select! {
                    _ = term.recv() => {},
                    _ = int.recv() => {},
                }
                eprintln!("error: interrupted again while stopping: exiting now");
                std::process::exit(130);
            });
        });
    if let Err(e) = spawned {
        tracing::warn!("no signal handling: {e}");
    }
    token
}

/// A bearer token that cannot be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("--token-file: {0}")]
pub struct TokenError(pub String);

/// The bearer token from `file` (`--token-file`), else `$DELAYRL_TOKEN`, else none;
/// surrounding whitespace is not part of it, and an empty token is an error.
pub fn read_token(file: Option<&Path>) -> Result<Option<String>, TokenError> {
    let token = match file {
        Some(f) => Some(
            std::fs::read_to_string(f).map_err(|e| TokenError(format!("{}: {e}", f.display())))?,
        ),
        None => std::env::var("DELAYRL_TOKEN").ok(),
    };
    match token.map(|t| t.trim().to_owned()) {
        Some(t) if t.is_empty() => Err(TokenError("the token is empty".into())),
        t => Ok(t),
    }
}
