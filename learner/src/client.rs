//! `delayrl-learner client`: a learner's gRPC client on the command line, for hosts and
//! containers without Python: its `Status`, its newest policy (`GetPolicy`, written to
//! a file if asked), and an episode of the run's env driven by actions from `Act`.
//!
//! The episode runs the env here, undelayed: every observation goes to the learner as
//! a packet at once, and the learner's session keeps the policy's inputs (õ_t, the
//! action history) as it would for a remote controller. It prints one JSON object.

use std::path::PathBuf;
use std::time::Duration;

use delayrl_actor::cli::ClientSecurityArgs;
use delayrl_actor::run::ActorSetup;
use delayrl_common::transport::{ClientTls, LearnerAddr, TransportError, grpc};
use delayrl_proto::v1;
use prost::Message;

/// The client's arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct ClientArgs {
    /// The learner: grpc://HOST:PORT or grpcs://HOST:PORT (TLS).
    #[arg(long)]
    pub learner: String,
    /// Token and TLS.
    #[command(flatten)]
    pub security: ClientSecurityArgs,
    /// Write the newest policy snapshot here (the `PolicySnapshot` protobuf message).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Run one episode of at most this many steps with actions from `Act` (0: none).
    #[arg(long, default_value_t = 0)]
    pub act_steps: u64,
    /// Seed of that episode's env.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Give up on a call after this many seconds.
    #[arg(long, default_value_t = 30)]
    pub timeout_s: u64,
}

/// Why the client failed.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// `--learner` is not a gRPC address.
    #[error("--learner: {0}")]
    Address(String),
    /// The token or a TLS file cannot be used.
    #[error(transparent)]
    Security(#[from] delayrl_actor::cli::ActorCliError),
    /// No connection.
    #[error("{0}")]
    Transport(#[from] TransportError),
    /// The learner answered with an error.
    #[error("{call}: {code:?}: {message}")]
    Status {
        /// The call.
        call: &'static str,
        /// The gRPC status code.
        code: tonic::Code,
        /// The learner's message.
        message: String,
    },
    /// The snapshot or the env cannot be used here.
    #[error("{0}")]
    Setup(String),
    /// Writing `--out`.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What failed.
        source: std::io::Error,
    },
}

fn status(call: &'static str) -> impl Fn(tonic::Status) -> ClientError {
    move |s| ClientError::Status {
        call,
        code: s.code(),
        message: s.message().to_owned(),
    }
}

/// Runs the client; prints one JSON object on stdout.
pub fn run_client(args: &ClientArgs) -> Result<(), ClientError> {
    let addr: LearnerAddr = args
        .learner
        .parse()
        .map_err(|e: TransportError| ClientError::Address(e.to_string()))?;
    let auth = args.security.resolve(&addr)?;
    let (host_port, client_tls) = match &addr {
        LearnerAddr::Grpc(hp) => (hp.clone(), None),
        LearnerAddr::Grpcs(hp) => (hp.clone(), Some(auth.tls)),
        LearnerAddr::Shm(_) => {
            return Err(ClientError::Address(format!(
                "the client speaks gRPC (grpc:// or grpcs://), not {addr}"
            )));
        }
    };
    let token = auth.token;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| ClientError::Setup(format!("starting a runtime: {e}")))?;
    runtime.block_on(client(args, &host_port, client_tls.as_ref(), token))
}

/// A request with a deadline (the client sends the token with every call).
fn request<T>(msg: T, timeout: Duration) -> tonic::Request<T> {
    let mut req = tonic::Request::new(msg);
    req.set_timeout(timeout);
    req
}

