//! The local launcher behind `delayrl-learner train`: `serve` in this process (shared
//! memory, and gRPC too when asked) plus N actor processes (this executable's `actor`
//! subcommand), supervised: an actor that dies is restarted after a jittered,
//! doubling wait ([`RestartPolicy`]); one that keeps dying fails the run with its last
//! error ([`ActorFailure`]). Every actor runs in its own process group, which is
//! stopped (SIGTERM, then SIGKILL after 5 s) when the run ends; children also get
//! SIGTERM if the launcher itself dies (`PR_SET_PDEATHSIG`). Their logs go to
//! `<run-dir>/actors/actor-<id>.log`.

use std::net::SocketAddr;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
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
    /// Serve Prometheus text (`GET /metrics`, `GET /healthz`) here.
    pub metrics: Option<SocketAddr>,
    /// The bearer token gRPC calls must carry.
    pub token: Option<String>,
    /// Serve that gRPC over TLS.
    pub tls: Option<delayrl_common::transport::ServerTls>,
    /// Progress bar, resume.
    pub train: TrainOptions,
    /// Cancel to stop the run.
    pub stop: CancellationToken,
    /// The actor executable, run as `EXE actor --learner … --actor-id …` (default:
    /// this executable).
    pub actor_exe: Option<PathBuf>,
    /// How dying actors are restarted.
    pub restart: RestartPolicy,
}

/// How the supervisor restarts a dying actor: after `first`, doubling up to `max`
/// (each wait ±25 % jitter, so actors that died together do not restart together);
/// after `budget` deaths in a row (an actor that ran for `healthy` counts as alive
/// again) the run fails with that actor's last error.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RestartPolicy {
    /// The first wait.
    pub first: Duration,
    /// The longest wait.
    pub max: Duration,
    /// Deaths in a row an actor may have.
    pub budget: u32,
    /// A run this long resets an actor's count.
    pub healthy: Duration,
}

impl Default for RestartPolicy {
    fn default() -> Self {
        Self {
            first: Duration::from_millis(500),
            max: Duration::from_secs(30),
            budget: 5,
            healthy: Duration::from_secs(60),
        }
    }
}

impl RestartPolicy {
    /// The wait before restart number `n` (1-based) of a row, jittered by `u` ∈ [0, 1).
    pub fn wait(&self, n: u32, u: f64) -> Duration {
        let base = self.first.saturating_mul(1 << n.saturating_sub(1).min(20));
        base.min(self.max).mul_f64(0.75 + 0.5 * u)
    }
}

