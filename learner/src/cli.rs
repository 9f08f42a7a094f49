//! The `delayrl-learner` command line: `train` (the local launcher, or one process),
//! `serve`, `actor` (also the `delayrl-actor` binary) and `eval`.

use std::io::IsTerminal;
use std::net::SocketAddr;
use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};
use delayrl_common::process::{read_token, shutdown_on_signals};
use delayrl_common::transport::ServerTls;

use crate::config::{ConfigError, TrainConfig};
use crate::launch::{self, LaunchOptions};
use crate::serve::{self, ServeOptions};
use crate::train::{self, TrainError, TrainOptions};

/// `delayrl-learner`: train and evaluate delay-robust agents.
#[derive(Debug, Parser)]
#[command(name = "delayrl-learner", version, about)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Cmd,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Cmd {
    /// Train into a run directory: this process serves, N actor processes step the
    /// envs over shared memory (`--actors 0` or `actors = 0`: one per core).
    Train {
        /// Config, run directory, overrides.
        #[command(flatten)]
        run: RunArgs,
        /// Actor processes (overrides the `actors` key; 0: one per core).
        #[arg(long)]
        actors: Option<u32>,
        /// Also serve gRPC on HOST:PORT (remote actors and clients may join); beyond
        /// loopback only with TLS and a bearer token, or --insecure.
        #[arg(long)]
        listen: Option<SocketAddr>,
        /// Token and TLS of --listen.
        #[command(flatten)]
        security: SecurityArgs,
        /// One process, no transports: the actor as a component of the learner
        /// (deterministic under a seed; what the tests and Table 1 use).
        #[arg(long)]
        in_process: bool,
        /// Serve Prometheus text metrics (`GET /metrics`, and `GET /healthz`) on
        /// HOST:PORT (not with --in-process).
        #[arg(long)]
        metrics: Option<SocketAddr>,
    },
    /// Serve a run to actors and clients: gRPC on --listen and shared memory, until
    /// `total_steps` env steps are in.
    Serve {
        /// gRPC address (port 0: any free port; the bound one is printed).
        #[arg(long, default_value = "127.0.0.1:50051")]
        listen: SocketAddr,
        /// Do not serve shared memory.
        #[arg(long)]
        no_shm: bool,
        /// The run id (default: from the run directory's name and the process id).
        #[arg(long)]
        run_id: Option<String>,
        /// Config, run directory, overrides.
        #[command(flatten)]
        run: RunArgs,
        /// Write every record taken (ingest.pb) and reconciled step (transitions.jsonl).
        #[arg(long)]
        dump: bool,
        /// Token and TLS of --listen.
        #[command(flatten)]
        security: SecurityArgs,
        /// Serve Prometheus text metrics (`GET /metrics`, and `GET /healthz`) on HOST:PORT.
        #[arg(long)]
        metrics: Option<SocketAddr>,
        /// Also serve the standard gRPC health service (`grpc.health.v1.Health`) alone,
        /// in plain text, on HOST:PORT: for probes that speak neither TLS nor tokens
        /// (Kubernetes' `grpc` probes). It answers on --listen too.
        #[arg(long)]
        health_listen: Option<SocketAddr>,
        /// Once the run is over, go on serving its final policy (GetPolicy, Act,
        /// Status, health) until SIGINT/SIGTERM instead of exiting.
        #[arg(long)]
        keep_serving: bool,
    },
    /// Run an actor process against a learner.
    Actor(delayrl_actor::cli::ActorArgs),
    /// Ask a learner over gRPC: its status, its newest policy (`--out` writes it), and
    /// an episode with actions from `Act` (`--act-steps`); prints one JSON object.
    Client(crate::client::ClientArgs),
    /// Run a grid of runs (a grid file: base config, axes, cells, seeds) into a folder,
    /// in parallel; resumable: finished runs are skipped, interrupted ones resume.
    Sweep(crate::sweep::SweepArgs),
    /// Tables and figures of a sweep's runs (report.md, report.csv, figures/ in its
    /// folder; with --results, also into a Markdown file between markers).
    Report(crate::report::ReportArgs),
    /// Export a run's policy (its newest checkpoint, or --checkpoint N) for use without
    /// the learner: policy.safetensors, policy.json, policy.pt (TorchScript) and
    /// reference.json (see docs/policy-export.md).
    Export(crate::export::ExportArgs),
    /// Score a run's latest checkpoint with deterministic episodes.
    Eval {
        /// The run directory.
        #[arg(long)]
        run: PathBuf,
        /// Episodes (default: the run's eval_episodes).
        #[arg(long)]
        episodes: Option<u32>,
        /// Seed of the evaluation episodes.
        #[arg(long, default_value_t = 12345)]
        seed: u64,
    },
}

