//! The actor process's loop.
//!
//! 1. Connect to the learner (`grpc://HOST:PORT` or `shm://RUN_ID`), retrying with
//!    exponential backoff (100 ms to 5 s, each wait ±25 % jitter so actors that lost
//!    their learner together do not come back together) while it is away.
//! 2. Wait for its newest policy snapshot: it carries the env spec, `H`, `W` and the
//!    weights, so an actor needs no configuration of its own.
//! 3. Step M delayed envs: uniform random actions while the snapshot says `warmup`,
//!    the policy's after; every record is tagged with the version that chose it.
//!    Between steps, swap in the newest snapshot. Records go out in batches.
//! 4. On a lost connection: reconnect, restart the episodes (what was in flight is
//!    abandoned, so the learner sees no gaps), go on. On `run_finished` or a
//!    cancelled stop token: send what is pending and return.

use std::time::{Duration, Instant};

use delayrl_common::env::{BoxSpace, EnvError};
use delayrl_common::seed;
use delayrl_common::spec::EnvSpec;
use delayrl_common::transport::{self, ActorLink, ClientAuth, LearnerAddr, TransportError};
use delayrl_common::wire;
use delayrl_proto::v1;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use tokio_util::sync::CancellationToken;

use crate::policy::{SnapshotError, SnapshotPolicy};
use crate::{Actor, Policy};

/// What an actor builds from a snapshot.
#[derive(Debug, Clone, PartialEq)]
pub struct ActorSetup {
    /// The env spec.
    pub env: EnvSpec,
    /// M, envs per actor.
    pub num_envs: usize,
    /// H.
    pub history: usize,
    /// W.
    pub window: usize,
    /// Records per batch.
    pub batch: usize,
    /// This actor's seed (envs `seed + env_id`, random warm-up actions, the policy's
    /// sampling noise).
    pub seed: u64,
}

/// The seed of actor `actor_id` in a run seeded `seed`.
pub fn actor_seed(seed: u64, actor_id: u32) -> u64 {
    seed::derive(seed, seed::Stream::Actor(actor_id))
}

/// Why an actor cannot run a learner's snapshot.
#[derive(Debug, thiserror::Error)]
pub enum SetupError {
    /// The policy cannot be built.
    #[error(transparent)]
    Snapshot(#[from] SnapshotError),
    /// The snapshot carries no env spec (a policy for clients only).
    #[error(
        "policy snapshot: input.env is missing: this learner's policy has no env an actor could step"
    )]
    NoEnv,
    /// The env spec is wrong.
    #[error("policy snapshot: {0}")]
    Env(#[from] wire::WireError),
    /// The learner trains on an external env, which only its external actors step.
    #[error(
        "this learner trains on an external env (env id \"external\"): only external actors that step it (delayrl.Actor in Python) can act for it"
    )]
    External,
}

impl ActorSetup {
    /// The policy and the setup of actor `actor_id` from a learner's first snapshot;
    /// `seed` overrides the actor's seed (default: derived from the run's seed and the
    /// id).
    pub fn from_snapshot(
        s: &v1::PolicySnapshot,
        actor_id: u32,
        seed: Option<u64>,
    ) -> Result<(SnapshotPolicy, Self), SetupError> {
        let input = s.input.as_ref().ok_or(SnapshotError::MissingSpec)?;
        let env = wire::env_spec_from_wire(input.env.clone().ok_or(SetupError::NoEnv)?)?;
        if env.is_external() {
            return Err(SetupError::External);
        }
        let settings = s.actors.unwrap_or_default();
        let seed = seed.unwrap_or_else(|| actor_seed(settings.run_seed, actor_id));
        let policy = SnapshotPolicy::from_snapshot(s, seed)?;
        let spec = policy.spec();
        let setup = Self {
            env,
            num_envs: (settings.num_envs as usize).max(1),
            history: spec.history,
            window: spec.window,
            batch: if settings.batch == 0 {
                64
            } else {
                settings.batch as usize
            },
            seed,
        };
        Ok((policy, setup))
    }
}

/// How an actor process runs.
#[derive(Debug, Clone)]
pub struct ActorOptions {
    /// The learner.
    pub learner: LearnerAddr,
    /// This actor's id (unique within the run).
    pub actor_id: u32,
    /// Override M.
    pub num_envs: Option<usize>,
    /// Override the records per batch.
    pub batch: Option<usize>,
    /// Override the seed (default: the run's seed + a per-actor offset).
    pub seed: Option<u64>,
    /// Stop after this many env steps (benchmarks, tests).
    pub max_steps: Option<u64>,
    /// Give up when no learner answers for this long (default: never).
    pub give_up_after: Option<Duration>,
    /// The bearer token a gRPC learner requires, and what `grpcs://` trusts.
    pub auth: ClientAuth,
    /// Cancel to stop.
    pub stop: CancellationToken,
}