/// An actor process that kept dying.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("actor {id} died {deaths} times in a row (last: {status}); its last words: {last_error}")]
pub struct ActorFailure {
    /// The actor.
    pub id: u32,
    /// Deaths in a row.
    pub deaths: u32,
    /// How it last ended.
    pub status: String,
    /// The last `error:` line of its log (or its last line).
    pub last_error: String,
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
    .stderr(log)
    // Its own process group: stopping it stops whatever it started too.
    .process_group(0);
    // SAFETY: prctl is async-signal-safe; the closure allocates nothing.
    unsafe {
        cmd.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
    cmd.spawn()
}

/// Sends `signal` to the process group of `child` (its pid: see `process_group(0)`).
fn signal_group(child: &Child, signal: libc::c_int) {
    // SAFETY: kill with a negative pid signals that process group; at worst it is gone.
    unsafe {
        libc::kill(-(child.id() as libc::pid_t), signal);
    }
}

fn terminate(slots: &mut [Slot]) {
    for c in slots.iter().filter_map(|s| s.child.as_ref()) {
        signal_group(c, libc::SIGTERM);
    }
    let deadline = Instant::now() + Duration::from_secs(5);
    for c in slots.iter_mut().filter_map(|s| s.child.as_mut()) {
        while Instant::now() < deadline {
            if matches!(c.try_wait(), Ok(Some(_))) {
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        if !matches!(c.try_wait(), Ok(Some(_))) {
            signal_group(c, libc::SIGKILL);
            let _ = c.wait();
        }
    }
}

/// The last `error:` line of an actor's log, else its last line.
fn last_words(log: &Path) -> String {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    let line = lines
        .iter()
        .rev()
        .find(|l| l.starts_with("error:"))
        .or(lines.last())
        .map_or("(nothing in its log)", |l| l);
    line.chars().take(300).collect()
}

/// One actor's process and restart state.
#[derive(Debug)]
struct Slot {
    id: u32,
    child: Option<Child>,
    /// Times it was started (all but the first are restarts).
    starts: u64,
    started_at: Instant,
    deaths: u32,
    restart_at: Option<Instant>,
}

/// Where the supervisor's actors come from and go.
struct Actors {
    exe: PathBuf,
    run_id: String,
    log_dir: PathBuf,
    policy: RestartPolicy,
}

fn supervise(
    actors: Actors,
    n: usize,
    ready: mpsc::Receiver<Ready>,
    done: CancellationToken,
    fail: CancellationToken,
) -> Result<Supervision, ActorFailure> {
    let mut sup = Supervision::default();
    if ready.recv().is_err() {
        return Ok(sup);
    }
    // The launcher's tests make the supervisor fail from inside this way.
    #[cfg(test)]
    if actors.exe.file_name() == Some(std::ffi::OsStr::new("panic-in-supervisor")) {
        panic!("a panic injected by a test");
    }
    // Jitter only: no run depends on it, so the clock seeds it.
    let mut rng = Pcg64::seed_from_u64(
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64),
    );
    let now = Instant::now();
    let mut slots: Vec<Slot> = (1..=n as u32)
        .map(|id| Slot {
            id,
            child: None,
            starts: 0,
            started_at: now,
            deaths: 0,
            restart_at: Some(now),
        })
        .collect();
    let mut failure = None;
    while !done.is_cancelled() && failure.is_none() {
        for slot in &mut slots {
            if let Some(child) = &mut slot.child
                && let Ok(Some(status)) = child.try_wait()
            {
                slot.child = None;
                if done.is_cancelled() || status.success() {
                    // Exit 0: the learner said the run is over.
                    continue;
                }
                if slot.started_at.elapsed() >= actors.policy.healthy {
                    slot.deaths = 0;
                }
                slot.deaths += 1;
                if slot.deaths > actors.policy.budget {
                    let log = actors.log_dir.join(format!("actor-{}.log", slot.id));
                    failure = Some(ActorFailure {
                        id: slot.id,
                        deaths: slot.deaths,
                        status: status.to_string(),
                        last_error: last_words(&log),
                    });
                    fail.cancel();
                    break;
                }
                let wait = actors.policy.wait(slot.deaths, rng.random());
                tracing::warn!(
                    "actor {} exited ({status}); restarting it in {wait:.1?}",
                    slot.id
                );
                slot.restart_at = Some(Instant::now() + wait);
            }
            if slot.child.is_none() && slot.restart_at.is_some_and(|t| Instant::now() >= t) {
                slot.restart_at = None;
                match spawn_actor(&actors.exe, &actors.run_id, slot.id, &actors.log_dir) {
                    Ok(c) => {
                        slot.child = Some(c);
                        slot.started_at = Instant::now();
                        sup.restarts += u64::from(slot.starts > 0);
                        sup.started += 1;
                        slot.starts += 1;
                    }
                    Err(e) => {
                        tracing::error!("cannot start actor {}: {e}", slot.id);
                        slot.deaths += 1;
                        slot.restart_at =
                            Some(Instant::now() + actors.policy.wait(slot.deaths, rng.random()));
                    }
                }
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    terminate(&mut slots);
    match failure {
        Some(f) => Err(f),
        None => Ok(sup),
    }
}

/// Actor processes `train` launches for `cfg` (`distributed.actors`, 0: one per core).
pub fn actor_count(cfg: &TrainConfig) -> usize {
    match cfg.distributed.actors {
        0 => crate::hardware::available_cores(),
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
        crate::hardware::available_cores()
    } else {
        opts.actors
    };
    let exe = match opts.actor_exe {
        Some(exe) => exe,
        None => std::env::current_exe().map_err(|source| TrainError::Io {
            path: PathBuf::from("/proc/self/exe"),
            source,
        })?,
    };
    let log_dir = run_dir.join("actors");
    std::fs::create_dir_all(&log_dir).map_err(|source| TrainError::Io {
        path: log_dir.clone(),
        source,
    })?;
    let run_id = run_id_for(run_dir);
    let (ready_tx, ready_rx) = mpsc::channel();
    let done = CancellationToken::new();
    // Stopped by the caller, or by the supervisor when an actor keeps dying.
    let stop = opts.stop.child_token();
    let supervisor = {
        let actors = Actors {
            exe,
            run_id: run_id.clone(),
            log_dir,
            policy: opts.restart,
        };
        let (done, fail) = (done.clone(), stop.clone());
        std::thread::spawn(move || {
            let out = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                supervise(actors, n, ready_rx, done, fail.clone())
            }));
            if out.is_err() {
                // Nobody restarts the actors any more: stop the run (with a checkpoint).
                tracing::error!("the actor supervisor failed; stopping the run");
                fail.cancel();
            }
            out
        })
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
            stop,
            on_ready: Some(Box::new(move |r: &Ready| {
                if let Some(addr) = r.metrics {
                    eprintln!("metrics on http://{addr}/metrics");
                }
                let _ = ready_tx.send(r.clone());
            })),
            dump: false,
            token: opts.token,
            tls: opts.tls,
            metrics: opts.metrics,
            health_listen: None,
            keep_serving: false,
            local_actors: n,
        },
    );
    done.cancel();
    // A panicked supervisor is an error, not an empty report.
    let sup = supervisor
        .join()
        .map_err(|_| TrainError::Supervisor)?
        .map_err(|_| TrainError::Supervisor)??;
    result.map(|s| (s, sup))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    #[test]
    fn restart_waits_double_up_to_the_cap_with_jitter() {
        let p = RestartPolicy {
            first: Duration::from_millis(100),
            max: Duration::from_millis(500),
            budget: 3,
            healthy: Duration::from_secs(1),
        };
        assert_eq!(p.wait(1, 0.5), Duration::from_millis(100));
        assert_eq!(p.wait(2, 0.5), Duration::from_millis(200));
        assert_eq!(p.wait(3, 0.5), Duration::from_millis(400));
        assert_eq!(p.wait(9, 0.5), Duration::from_millis(500));
        assert_eq!(p.wait(u32::MAX, 0.5), Duration::from_millis(500));
        assert_eq!(p.wait(1, 0.0), Duration::from_millis(75));
        assert!(p.wait(1, 0.999) < Duration::from_millis(125));
    }

    /// A run of one actor (`exe`, restarted as `restart` says) launched on a thread;
    /// what `launch` returns arrives on the receiver.
    fn launch_one(
        run_dir: PathBuf,
        exe: PathBuf,
        restart: RestartPolicy,
    ) -> mpsc::Receiver<Result<(TrainSummary, Supervision), TrainError>> {
        let cfg = TrainConfig::from_toml(
            "[agent]\nhidden = [8, 8]\n[env]\nid = \"InvertedPendulum-v4\"\n[run]\ntotal_steps = 2000\n",
        )
        .expect("config");
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            let out = launch(
                &cfg,
                &run_dir,
                LaunchOptions {
                    actors: 1,
                    listen: None,
                    metrics: None,
                    token: None,
                    tls: None,
                    train: TrainOptions::default(),
                    stop: CancellationToken::new(),
                    actor_exe: Some(exe),
                    restart,
                },
            );
            let _ = tx.send(out);
        });
        rx
    }

    #[test]
    fn an_actor_that_keeps_dying_fails_the_run_with_its_last_error() {
        let dir = std::env::temp_dir().join(format!("delayrl-launch-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        let exe = dir.join("broken-actor");
        std::fs::write(
            &exe,
            "#!/bin/sh\necho \"error: this actor cannot start (test)\" >&2\nexit 3\n",
        )
        .expect("script");
        std::fs::set_permissions(&exe, std::fs::Permissions::from_mode(0o755)).expect("chmod");
        let started = Instant::now();
        let rx = launch_one(
            dir.join("run"),
            exe,
            RestartPolicy {
                first: Duration::from_millis(20),
                max: Duration::from_millis(100),
                budget: 3,
                healthy: Duration::from_secs(60),
            },
        );
        let out = rx
            .recv_timeout(Duration::from_secs(60))
            .expect("the run ends instead of restarting the actor forever");
        match out {
            Err(TrainError::ActorsFailed(f)) => {
                assert_eq!((f.id, f.deaths), (1, 4), "{f}");
                assert!(f.last_error.contains("cannot start (test)"), "{f}");
                assert!(f.status.contains('3'), "{f}");
            }
            other => panic!("expected the actor's failure, got {other:?}"),
        }
        let log = std::fs::read_to_string(dir.join("run/actors/actor-1.log")).expect("log");
        assert_eq!(
            log.lines().count(),
            4,
            "one start and three restarts: {log}"
        );
        assert!(started.elapsed() < Duration::from_secs(30));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_failing_supervisor_stops_the_run_with_an_error() {
        let dir = std::env::temp_dir().join(format!("delayrl-launch-sup-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        // Its own run dir name: the run id (and its shared memory) comes from it. The
        // executable's name is the one the supervisor panics at (test builds only).
        let rx = launch_one(
            dir.join("supervised"),
            PathBuf::from("/nonexistent/panic-in-supervisor"),
            RestartPolicy::default(),
        );
        // Before: the run waited for actors nobody would start, forever.
        let out = rx
            .recv_timeout(Duration::from_secs(60))
            .expect("the run stops once its supervisor is gone");
        assert!(
            matches!(out, Err(TrainError::Supervisor)),
            "expected the supervisor's error, got {out:?}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