/// What `train` and `serve` share: the config and where the run goes.
#[derive(Debug, Clone, Args)]
pub struct RunArgs {
    /// A TOML config file; every key is optional.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The run directory (default: runs/<env>-<kind>-<delay>-<method>-seed<N>).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Override a config key, e.g. --set env.delay.max=4 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Continue from the run directory's latest checkpoint.
    #[arg(long, conflicts_with = "overwrite")]
    pub resume: bool,
    /// Continue from the run directory's latest checkpoint if it has one, else start
    /// the run there (what a restarted container wants; a run that stopped before its
    /// first checkpoint starts again).
    #[arg(long, conflicts_with_all = ["resume", "overwrite"])]
    pub auto_resume: bool,
    /// Start anew in a run directory that holds a run (its run files are removed).
    #[arg(long)]
    pub overwrite: bool,
    /// No progress bar even on a terminal.
    #[arg(long)]
    pub no_progress: bool,
    /// Print the resolved config (TOML: the file, the overrides, the hardware choices
    /// made for this machine) and exit.
    #[arg(long)]
    pub print_config: bool,
}

impl RunArgs {
    /// The config (the run's own when resuming without `--config`, `--set` applied on
    /// top), the run directory and the progress/resume options.
    fn resolve(&self) -> Result<(TrainConfig, PathBuf, TrainOptions), CliError> {
        if self.auto_resume {
            let dir = self.run_dir.as_deref().ok_or_else(|| ConfigError {
                key: "--run-dir".into(),
                reason: "--auto-resume needs the run directory".into(),
            })?;
            let resume = train::latest_checkpoint(dir).is_ok_and(|c| c.is_dir());
            // A run stopped before its first checkpoint cannot go on: it starts again
            // (else a restarted container would fail the same way forever).
            let overwrite = !resume && train::holds_a_run(dir);
            if resume {
                tracing::info!(run_dir = %dir.display(), "--auto-resume: resuming from its latest checkpoint");
            } else if overwrite {
                tracing::warn!(run_dir = %dir.display(), "--auto-resume: the run there has no checkpoint; starting it again");
            }
            let args = Self {
                resume,
                overwrite,
                auto_resume: false,
                ..self.clone()
            };
            return args.resolve();
        }
        let cfg = if self.resume && self.config.is_none() {
            // Resuming: the run's own resolved config, with any --set on top (e.g. a
            // larger run.total_steps for a run that has finished).
            let dir = self.run_dir.as_deref().ok_or_else(|| ConfigError {
                key: "--run-dir".into(),
                reason: "--resume needs the run directory".into(),
            })?;
            TrainConfig::load(Some(&dir.join("config.toml")), &self.set)?
        } else {
            TrainConfig::load(self.config.as_deref(), &self.set)?
        };
        let run_dir = match &self.run_dir {
            Some(dir) => dir.clone(),
            // The default name is made unique: a second run of the same command gets
            // `…-2`, `…-3`, … instead of meeting the first one's files.
            None => {
                let base = default_run_dir(&cfg);
                let mut dir = base.clone();
                let mut n = 1;
                while !self.resume && !self.overwrite && train::holds_a_run(&dir) {
                    n += 1;
                    dir = PathBuf::from(format!("{}-{n}", base.display()));
                }
                dir
            }
        };
        let opts = TrainOptions {
            progress: !self.no_progress && std::io::stderr().is_terminal(),
            resume: self.resume,
            overwrite: self.overwrite,
            stop: None,
        };
        // Refused before anything is printed or started (the trainer checks again).
        if !self.print_config && !self.resume && !self.overwrite && train::holds_a_run(&run_dir) {
            return Err(TrainError::RunDirTaken(run_dir).into());
        }
        Ok((cfg, run_dir, opts))
    }
}