/// What an actor did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ActorReport {
    /// Env steps (decisions) taken.
    pub env_steps: u64,
    /// Episodes finished.
    pub episodes: u64,
    /// Batches sent.
    pub batches: u64,
    /// Records sent.
    pub records: u64,
    /// Policy versions swapped in.
    pub swaps: u64,
    /// Versions seen, in order.
    pub versions: Vec<u64>,
    /// Connections made.
    pub connections: u64,
    /// Records lost with a broken connection.
    pub lost_records: u64,
    /// The learner said the run is over.
    pub run_finished: bool,
    /// Seconds spent stepping: from the first step after the first connection (envs
    /// and policy built) to the end, reconnections included.
    pub stepping_seconds: f64,
}

/// Why an actor stopped short.
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    /// No learner answered in time.
    #[error("gave up: {0}")]
    GaveUp(TransportError),
    /// The snapshot cannot be used.
    #[error(transparent)]
    Setup(#[from] SetupError),
    /// The envs failed.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// The learner rejected this actor's records (a bug, not a network problem).
    #[error(transparent)]
    Rejected(TransportError),
}

fn episode_base() -> u64 {
    // Wall-clock milliseconds × 2^20: a restarted process numbers its episodes above
    // all of its previous life's (up to 2^20 episodes per millisecond of that life),
    // even when it restarts within the same second (seconds did not: the supervisor's
    // first restart comes after ≈ 0.5 s, and the learner takes an older id for a
    // duplicate). 2^20 ms × 2^44 fits 64 bits until the year 2527.
    let millis = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64);
    millis << 20
}

/// `d` scaled by a factor in [0.75, 1.25), from `u` ∈ [0, 1).
pub fn jittered(d: Duration, u: f64) -> Duration {
    d.mul_f64(0.75 + 0.5 * u.clamp(0.0, 1.0))
}

fn sleep_unless(stop: &CancellationToken, d: Duration) {
    let until = Instant::now() + d;
    while Instant::now() < until && !stop.is_cancelled() {
        std::thread::sleep(Duration::from_millis(10).min(until - Instant::now()));
    }
}

struct Running {
    policy: SnapshotPolicy,
    setup: ActorSetup,
    actor: Actor,
    space: BoxSpace,
    rng: Pcg64,
    run_id: String,
    warmup: bool,
    version: u64,
}