async fn client(
    args: &ClientArgs,
    host_port: &str,
    client_tls: Option<&ClientTls>,
    token: Option<String>,
) -> Result<(), ClientError> {
    let timeout = Duration::from_secs(args.timeout_s.max(1));
    let connect = grpc::learner_client(host_port, client_tls, token.as_deref());
    let mut client = tokio::time::timeout(timeout, connect).await.map_err(|_| {
        ClientError::Setup(format!("no connection to {host_port} in {timeout:?}"))
    })??;
    let st = client
        .status(request(v1::StatusRequest {}, timeout))
        .await
        .map_err(status("Status"))?
        .into_inner();
    let snap = client
        .get_policy(request(v1::GetPolicyRequest::default(), timeout))
        .await
        .map_err(status("GetPolicy"))?
        .into_inner();
    if let Some(path) = &args.out {
        std::fs::write(path, snap.encode_to_vec()).map_err(|source| ClientError::Io {
            path: path.clone(),
            source,
        })?;
    }
    let (_, setup) = ActorSetup::from_snapshot(&snap, 0, Some(args.seed))
        .map_err(|e| ClientError::Setup(format!("the snapshot: {e}")))?;
    let mut out = serde_json::json!({
        "run_id": snap.run_id,
        "policy_version": snap.version,
        "learner_env_steps": snap.learner_env_steps,
        "warmup": snap.warmup,
        "tensors": snap.tensors.len(),
        "env": setup.env.id,
        "status": {
            "env_steps": st.env_steps,
            "updates": st.updates,
            "policy_version": st.policy_version,
            "connected_actors": st.connected_actors,
        },
    });
    if args.act_steps > 0 {
        out["act"] = act_episode(&mut client, &setup, args, timeout).await?;
    }
    println!("{out}");
    Ok(())
}

/// One episode of the run's env with actions from an `Act` session.
async fn act_episode(
    client: &mut grpc::TokenClient,
    setup: &ActorSetup,
    args: &ClientArgs,
    timeout: Duration,
) -> Result<serde_json::Value, ClientError> {
    use delayrl_common::env::Env;
    let setup_err = |e: delayrl_common::env::EnvError| ClientError::Setup(e.to_string());
    let mut env = delayrl_common::env::make(&setup.env.id).map_err(setup_err)?;
    let (first, _) = env.reset(Some(args.seed)).map_err(setup_err)?;
    let (tx, rx) = tokio::sync::mpsc::channel::<v1::ActRequest>(4);
    let observation = |step: u64, obs: &[f64], reward: f64| v1::ActRequest {
        kind: Some(v1::act_request::Kind::Observation(v1::ActObservation {
            step,
            packets: vec![v1::Packet {
                origin_step: step,
                sensed_at_ns: 0,
                obs: obs.to_vec(),
                reward,
            }],
            episode_start: step == 0,
            first_obs: if step == 0 { obs.to_vec() } else { Vec::new() },
        })),
    };
    let closed = || ClientError::Setup("the Act stream closed early".into());
    tx.send(v1::ActRequest {
        kind: Some(v1::act_request::Kind::Start(v1::ActStart {
            run_id: String::new(),
            deterministic: true,
            policy_version: 0,
        })),
    })
    .await
    .map_err(|_| closed())?;
    tx.send(observation(0, &first, 0.0))
        .await
        .map_err(|_| closed())?;
    let mut answers = client
        .act(request(
            tokio_stream::wrappers::ReceiverStream::new(rx),
            timeout,
        ))
        .await
        .map_err(status("Act"))?
        .into_inner();
    let (mut ret, mut steps, mut versions) = (0.0, 0u64, (u64::MAX, 0u64));
    let mut ended = false;
    while steps < args.act_steps {
        let answer = tokio::time::timeout(timeout, answers.message())
            .await
            .map_err(|_| ClientError::Setup(format!("no action in {timeout:?}")))?
            .map_err(status("Act"))?
            .ok_or_else(closed)?;
        if answer.step != steps {
            return Err(ClientError::Setup(format!(
                "Act answered step {} for step {steps}",
                answer.step
            )));
        }
        versions = (
            versions.0.min(answer.policy_version),
            versions.1.max(answer.policy_version),
        );
        let step = env.step(&answer.action).map_err(setup_err)?;
        ret += step.reward;
        steps += 1;
        if step.terminated || step.truncated {
            ended = true;
            break;
        }
        if steps < args.act_steps {
            tx.send(observation(steps, &step.obs, step.reward))
                .await
                .map_err(|_| closed())?;
        }
    }
    drop(tx);
    Ok(serde_json::json!({
        "steps": steps,
        "return": ret,
        "episode_ended": ended,
        "policy_versions": [versions.0, versions.1],
    }))
}