/// Who may call a learner's gRPC server, and over what.
#[derive(Debug, Clone, Args)]
pub struct SecurityArgs {
    /// A file holding the bearer token every gRPC call must carry (default:
    /// $DELAYRL_TOKEN). Required beyond loopback, unless --insecure.
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// Serve gRPC over TLS with this certificate chain (PEM); with --tls-key.
    /// Required beyond loopback, unless --insecure.
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// The private key (PEM) of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Mutual TLS: admit only clients whose certificate this CA (PEM) signed.
    #[arg(long, requires = "tls_cert")]
    pub tls_client_ca: Option<PathBuf>,
    /// Serve gRPC beyond loopback without TLS or without a token.
    #[arg(long)]
    pub insecure: bool,
}

impl SecurityArgs {
    /// The token and TLS to serve `listen` with. Beyond loopback both are required
    /// (a token in clear text could be read on the way and reused) unless `--insecure`.
    pub fn resolve(
        &self,
        listen: Option<SocketAddr>,
    ) -> Result<(Option<String>, Option<ServerTls>), CliError> {
        let token = token(self.token_file.as_deref())?;
        let tls = match (&self.tls_cert, &self.tls_key) {
            (Some(cert), Some(key)) => Some(
                ServerTls::from_files(cert, key, self.tls_client_ca.as_deref()).map_err(|e| {
                    ConfigError {
                        key: "--tls-cert/--tls-key/--tls-client-ca".into(),
                        reason: e.to_string(),
                    }
                })?,
            ),
            _ => None,
        };
        if let Some(l) = listen
            && !l.ip().is_loopback()
            && !self.insecure
        {
            let missing: Vec<&str> = [
                (tls.is_none(), "TLS (--tls-cert, --tls-key)"),
                (
                    token.is_none(),
                    "a bearer token (--token-file or $DELAYRL_TOKEN)",
                ),
            ]
            .into_iter()
            .filter_map(|(miss, what)| miss.then_some(what))
            .collect();
            if !missing.is_empty() {
                return Err(ConfigError {
                    key: "--listen".into(),
                    reason: format!(
                        "{l} is reachable beyond this host: give {}, or --insecure",
                        missing.join(" and ")
                    ),
                }
                .into());
            }
        }
        Ok((token, tls))
    }
}

/// The bearer token from `--token-file`, else `$DELAYRL_TOKEN`, else none.
fn token(file: Option<&std::path::Path>) -> Result<Option<String>, CliError> {
    read_token(file).map_err(|e| {
        ConfigError {
            key: "--token-file".into(),
            reason: e.0,
        }
        .into()
    })
}

fn default_run_dir(cfg: &TrainConfig) -> PathBuf {
    PathBuf::from("runs").join(format!(
        "{}-{}-{}-{}-seed{}",
        cfg.env.id, cfg.env.delay.kind, cfg.env.delay.max, cfg.agent.method, cfg.run.seed
    ))
}

fn print_summary(cfg: &TrainConfig, summary: &train::TrainSummary) {
    let last = summary.rows.last();
    println!(
        "trained {} {} on {} ({} delay {}): final evaluation return {:.1} ± {:.1}, {:.0} env steps/s ({:.0} after the warm-up)",
        cfg.agent.method,
        cfg.agent.algo,
        cfg.env.id,
        cfg.env.delay.kind,
        cfg.env.delay.max,
        last.map_or(f64::NAN, |r| r.eval_return),
        last.map_or(f64::NAN, |r| r.eval_return_std),
        summary.env_steps_per_s,
        summary.learning_steps_per_s
    );
    println!("run directory: {}", summary.run_dir.display());
}

