//! What every delayrl process does at its start: log to stderr, stop on SIGINT /
//! SIGTERM, read the bearer token of a gRPC learner.

use std::path::Path;

use tokio_util::sync::CancellationToken;

/// Logs to stderr (in colour on a terminal only) with `RUST_LOG`'s filter, or
/// [`crate::cli::DEFAULT_LOG_FILTER_INFO`]; and, once [`log_to_file`] names one, also
/// into a file (plain text).
pub fn init_tracing() {
    init_tracing_with(crate::cli::DEFAULT_LOG_FILTER_INFO);
}

/// As [`init_tracing`], with this filter when `RUST_LOG` is not set.
pub fn init_tracing_with(default_filter: &str) {
    use tracing_subscriber::prelude::*;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default_filter));
    let stderr = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        // Colours on a terminal only: not in log files, `docker logs`, CI output.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()));
    let file = tracing_subscriber::fmt::layer()
        .with_writer(|| LogFile)
        .with_ansi(false);
    let installed = tracing_subscriber::registry()
        .with(stderr)
        .with(file)
        .with(filter)
        .try_init()
        .is_ok();
    LOGGING.store(installed, std::sync::atomic::Ordering::Release);
}

/// This process logs through [`init_tracing`] (tests and libraries embedding the
/// learner do not: [`log_to_file`] then does nothing).
static LOGGING: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// The file [`init_tracing`]'s second layer writes to, once named.
static LOG_FILE: std::sync::Mutex<Option<std::fs::File>> = std::sync::Mutex::new(None);

/// Also log into `path` from now on (appended: a resumed run's log goes on), e.g. the
/// run directory's `learner.log`. Does nothing unless [`init_tracing`] set up this
/// process's logging.
pub fn log_to_file(path: &Path) -> std::io::Result<()> {
    if !LOGGING.load(std::sync::atomic::Ordering::Acquire) {
        return Ok(());
    }
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)?;
    *LOG_FILE.lock().unwrap_or_else(|p| p.into_inner()) = Some(file);
    Ok(())
}

/// Writes to [`LOG_FILE`] if one is named (else nowhere).
struct LogFile;

impl std::io::Write for LogFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match LOG_FILE.lock().unwrap_or_else(|p| p.into_inner()).as_mut() {
            Some(f) => f.write_all(buf).map(|()| buf.len()),
            None => Ok(buf.len()),
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        match LOG_FILE.lock().unwrap_or_else(|p| p.into_inner()).as_mut() {
            Some(f) => f.flush(),
            None => Ok(()),
        }
    }
}

/// `share/REL` of the release bundle this binary runs from (`deploy/package.sh`: the
/// folder beside its `bin/`), if it is there.
pub fn bundled(rel: &str) -> Option<std::path::PathBuf> {
    let exe = std::env::current_exe().ok()?;
    let path = exe.parent()?.parent()?.join("share").join(rel);
    path.exists().then_some(path)
}

/// A token cancelled by SIGINT or SIGTERM; a second signal exits the process at once
/// with status 130. The handlers are in place when this returns (a signal that comes
/// right after is never met by the default action, which would exit with no
/// checkpoint).
pub fn shutdown_on_signals() -> CancellationToken {
    let token = CancellationToken::new();
    let t = token.clone();
    let (ready, installed) = std::sync::mpsc::channel::<bool>();
    let spawned = std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            let Ok(rt) = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
            else {
                let _ = ready.send(false);
                return;
            };
            rt.block_on(async {
                use tokio::signal::unix::{SignalKind, signal};
                let (Ok(mut term), Ok(mut int)) = (
                    signal(SignalKind::terminate()),
                    signal(SignalKind::interrupt()),
                ) else {
                    let _ = ready.send(false);
                    return;
                };
                let _ = ready.send(true);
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
    match spawned {
        Err(e) => tracing::warn!("no signal handling: {e}"),
        Ok(_) => {
            if !installed.recv().unwrap_or(false) {
                tracing::warn!("no signal handling: the handlers could not be installed");
            }
        }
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
