//! The `delayrl-actor` tool (also `delayrl-learner actor`): an actor process against
//! a learner, with a JSON report on stdout when it ends.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use delayrl_common::process::{TokenError, read_token, shutdown_on_signals};
use delayrl_common::transport::tls::TlsFileError;
use delayrl_common::transport::{ClientAuth, ClientTls, LearnerAddr, TransportError};

use crate::run::{ActorError, ActorOptions};

/// The actor process's arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct ActorArgs {
    /// The learner: grpc://HOST:PORT, grpcs://HOST:PORT (TLS) or shm://RUN_ID.
    #[arg(long)]
    pub learner: String,
    /// This actor's id, unique within the run (default: a hash of the host name and the
    /// process id, so actors in containers, all of them process 1, differ).
    #[arg(long)]
    pub actor_id: Option<u32>,
    /// Envs in this actor (default: the run's num_envs).
    #[arg(long)]
    pub envs: Option<usize>,
    /// Records per batch (default: the run's actor_batch).
    #[arg(long)]
    pub batch: Option<usize>,
    /// Seed (default: the run's seed and the actor id).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Stop after this many env steps.
    #[arg(long)]
    pub max_steps: Option<u64>,
    /// Give up when no learner answers for this many seconds (default: never).
    #[arg(long)]
    pub give_up_after: Option<u64>,
    /// Once the learner says the run is over: `exit` (default), or print the report and
    /// `wait` for SIGINT/SIGTERM (for Deployments, which would restart an actor that
    /// exits).
    #[arg(long, value_enum, default_value_t = AfterFinish::Exit)]
    pub after_finish: AfterFinish,
    /// Token and TLS.
    #[command(flatten)]
    pub security: ClientSecurityArgs,
}

/// What an actor process does once its run is over.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum AfterFinish {
    /// Exit (status 0).
    Exit,
    /// Stay, idle, until SIGINT/SIGTERM; then exit (status 0).
    Wait,
}

/// How a client of a learner (an actor, `delayrl-learner client`) proves who it is and
/// checks the learner: the bearer token and the TLS material.
#[derive(Debug, Clone, clap::Args)]
pub struct ClientSecurityArgs {
    /// A file holding the learner's bearer token (gRPC; default: $DELAYRL_TOKEN). Sent
    /// only over TLS (grpcs://) or to a loopback address.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// grpcs://: the CA (PEM) that signed the learner's certificate (default: the
    /// system's roots).
    #[arg(long)]
    pub tls_ca: Option<PathBuf>,
    /// grpcs:// to a learner that asks for client certificates (mutual TLS): this
    /// client's certificate (PEM), with --tls-key.
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// The private key (PEM) of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
}

impl ClientSecurityArgs {
    /// The token and TLS to reach `learner` with (TLS files only for `grpcs://`).
    pub fn resolve(&self, learner: &LearnerAddr) -> Result<ClientAuth, ActorCliError> {
        let tls_given = self.tls_ca.is_some() || self.tls_cert.is_some();
        if tls_given && !matches!(learner, LearnerAddr::Grpcs(_)) {
            return Err(ActorCliError::TlsWithoutGrpcs(learner.to_string()));
        }
        Ok(ClientAuth {
            token: read_token(self.token_file.as_deref())?,
            tls: ClientTls::from_files(
                self.tls_ca.as_deref(),
                self.tls_cert.as_deref(),
                self.tls_key.as_deref(),
            )?,
        })
    }
}

/// Why an actor process failed.
#[derive(Debug, thiserror::Error)]
pub enum ActorCliError {
    /// `--learner` is not an address.
    #[error("--learner: {0}")]
    Address(TransportError),
    /// The token cannot be read.
    #[error(transparent)]
    Token(#[from] TokenError),
    /// A TLS file cannot be used.
    #[error("TLS: {0}")]
    Tls(#[from] TlsFileError),
    /// TLS files given for a learner that is not `grpcs://`.
    #[error("--tls-ca/--tls-cert/--tls-key apply to grpcs:// learners only, not {0}")]
    TlsWithoutGrpcs(String),
    /// The actor stopped short.
    #[error("actor: {0}")]
    Actor(#[from] ActorError),
}

/// An id unique among the actors of a run with high probability: FNV-1a of
/// `HOSTNAME:PID`, folded to 31 bits (two of 300 actors collide with p ≈ 2e-5).
pub fn default_actor_id() -> u32 {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
    actor_id_of(host.trim(), std::process::id())
}

fn actor_id_of(host: &str, pid: u32) -> u32 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in format!("{host}:{pid}").bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    ((h ^ (h >> 32)) & 0x7fff_ffff) as u32
}

/// Runs an actor process until its learner's run ends or SIGINT/SIGTERM, then prints
/// its report as one JSON line.
pub fn run_actor(args: ActorArgs) -> Result<(), ActorCliError> {
    let learner: LearnerAddr = args.learner.parse().map_err(ActorCliError::Address)?;
    let auth = args.security.resolve(&learner)?;
    tch::set_num_threads(1);
    let opts = ActorOptions {
        learner,
        actor_id: args.actor_id.unwrap_or_else(default_actor_id),
        num_envs: args.envs,
        batch: args.batch,
        seed: args.seed,
        max_steps: args.max_steps,
        give_up_after: args.give_up_after.map(Duration::from_secs),
        auth,
        stop: shutdown_on_signals(),
    };
    let started = Instant::now();
    let report = crate::run::run(&opts)?;
    println!(
        "{}",
        serde_json::json!({
            "actor_id": opts.actor_id,
            "env_steps": report.env_steps,
            "episodes": report.episodes,
            "batches": report.batches,
            "records": report.records,
            "swaps": report.swaps,
            "versions": report.versions,
            "connections": report.connections,
            "lost_records": report.lost_records,
            "run_finished": report.run_finished,
            "seconds": started.elapsed().as_secs_f64(),
            "stepping_seconds": report.stepping_seconds,
            "env_steps_per_s": report.env_steps as f64 / report.stepping_seconds.max(1e-9),
        })
    );
    if report.run_finished && args.after_finish == AfterFinish::Wait {
        use std::io::Write;
        let _ = std::io::stdout().flush();
        tracing::info!("the run is over; waiting for SIGINT/SIGTERM (--after-finish wait)");
        while !opts.stop.is_cancelled() {
            std::thread::sleep(Duration::from_millis(200));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::actor_id_of;

    #[test]
    fn default_ids_differ_by_host_and_by_process() {
        let a = actor_id_of("actor-7d9f-abcde", 1);
        assert_eq!(a, actor_id_of("actor-7d9f-abcde", 1), "stable");
        assert_ne!(a, actor_id_of("actor-7d9f-fghij", 1), "another pod");
        assert_ne!(a, actor_id_of("actor-7d9f-abcde", 2), "another process");
        let ids: std::collections::HashSet<u32> = (0..1000)
            .map(|i| actor_id_of(&format!("pod-{i}"), 1))
            .collect();
        assert_eq!(ids.len(), 1000, "no collision among 1000 pods");
        assert!(ids.iter().all(|&id| id <= 0x7fff_ffff));
    }
}