/// Errors of the tool.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    /// A configuration error.
    #[error("config: {0}")]
    Config(#[from] ConfigError),
    /// A training or evaluation error.
    #[error(transparent)]
    Train(#[from] TrainError),
    /// An environment error.
    #[error(transparent)]
    Env(#[from] delayrl_common::env::EnvError),
    /// An actor process failed.
    #[error(transparent)]
    Actor(#[from] delayrl_actor::cli::ActorCliError),
    /// The client failed.
    #[error("client: {0}")]
    Client(#[from] crate::client::ClientError),
    /// The export failed.
    #[error("export: {0}")]
    Export(#[from] crate::export::ExportError),
    /// The sweep failed or was stopped.
    #[error("sweep: {0}")]
    Sweep(#[from] crate::sweep::SweepError),
    /// The report failed.
    #[error("report: {0}")]
    Report(#[from] crate::report::ReportError),
}

/// For a command that only lists (`sweep --dry-run`, `report`): a reader that goes
/// away (`| head`) ends it as it ends `ls`, by SIGPIPE, instead of the panic Rust's
/// `println!` gives on a closed stdout. Not for serving commands, whose sockets must
/// see a closed peer as an error, not a signal.
fn end_quietly_when_stdout_closes() {
    // SAFETY: signal(2) with SIG_DFL, before this process starts any thread of its own.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

/// Runs the tool.
pub fn run(cli: Cli) -> Result<(), CliError> {
    match cli.command {
        Cmd::Train {
            run,
            actors,
            listen,
            security,
            in_process,
            metrics,
        } => {
            let (mut cfg, run_dir, opts) = run.resolve()?;
            if let Some(n) = actors {
                cfg.distributed.actors = n;
                cfg.validate()?;
            }
            if cfg.env.is_external() {
                return Err(ConfigError {
                    key: "env.id".into(),
                    reason: "an external env is stepped by external actors: train on it with `delayrl-learner serve` and connect them (README, \"Bring your own environment\")".into(),
                }
                .into());
            }
            // `--in-process` or `run.in_process = true`; recorded in the run's config.
            let in_process = in_process || cfg.run.in_process;
            cfg.run.in_process = in_process;
            if in_process && metrics.is_some() {
                return Err(ConfigError {
                    key: "--metrics".into(),
                    reason: "a one-process run (--in-process) serves nothing; metrics are for the distributed run".into(),
                }
                .into());
            }
            if run.print_config {
                let local_actors = if in_process {
                    0
                } else {
                    launch::actor_count(&cfg)
                };
                let resolved = cfg.resolved(local_actors).map_err(TrainError::from)?;
                print!("{}", resolved.to_toml());
                return Ok(());
            }
            tracing::info!("config:\n{}", cfg.to_toml());
            eprintln!("run directory: {}", run_dir.display());
            let (token, tls) = security.resolve(listen)?;
            let summary = if in_process {
                let opts = TrainOptions {
                    stop: Some(shutdown_on_signals()),
                    ..opts
                };
                train::train(&cfg, &run_dir, &opts)?
            } else {
                let (summary, sup) = launch::launch(
                    &cfg,
                    &run_dir,
                    LaunchOptions {
                        actors: cfg.distributed.actors as usize,
                        listen,
                        metrics,
                        token,
                        tls,
                        train: opts,
                        stop: shutdown_on_signals(),
                        actor_exe: None,
                        restart: launch::RestartPolicy::default(),
                    },
                )?;
                println!(
                    "actors: {} started, {} restarted",
                    sup.started, sup.restarts
                );
                summary
            };
            print_summary(&cfg, &summary);
            Ok(())
        }
        Cmd::Serve {
            listen,
            no_shm,
            run_id,
            run,
            dump,
            security,
            metrics,
            health_listen,
            keep_serving,
        } => {
            let (cfg, run_dir, train_opts) = run.resolve()?;
            if run.print_config {
                let resolved = cfg.resolved(0).map_err(TrainError::from)?;
                print!("{}", resolved.to_toml());
                return Ok(());
            }
            let (token, tls) = security.resolve(Some(listen))?;
            let run_id = run_id.unwrap_or_else(|| launch::run_id_for(&run_dir));
            delayrl_common::transport::valid_run_id(&run_id).map_err(|reason| ConfigError {
                key: "--run-id".into(),
                reason,
            })?;
            tracing::info!("config:\n{}", cfg.to_toml());
            let summary = serve::serve(
                &cfg,
                &run_dir,
                ServeOptions {
                    listen: Some(listen),
                    shm: !no_shm,
                    run_id,
                    train: train_opts,
                    stop: shutdown_on_signals(),
                    on_ready: Some(Box::new(|r: &serve::Ready| {
                        use std::io::Write;
                        let mut out = std::io::stdout().lock();
                        if let Some(addr) = r.grpc {
                            let scheme = if r.tls { "grpcs" } else { "grpc" };
                            let _ = writeln!(out, "listening on {scheme}://{addr}");
                        }
                        if r.shm {
                            let _ = writeln!(out, "listening on shm://{}", r.run_id);
                        }
                        if let Some(addr) = r.metrics {
                            let _ = writeln!(out, "metrics on http://{addr}/metrics");
                        }
                        if let Some(addr) = r.health {
                            let _ = writeln!(out, "health checks on grpc://{addr}");
                        }
                        let _ = out.flush();
                    })),
                    dump,
                    token,
                    tls,
                    metrics,
                    health_listen,
                    keep_serving,
                    local_actors: 0,
                },
            )?;
            print_summary(&cfg, &summary);
            Ok(())
        }
        Cmd::Actor(args) => Ok(delayrl_actor::cli::run_actor(args)?),
        Cmd::Client(args) => Ok(crate::client::run_client(&args)?),
        Cmd::Sweep(args) => {
            if args.dry_run {
                end_quietly_when_stdout_closes();
            }
            Ok(crate::sweep::sweep(&args, &shutdown_on_signals())?)
        }
        Cmd::Report(args) => {
            end_quietly_when_stdout_closes();
            let done = crate::report::report(&args)?;
            println!(
                "report: {} and {} ({} figures)",
                done.markdown.display(),
                done.csv.display(),
                done.figures.len()
            );
            if let Some(results) = &args.results {
                println!("report: written into {}", results.display());
            }
            Ok(())
        }
        Cmd::Export(args) => {
            let done = crate::export::export(&args)?;
            let reference = match done.reference_steps {
                0 => "no reference.json (an external env cannot be stepped here)".to_owned(),
                n => format!("reference.json ({n} steps)"),
            };
            println!(
                "exported {} (env step {}) to {}: policy.safetensors, policy.json, policy.pt, {reference}",
                done.checkpoint.display(),
                done.env_steps,
                done.out.display(),
            );
            Ok(())
        }
        Cmd::Eval {
            run,
            episodes,
            seed,
        } => {
            let mut cfg = TrainConfig::load(Some(&run.join("config.toml")), &[])?;
            // Evaluation only acts, which runs on the CPU: a GPU run's checkpoint
            // evaluates on any machine.
            cfg.agent.device = crate::hardware::DeviceChoice::Cpu;
            tch::set_num_threads(cfg.torch_threads());
            let mut agent = train::build_agent(&cfg)?;
            let state = train::load_checkpoint(&run, &mut agent)?;
            let n = episodes.unwrap_or(cfg.run.eval_episodes);
            let (mean, std) = train::evaluate(&mut agent, &cfg, n, seed)?;
            println!(
                "{}: checkpoint at {} env steps, {n} deterministic episodes: return {mean:.1} ± {std:.1}",
                run.display(),
                state.env_steps
            );
            Ok(())
        }
    }
}