/// Runs an actor until the run finishes, `max_steps` are done or `stop` is cancelled.
pub fn run(opts: &ActorOptions) -> Result<ActorReport, ActorError> {
    let mut report = ActorReport::default();
    let mut running: Option<Running> = None;
    let mut backoff = Duration::from_millis(100);
    // Jitter only: nothing depends on it, so the clock and the id seed it.
    let mut jitter = Pcg64::seed_from_u64(
        episode_base() ^ u64::from(opts.actor_id) ^ u64::from(std::process::id()),
    );
    let mut away_since = Instant::now();
    let mut batch_seq = 0u64;
    let mut stepping_since: Option<Instant> = None;
    'connect: while !opts.stop.is_cancelled() {
        let connected = transport::connect(&opts.learner, opts.actor_id, &opts.auth);
        let mut link: Box<dyn ActorLink> = match connected {
            Ok(l) => l,
            // Refused (e.g. a wrong token, an untrusted certificate, a token that would
            // go out in clear text): retrying will not help.
            Err(
                e @ (TransportError::Rejected(_)
                | TransportError::Tls { .. }
                | TransportError::Address { .. }),
            ) => return Err(ActorError::Rejected(e)),
            Err(e) => {
                if let Some(limit) = opts.give_up_after
                    && away_since.elapsed() >= limit
                {
                    return Err(ActorError::GaveUp(e));
                }
                let wait = jittered(backoff, jitter.random());
                tracing::info!("learner not reachable, retrying in {wait:.1?}: {e}");
                sleep_unless(&opts.stop, wait);
                backoff = (backoff * 2).min(Duration::from_secs(5));
                continue;
            }
        };
        let first = match link.wait_policy(Duration::from_secs(10)) {
            Ok(Some(s)) => s,
            Ok(None) | Err(_) => {
                tracing::info!("connected, but no policy came; reconnecting");
                sleep_unless(&opts.stop, jittered(backoff, jitter.random()));
                continue;
            }
        };
        if first.run_finished {
            report.run_finished = true;
            break;
        }
        report.connections += 1;
        backoff = Duration::from_millis(100);
        if let Some(n) = first.actors.map(|a| a.max_in_flight).filter(|&n| n > 0) {
            link.set_in_flight(n as usize);
        }
        tracing::info!(learner = %opts.learner, version = first.version, "connected");
        // A new run (or the first connection) builds everything; a reconnection to the
        // same run swaps the weights and restarts the episodes.
        match running.as_mut().filter(|r| r.run_id == first.run_id) {
            Some(r) => {
                r.policy.swap(&first).map_err(SetupError::from)?;
                r.actor.restart()?;
                r.warmup = first.warmup;
                r.version = first.version;
            }
            None => {
                let (policy, mut setup) =
                    ActorSetup::from_snapshot(&first, opts.actor_id, opts.seed)?;
                let seed = setup.seed;
                setup.num_envs = opts.num_envs.unwrap_or(setup.num_envs).max(1);
                setup.batch = opts.batch.unwrap_or(setup.batch).max(1);
                let mut actor = Actor::new(
                    opts.actor_id,
                    &setup.env,
                    setup.num_envs,
                    seed,
                    setup.history,
                    setup.window,
                )?;
                actor.start_episodes_at(episode_base());
                let space = actor
                    .envs()
                    .env(0)
                    .expect("invariant: at least one env")
                    .action_space()
                    .clone();
                running = Some(Running {
                    policy,
                    setup,
                    actor,
                    space,
                    rng: Pcg64::seed_from_u64(seed::derive(seed, seed::Stream::ActorWarmup)),
                    run_id: first.run_id.clone(),
                    warmup: first.warmup,
                    version: first.version,
                });
            }
        }
        report.versions.push(first.version);
        stepping_since.get_or_insert_with(Instant::now);
        let r = running.as_mut().expect("invariant: set above");
        let mut pending: Vec<delayrl_common::record::StepRecord> = Vec::new();
        loop {
            let done =
                opts.stop.is_cancelled() || opts.max_steps.is_some_and(|m| report.env_steps >= m);
            match link.poll_policy() {
                Ok(Some(s)) => {
                    if s.run_finished {
                        report.run_finished = true;
                    } else if s.version > r.version {
                        r.policy.swap(&s).map_err(SetupError::from)?;
                        r.warmup = s.warmup;
                        r.version = s.version;
                        report.swaps += 1;
                        report.versions.push(s.version);
                    }
                }
                Ok(None) => {}
                Err(e) => {
                    tracing::warn!("policy stream: {e}; reconnecting");
                    report.lost_records += pending.len() as u64;
                    away_since = Instant::now();
                    continue 'connect;
                }
            }
            let finishing = done || report.run_finished;
            if !finishing {
                let actions: Vec<f64> = if r.warmup {
                    (0..r.setup.num_envs)
                        .flat_map(|_| r.space.sample(&mut r.rng))
                        .collect()
                } else {
                    r.policy.act(&r.actor.inputs(), false)
                };
                let out = r.actor.step(&actions, r.version)?;
                report.env_steps += r.setup.num_envs as u64;
                report.episodes += out.finished.len() as u64;
                pending.extend(out.records);
            }
            if pending.len() >= r.setup.batch || (finishing && !pending.is_empty()) {
                let records = std::mem::take(&mut pending);
                let n = records.len() as u64;
                let batch = wire::batch_to_wire(&wire::Batch {
                    run_id: r.run_id.clone(),
                    actor_id: opts.actor_id,
                    batch_seq,
                    records,
                });
                match link.send(&batch) {
                    Ok(()) => {
                        tracing::trace!(batch_seq, records = n, "sent");
                        batch_seq += 1;
                        report.batches += 1;
                        report.records += n;
                    }
                    Err(TransportError::Rejected(m)) => {
                        return Err(ActorError::Rejected(TransportError::Rejected(m)));
                    }
                    Err(e) => {
                        // A learner that finished and closed may have told us so before
                        // it went: read what the link already holds before reconnecting.
                        if let Ok(Some(s)) = link.poll_policy() {
                            report.run_finished |= s.run_finished;
                        }
                        if report.run_finished || done {
                            break 'connect;
                        }
                        tracing::warn!("sending records: {e}; reconnecting");
                        report.lost_records += n;
                        away_since = Instant::now();
                        continue 'connect;
                    }
                }
            }
            if finishing {
                break 'connect;
            }
        }
    }
    if let Some(t) = stepping_since {
        report.stepping_seconds = t.elapsed().as_secs_f64();
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reconnect_waits_are_jittered_within_a_quarter() {
        let d = Duration::from_millis(400);
        assert_eq!(jittered(d, 0.0), Duration::from_millis(300));
        assert_eq!(jittered(d, 0.5), d);
        assert!(jittered(d, 0.999_999) < Duration::from_millis(500));
        let mut rng = Pcg64::seed_from_u64(1);
        let waits: std::collections::BTreeSet<Duration> =
            (0..20).map(|_| jittered(d, rng.random())).collect();
        assert!(waits.len() > 10, "jitter spreads the waits: {waits:?}");
    }
}
