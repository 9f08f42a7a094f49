//! The local launcher behind `delayrl-learner train`: `serve` in this process (shared
//! memory, and gRPC too when asked) plus N actor processes (this executable's `actor`
//! subcommand), supervised: an actor that dies is restarted (after a short pause),
//! and every actor is stopped (SIGTERM, then SIGKILL after 5 s) when the run ends.
//! Children also get SIGTERM if the launcher itself dies (`PR_SET_PDEATHSIG`).
//! Their logs go to `<run-dir>/actors/actor-<id>.log`.

use std::net::SocketAddr;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use tokio_util::sync::CancellationToken;

use crate::config::TrainConfig;
use crate::serve::{self, Ready, ServeOptions};
use crate::train::{TrainError, TrainOptions, TrainSummary};

/// How the launcher runs.
#[derive(Debug, Clone)]
pub struct LaunchOptions {
    /// Actor processes (0: one per core).
    pub actors: usize,
    /// Also serve gRPC here.
    pub listen: Option<SocketAddr>,
    /// The bearer token gRPC calls must carry.
    pub token: Option<String>,
    /// Progress bar, resume.
    pub train: TrainOptions,
    /// Cancel to stop the run.
    pub stop: CancellationToken,
}

/// What the supervisor did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Supervision {
    /// Actor processes started, restarts included.
    pub started: u64,
    /// Restarts after an actor died.
    pub restarts: u64,
}

/// A run id for shared-memory names: the run directory's name and this process id.
pub fn run_id_for(run_dir: &Path) -> String {
    let name: String = run_dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.') {
                c
            } else {
                '_'
            }
        })
        .take(40)
        .collect();
    format!(
        "{}-{}",
        if name.is_empty() { "run" } else { &name },
        std::process::id()
    )
}

fn spawn_actor(exe: &Path, run_id: &str, id: u32, log_dir: &Path) -> std::io::Result<Child> {
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log_dir.join(format!("actor-{id}.log")))?;
    let mut cmd = Command::new(exe);
    cmd.args([
        "actor",
        "--learner",
        &format!("shm://{run_id}"),
        "--actor-id",
        &id.to_string(),
        "--give-up-after",
        "60",
    ])
    .stdin(Stdio::null())
    .stdout(log.try_clone()?)
    .stderr(log);
    // SAFETY: prctl is async-signal-safe; the closure allocates nothing.
    unsafe {
        cmd.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
    cmd.spawn()
}

fn terminate(children: &mut [(u32, Child)]) {
    for (_, c) in children.iter() {
        // SAFETY: kill with a child's pid; at worst the process is already gone.
        unsafe {
            libc::kill(c.id() as libc::pid_t, libc::SIGTERM);
        }
    }
    let deadline = Instant::now() + Duration::from_secs(5);
    for (_, c) in children.iter_mut() {
        while Instant::now() < deadline {
            if matches!(c.try_wait(), Ok(Some(_))) {
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        if !matches!(c.try_wait(), Ok(Some(_))) {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn supervise(
    exe: PathBuf,
    run_id: String,
    n: usize,
    log_dir: PathBuf,
    ready: mpsc::Receiver<Ready>,
    done: CancellationToken,
) -> Supervision {
    let mut sup = Supervision::default();
    if ready.recv().is_err() {
        return sup;
    }
    let mut children: Vec<(u32, Child)> = Vec::new();
    for id in 1..=n as u32 {
        match spawn_actor(&exe, &run_id, id, &log_dir) {
            Ok(c) => {
                sup.started += 1;
                children.push((id, c));
            }
            Err(e) => tracing::error!("cannot start actor {id}: {e}"),
        }
    }
    tracing::info!(actors = children.len(), "actors started");
    while !done.is_cancelled() {
        std::thread::sleep(Duration::from_millis(200));
        for (id, child) in children.iter_mut() {
            if let Ok(Some(status)) = child.try_wait() {
                if done.is_cancelled() || status.success() {
                    // Exit 0: the learner said the run is over.
                    continue;
                }
                tracing::warn!("actor {id} exited ({status}); restarting it");
                std::thread::sleep(Duration::from_millis(500));
                match spawn_actor(&exe, &run_id, *id, &log_dir) {
                    Ok(c) => {
                        *child = c;
                        sup.started += 1;
                        sup.restarts += 1;
                    }
                    Err(e) => tracing::error!("cannot restart actor {id}: {e}"),
                }
            }
        }
    }
    terminate(&mut children);
    sup
}

/// Actor processes `train` launches for `cfg` (`distributed.actors`, 0: one per core).
pub fn actor_count(cfg: &TrainConfig) -> usize {
    match cfg.distributed.actors {
        0 => serve::num_cores(),
        n => n as usize,
    }
}

/// Runs `serve` with N supervised actor processes over shared memory.
pub fn launch(
    cfg: &TrainConfig,
    run_dir: &Path,
    opts: LaunchOptions,
) -> Result<(TrainSummary, Supervision), TrainError> {
    let n = if opts.actors == 0 {
        serve::num_cores()
    } else {
        opts.actors
    };
    let exe = std::env::current_exe().map_err(|source| TrainError::Io {
        path: PathBuf::from("/proc/self/exe"),
        source,
    })?;
    let log_dir = run_dir.join("actors");
    std::fs::create_dir_all(&log_dir).map_err(|source| TrainError::Io {
        path: log_dir.clone(),
        source,
    })?;
    let run_id = run_id_for(run_dir);
    let (ready_tx, ready_rx) = mpsc::channel();
    let done = CancellationToken::new();
    let supervisor = {
        let (run_id, done) = (run_id.clone(), done.clone());
        std::thread::spawn(move || supervise(exe, run_id, n, log_dir, ready_rx, done))
    };
    tracing::info!(actors = n, %run_id, "launching");
    let result = serve::serve(
        cfg,
        run_dir,
        ServeOptions {
            listen: opts.listen,
            shm: true,
            run_id,
            train: opts.train,
            stop: opts.stop,
            on_ready: Some(Box::new(move |r: &Ready| {
                let _ = ready_tx.send(r.clone());
            })),
            dump: false,
            token: opts.token,
            metrics: None,
            local_actors: n,
        },
    );
    done.cancel();
    let sup = supervisor.join().unwrap_or_default();
    result.map(|s| (s, sup))
}
