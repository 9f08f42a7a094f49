//! The gRPC transport (tonic): the `delayrl.v1.Learner` service for actors on other
//! hosts and for any client.
//!
//! The server ([`GrpcEndpoint`]) runs on its own tokio runtime beside the learner's
//! training thread. `PushTransitions` checks every batch ([`StreamCheck`]) and hands
//! it to the hub's bounded queue; while the queue is full the stream is not read, so
//! HTTP/2 flow control slows the actor down. A refused batch ends the stream with a
//! status naming what is wrong (`INVALID_ARGUMENT`, or `NOT_FOUND` for another run)
//! and is counted; the learner goes on. `WatchPolicy`, `GetPolicy` answer from the
//! hub's policy store; `Act` and `Status` from the learner ([`LearnerServices`]).
//! The standard `grpc.health.v1.Health` service answers beside it (no token: probes
//! and load balancers carry none, and it tells nothing but SERVING / NOT_SERVING), on
//! the same port and, with [`GrpcOptions::health_listen`], alone in plain text on a
//! second port for probes that speak neither TLS nor tokens (the kubelet's).
//!
//! The client ([`GrpcActor`]) keeps one `PushTransitions` and one `WatchPolicy` stream
//! open on a small runtime of its own, behind the blocking [`ActorLink`] calls.

use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use delayrl_proto::v1;
use delayrl_proto::v1::learner_client::LearnerClient;
use delayrl_proto::v1::learner_server::{Learner, LearnerServer};
use prost::Message;
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::{ReceiverStream, TcpListenerStream};
use tokio_stream::{Stream, StreamExt};
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status, Streaming};

use super::{ActorLink, Hub, LearnerEndpoint, Rejection, StreamCheck, TransportError};

/// The largest policy snapshot either side takes, in bytes.
pub const MAX_SNAPSHOT_BYTES: usize = 256 << 20;

/// What the learner answers beyond records and snapshots.
pub trait LearnerServices: Send + Sync + 'static {
    /// The learner's state for `Status`.
    fn status(&self) -> v1::StatusResponse;
    /// A session for an `Act` stream.
    fn act_session(&self, start: &v1::ActStart) -> Result<Box<dyn ActSession>, Status>;
}

/// One `Act` stream's state: its policy and action history.
pub trait ActSession: Send {
    /// The action for one observation.
    fn act(&mut self, obs: &v1::ActObservation) -> Result<v1::ActResponse, Status>;
}

/// Actor ids with a live `PushTransitions` stream.
type Claims = Arc<std::sync::Mutex<std::collections::HashSet<u32>>>;

/// An actor id claimed by one `PushTransitions` stream; released when it ends.
struct Claim {
    id: u32,
    claims: Claims,
}

impl Claim {
    fn take(claims: &Claims, id: u32) -> Option<Self> {
        let mut held = claims.lock().unwrap_or_else(|p| p.into_inner());
        held.insert(id).then(|| Self {
            id,
            claims: claims.clone(),
        })
    }
}

impl Drop for Claim {
    fn drop(&mut self) {
        self.claims
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .remove(&self.id);
    }
}

/// The status a refusal travels as.
pub fn status_of(r: &Rejection) -> Status {
    match r {
        Rejection::UnknownRun { .. } => Status::not_found(r.to_string()),
        // Retryable: the other connection may be this actor's previous, not yet gone.
        Rejection::ActorIdTaken { .. } => Status::already_exists(r.to_string()),
        Rejection::Env(_) => Status::failed_precondition(r.to_string()),
        _ => Status::invalid_argument(r.to_string()),
    }
}

struct Service {
    hub: Hub,
    /// Actor ids with a live `PushTransitions` stream: one connection per actor.
    claims: Claims,
    policy_rx: watch::Receiver<Option<Arc<v1::PolicySnapshot>>>,
    services: Arc<dyn LearnerServices>,
}

impl Service {
    fn check_run(&self, run_id: &str) -> Result<(), Status> {
        if run_id.is_empty() || run_id == self.hub.spec.run_id {
            Ok(())
        } else {
            Err(Status::not_found(format!(
                "unknown run id {run_id:?} (this learner runs {:?})",
                self.hub.spec.run_id
            )))
        }
    }
}

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send + 'static>>;

#[tonic::async_trait]
impl Learner for Service {
    type PushTransitionsStream = BoxStream<v1::PushAck>;

    async fn push_transitions(
        &self,
        request: Request<Streaming<v1::RecordBatch>>,
    ) -> Result<Response<Self::PushTransitionsStream>, Status> {
        let mut inbound = request.into_inner();
        let hub = self.hub.clone();
        let claims = self.claims.clone();
        let (tx, rx) = mpsc::channel(16);
        tokio::spawn(async move {
            let mut check = StreamCheck::new();
            // The actor id this stream pushes for, claimed by its first batch.
            let mut bound: Option<Claim> = None;
            while let Some(item) = inbound.next().await {
                let batch = match item {
                    Ok(b) => b,
                    Err(status) => {
                        // Undecodable or over tonic's own size limit: counted as refused.
                        let r = Rejection::Malformed(crate::wire::WireError::Decode {
                            what: "RecordBatch",
                            reason: status.message().to_owned(),
                        });
                        hub.counters.reject(&r);
                        drop(bound.take());
                        let _ = tx.send(Err(status_of(&r))).await;
                        return;
                    }
                };
                let id = batch.actor_id;
                let refused = match &bound {
                    Some(c) if c.id != id => Some(Rejection::ActorIdChanged {
                        bound: c.id,
                        got: id,
                    }),
                    Some(_) => None,
                    None => match Claim::take(&claims, id) {
                        Some(c) => {
                            bound = Some(c);
                            None
                        }
                        None => Some(Rejection::ActorIdTaken { actor_id: id }),
                    },
                };
                if let Some(r) = refused {
                    drop(bound.take());
                    hub.counters.reject(&r);
                    tracing::warn!("grpc: refused a batch: {r}");
                    let _ = tx.send(Err(status_of(&r))).await;
                    return;
                }
                let (seq, n) = (batch.batch_seq, batch.records.len() as u64);
                let size = batch.encoded_len();
                // Checked here (a panic in the checks answers INTERNAL and ends only
                // this stream), then parked, not blocked, while the learner has no room.
                let admitted = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    hub.admit(&mut check, batch, size, "grpc")
                }));
                let taken = match admitted {
                    Ok(Ok(inbound)) => Ok(hub.deliver_async(inbound).await),
                    Ok(Err(r)) => Err(r),
                    Err(_) => {
                        hub.counters
                            .internal_errors
                            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        tracing::error!("grpc: ingest failed (a panic in the checks)");
                        drop(bound.take());
                        let _ = tx
                            .send(Err(Status::internal(
                                "the learner failed to take this batch",
                            )))
                            .await;
                        return;
                    }
                };
                let reply = match taken {
                    Ok(true) => {
                        let newest = hub.policies.latest();
                        Ok(v1::PushAck {
                            batch_seq: seq,
                            accepted: n,
                            rejected: 0,
                            // As of the newest snapshot.
                            learner_env_steps: newest.as_ref().map_or(0, |s| s.learner_env_steps),
                            policy_version: newest.map_or(0, |s| s.version),
                        })
                    }
                    Ok(false) => Err(Status::unavailable("the learner is stopping")),
                    Err(r) => {
                        tracing::warn!("grpc: refused a batch: {r}");
                        Err(status_of(&r))
                    }
                };
                let end = reply.is_err();
                if end {
                    // Free the actor id before the sender hears of the refusal: its
                    // next stream may claim it at once.
                    drop(bound.take());
                }
                if tx.send(reply).await.is_err() || end {
                    return;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    type WatchPolicyStream = BoxStream<v1::PolicySnapshot>;

    async fn watch_policy(
        &self,
        request: Request<v1::WatchPolicyRequest>,
    ) -> Result<Response<Self::WatchPolicyStream>, Status> {
        let req = request.into_inner();
        self.check_run(&req.run_id)?;
        let mut rx = self.policy_rx.clone();
        let (tx, out) = mpsc::channel(2);
        tokio::spawn(async move {
            let mut last = req.after_version;
            loop {
                let newest = rx.borrow_and_update().clone();
                if let Some(s) = newest.filter(|s| s.version > last) {
                    last = s.version;
                    if tx.send(Ok((*s).clone())).await.is_err() {
                        return;
                    }
                }
                tokio::select! {
                    changed = rx.changed() => if changed.is_err() { return },
                    _ = tx.closed() => return,
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(out))))
    }

    async fn get_policy(
        &self,
        request: Request<v1::GetPolicyRequest>,
    ) -> Result<Response<v1::PolicySnapshot>, Status> {
        let req = request.into_inner();
        self.check_run(&req.run_id)?;
        match self.hub.policies.get(req.version) {
            Some(s) => Ok(Response::new((*s).clone())),
            None if req.version == 0 => Err(Status::unavailable("no policy published yet")),
            None => Err(Status::not_found(format!(
                "policy version {} is not held (the newest {} are)",
                req.version,
                super::POLICY_VERSIONS_KEPT
            ))),
        }
    }

    type ActStream = BoxStream<v1::ActResponse>;

    async fn act(
        &self,
        request: Request<Streaming<v1::ActRequest>>,
    ) -> Result<Response<Self::ActStream>, Status> {
        let mut inbound = request.into_inner();
        let first = inbound
            .next()
            .await
            .ok_or_else(|| Status::invalid_argument("an Act stream starts with `start`"))??;
        let Some(v1::act_request::Kind::Start(start)) = first.kind else {
            return Err(Status::invalid_argument(
                "the first message of an Act stream must be `start`",
            ));
        };
        self.check_run(&start.run_id)?;
        let services = self.services.clone();
        let hub = self.hub.clone();
        let internal = move |what: &str, e: tokio::task::JoinError| {
            hub.counters
                .internal_errors
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            tracing::error!("grpc: {what} failed: {e}");
            Status::internal(format!("the learner failed to {what}"))
        };
        let mut session = tokio::task::spawn_blocking(move || services.act_session(&start))
            .await
            .map_err(|e| internal("start an Act session", e))??;
        let (tx, out) = mpsc::channel(4);
        tokio::spawn(async move {
            while let Some(item) = inbound.next().await {
                let reply = match item {
                    Ok(v1::ActRequest {
                        kind: Some(v1::act_request::Kind::Observation(obs)),
                    }) => {
                        let done = tokio::task::spawn_blocking(move || {
                            let r = session.act(&obs);
                            (r, session)
                        })
                        .await;
                        match done {
                            Ok((r, s)) => {
                                session = s;
                                r
                            }
                            // The session is gone with its panic: answer and end.
                            Err(e) => {
                                let _ = tx.send(Err(internal("answer an observation", e))).await;
                                return;
                            }
                        }
                    }
                    Ok(_) => Err(Status::invalid_argument(
                        "after `start`, an Act stream carries observations only",
                    )),
                    Err(status) => Err(status),
                };
                let end = reply.is_err();
                if tx.send(reply).await.is_err() || end {
                    return;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(out))))
    }

    async fn status(
        &self,
        _request: Request<v1::StatusRequest>,
    ) -> Result<Response<v1::StatusResponse>, Status> {
        let services = self.services.clone();
        let status = tokio::task::spawn_blocking(move || services.status())
            .await
            .map_err(|e| Status::internal(e.to_string()))?;
        Ok(Response::new(status))
    }
}

/// Checks `authorization: Bearer <token>` on every call when a token is set.
#[derive(Clone)]
struct RequireToken(Option<Arc<str>>);

/// Compares without stopping at the first difference.
fn same_secret(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

impl tonic::service::Interceptor for RequireToken {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        let Some(token) = &self.0 else {
            return Ok(req);
        };
        let given = req
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "));
        match given {
            Some(g) if same_secret(g.as_bytes(), token.as_bytes()) => Ok(req),
            Some(_) => Err(Status::unauthenticated("wrong bearer token")),
            None => Err(Status::unauthenticated(
                "this learner requires `authorization: Bearer <token>`",
            )),
        }
    }
}

/// Adds `authorization: Bearer <token>` to every call when a token is set.
#[derive(Clone, Debug)]
pub struct SendToken(Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>);

/// A `Learner` client that sends its token with every call ([`learner_client`]).
pub type TokenClient = LearnerClient<
    tonic::service::interceptor::InterceptedService<tonic::transport::Channel, SendToken>,
>;

/// A `Learner` client for `host_port`, over TLS when `tls` is given, sending the bearer
/// `token` with every call if any, for messages up to [`MAX_SNAPSHOT_BYTES`]. A token
/// goes only over TLS or to loopback: to any other host in clear text it is refused
/// here, before anything is sent.
pub async fn learner_client(
    host_port: &str,
    tls: Option<&super::ClientTls>,
    token: Option<&str>,
) -> Result<TokenClient, TransportError> {
    if token.is_some() && !super::tls::token_allowed(host_port, tls.is_some()) {
        return Err(TransportError::Address {
            addr: format!("grpc://{host_port}"),
            reason: "a bearer token is sent only over TLS (grpcs://) or to a loopback address"
                .into(),
        });
    }
    let auth = SendToken(token.map(bearer).transpose()?);
    let ch = channel_with(host_port, tls).await?;
    Ok(LearnerClient::with_interceptor(ch, auth)
        .max_decoding_message_size(MAX_SNAPSHOT_BYTES)
        .max_encoding_message_size(MAX_SNAPSHOT_BYTES))
}

impl tonic::service::Interceptor for SendToken {
    fn call(&mut self, mut req: Request<()>) -> Result<Request<()>, Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

fn bearer(
    token: &str,
) -> Result<tonic::metadata::MetadataValue<tonic::metadata::Ascii>, TransportError> {
    format!("Bearer {token}")
        .parse()
        .map_err(|_| TransportError::Address {
            addr: "token".into(),
            reason: "the token must be printable ASCII".into(),
        })
}

/// The learner's gRPC server.
#[derive(Debug)]
pub struct GrpcEndpoint {
    addr: SocketAddr,
    health_addr: Option<SocketAddr>,
    health: tonic_health::server::HealthReporter,
    stop: CancellationToken,
    runtime: Option<tokio::runtime::Runtime>,
    server: Option<tokio::task::JoinHandle<()>>,
}

/// Record batches an actor may have sent and not yet seen acknowledged, by default
/// (the learner's `distributed.actor_in_flight` sets it per run): the learner takes one
/// per stream at a time (see [`Hub::admit`]), so a few keep the stream busy while a
/// slow learner holds its actors back with only these waiting.
pub const MAX_IN_FLIGHT_BATCHES: usize = 8;

/// HTTP/2 streams one connection may have open (an actor uses two: records and
/// policies).
pub const MAX_STREAMS_PER_CONNECTION: u32 = 16;

/// Connections a learner serves at once; more are closed as they come (and counted).
pub const MAX_CONNECTIONS: usize = 256;

/// Blocking threads of a learner's gRPC runtime at most (they run `Act` sessions'
/// forward passes; `Act` sessions are capped apart, by `max_act_sessions`).
pub const MAX_BLOCKING_THREADS: usize = 64;

/// An accepted connection holding one of the endpoint's places; freed when it closes.
struct Counted {
    inner: tokio::net::TcpStream,
    open: Arc<std::sync::atomic::AtomicUsize>,
}

impl Drop for Counted {
    fn drop(&mut self) {
        self.open.fetch_sub(1, std::sync::atomic::Ordering::AcqRel);
    }
}

impl tokio::io::AsyncRead for Counted {
    fn poll_read(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &mut tokio::io::ReadBuf<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.get_mut().inner).poll_read(cx, buf)
    }
}

impl tokio::io::AsyncWrite for Counted {
    fn poll_write(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        buf: &[u8],
    ) -> std::task::Poll<std::io::Result<usize>> {
        std::pin::Pin::new(&mut self.get_mut().inner).poll_write(cx, buf)
    }

    fn poll_flush(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.get_mut().inner).poll_flush(cx)
    }

    fn poll_shutdown(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<std::io::Result<()>> {
        std::pin::Pin::new(&mut self.get_mut().inner).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> std::task::Poll<std::io::Result<usize>> {
        std::pin::Pin::new(&mut self.get_mut().inner).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }
}

impl tonic::transport::server::Connected for Counted {
    type ConnectInfo = tonic::transport::server::TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.inner.connect_info()
    }
}

/// How a learner's gRPC server admits clients.
#[derive(Debug, Clone)]
pub struct GrpcOptions {
    /// The bearer token every call must carry (none: no check).
    pub token: Option<String>,
    /// TLS (and, with a client CA, mutual TLS); none: plain HTTP/2.
    pub tls: Option<super::ServerTls>,
    /// Connections served at once; one more is closed as it comes, counted in
    /// `Counters::refused_connections`.
    pub max_connections: usize,
    /// The deadline of a call until its answer starts: a unary call's whole answer,
    /// a stream's opening (an `Act` stream must send its `start` within it). The
    /// streams themselves run as long as they are fed.
    pub call_timeout: Duration,
    /// Also serve the health service alone, in plain text, here (port 0: any free one).
    pub health_listen: Option<SocketAddr>,
}

/// HTTP/2 pings, both ways: a peer that does not answer one within this long after it
/// was sent (every this long) is dropped.
pub const KEEPALIVE: Duration = Duration::from_secs(10);

/// [`GrpcOptions::call_timeout`] by default.
pub const CALL_TIMEOUT: Duration = Duration::from_secs(30);

impl Default for GrpcOptions {
    fn default() -> Self {
        Self {
            token: None,
            tls: None,
            max_connections: MAX_CONNECTIONS,
            call_timeout: CALL_TIMEOUT,
            health_listen: None,
        }
    }
}

/// The rustls server configuration of `tls`.
fn server_tls(tls: &super::ServerTls) -> tonic::transport::ServerTlsConfig {
    let id = &tls.identity;
    let mut cfg = tonic::transport::ServerTlsConfig::new()
        .identity(tonic::transport::Identity::from_pem(
            &id.cert_pem,
            &id.key_pem,
        ))
        // A peer that opens a connection and never finishes its handshake is dropped.
        .timeout(Duration::from_secs(10));
    if let Some(ca) = &tls.client_ca_pem {
        cfg = cfg
            .client_ca_root(tonic::transport::Certificate::from_pem(ca))
            .client_auth_optional(false);
    }
    cfg
}

impl GrpcEndpoint {
    /// Binds `listen` (port 0: any free port) and serves until dropped, to anyone.
    pub fn start(
        hub: Hub,
        listen: SocketAddr,
        services: Arc<dyn LearnerServices>,
    ) -> Result<Self, TransportError> {
        Self::start_with(hub, listen, services, GrpcOptions::default())
    }

    /// As [`GrpcEndpoint::start`]; with a token, every call must carry
    /// `authorization: Bearer <token>` (else `UNAUTHENTICATED`).
    pub fn start_with_token(
        hub: Hub,
        listen: SocketAddr,
        services: Arc<dyn LearnerServices>,
        token: Option<&str>,
    ) -> Result<Self, TransportError> {
        let opts = GrpcOptions {
            token: token.map(str::to_owned),
            ..GrpcOptions::default()
        };
        Self::start_with(hub, listen, services, opts)
    }

    /// As [`GrpcEndpoint::start`], admitting clients as `opts` says: token, TLS,
    /// connection limit.
    pub fn start_with(
        hub: Hub,
        listen: SocketAddr,
        services: Arc<dyn LearnerServices>,
        opts: GrpcOptions,
    ) -> Result<Self, TransportError> {
        let max_connections = opts.max_connections;
        let call_timeout = opts.call_timeout;
        let tls = opts.tls.as_ref().map(server_tls);
        let unreachable = |reason: String| TransportError::Unreachable {
            addr: listen.to_string(),
            reason,
        };
        let std_listener = std::net::TcpListener::bind(listen)
            .and_then(|l| l.set_nonblocking(true).map(|()| l))
            .map_err(|e| unreachable(format!("cannot listen: {e}")))?;
        let addr = std_listener
            .local_addr()
            .map_err(|e| unreachable(e.to_string()))?;
        // Two workers for every call; blocking threads only for `Act` sessions' forward
        // passes (pushes wait parked, not blocked). Threads are named by the port.
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .max_blocking_threads(MAX_BLOCKING_THREADS)
            .thread_name(format!("grpc-{}", addr.port()))
            .enable_all()
            .build()
            .map_err(|e| unreachable(format!("starting the gRPC runtime: {e}")))?;
        let listener = {
            let _in = runtime.enter();
            tokio::net::TcpListener::from_std(std_listener)
                .map_err(|e| unreachable(format!("cannot listen: {e}")))?
        };
        let counters = hub.counters.clone();
        let open = Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let incoming = TcpListenerStream::new(listener).filter_map(move |conn| {
            use std::sync::atomic::Ordering;
            match conn {
                Ok(inner) => {
                    let taken = open.fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| {
                        (n < max_connections).then_some(n + 1)
                    });
                    if taken.is_err() {
                        // Closed at once: the learner serves enough connections.
                        counters.refused_connections.fetch_add(1, Ordering::Relaxed);
                        return None;
                    }
                    Some(Ok(Counted {
                        inner,
                        open: open.clone(),
                    }))
                }
                Err(e) => Some(Err(e)),
            }
        });
        let policy_rx = hub.policies.subscribe();
        // The documented batch limit, on the wire; the codec bounds the decoded size.
        let max_decode = hub.spec.max_batch_bytes;
        let service = LearnerServer::new(Service {
            hub,
            claims: Arc::default(),
            policy_rx,
            services,
        })
        .max_decoding_message_size(max_decode)
        .max_encoding_message_size(MAX_SNAPSHOT_BYTES);
        let service = tonic::service::interceptor::InterceptedService::new(
            service,
            RequireToken(opts.token.as_deref().map(Arc::from)),
        );
        let stop = CancellationToken::new();
        // The whole server ("") and the learner service are SERVING from here until the
        // endpoint is dropped.
        let (health, health_service) = tonic_health::server::health_reporter();
        report_health(&runtime, &health, tonic_health::ServingStatus::Serving);
        let health_addr = match opts.health_listen {
            None => None,
            Some(at) => {
                let cannot = |e: std::io::Error| TransportError::Unreachable {
                    addr: at.to_string(),
                    reason: format!("cannot listen for health checks: {e}"),
                };
                let listener = {
                    let _in = runtime.enter();
                    std::net::TcpListener::bind(at)
                        .and_then(|l| l.set_nonblocking(true).map(|()| l))
                        .and_then(tokio::net::TcpListener::from_std)
                        .map_err(cannot)?
                };
                let bound = listener.local_addr().map_err(cannot)?;
                let only_health = health_service.clone();
                let token = stop.clone();
                runtime.spawn(async move {
                    let result = tonic::transport::Server::builder()
                        .timeout(Duration::from_secs(10))
                        .add_service(only_health)
                        .serve_with_incoming_shutdown(
                            TcpListenerStream::new(listener),
                            token.cancelled(),
                        )
                        .await;
                    if let Err(e) = result {
                        tracing::error!("gRPC health server stopped: {e}");
                    }
                });
                tracing::info!(addr = %bound, "gRPC health checks listening");
                Some(bound)
            }
        };
        let mut builder = tonic::transport::Server::builder();
        if let Some(tls) = tls {
            builder = builder.tls_config(tls).map_err(|e| TransportError::Tls {
                addr: listen.to_string(),
                reason: error_chain(&e),
            })?;
        }
        let token = stop.clone();
        let server = runtime.spawn(async move {
            // Windows larger than HTTP/2's 64 KiB default: a batch of a few hundred
            // records is tens of KiB, and a snapshot hundreds.
            let result = builder
                .timeout(call_timeout)
                .initial_stream_window_size(Some(4 << 20))
                .initial_connection_window_size(Some(16 << 20))
                .tcp_nodelay(true)
                // Limits for peers that hold on: streams per connection, and pings
                // that drop a connection whose peer stopped answering.
                .max_concurrent_streams(Some(MAX_STREAMS_PER_CONNECTION))
                .http2_keepalive_interval(Some(KEEPALIVE))
                .http2_keepalive_timeout(Some(KEEPALIVE))
                .tcp_keepalive(Some(Duration::from_secs(60)))
                .add_service(service)
                .add_service(health_service)
                .serve_with_incoming_shutdown(incoming, token.cancelled())
                .await;
            if let Err(e) = result {
                tracing::error!("gRPC server stopped: {e}");
            }
        });
        tracing::info!(%addr, "gRPC listening");
        Ok(Self {
            addr,
            health_addr,
            health,
            stop,
            runtime: Some(runtime),
            server: Some(server),
        })
    }

    /// The address bound.
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// The plain-text health address bound ([`GrpcOptions::health_listen`]), if any.
    pub fn health_addr(&self) -> Option<SocketAddr> {
        self.health_addr
    }

    /// Tells health checks whether the learner is SERVING (or NOT_SERVING: draining).
    pub fn set_serving(&self, serving: bool) {
        let status = if serving {
            tonic_health::ServingStatus::Serving
        } else {
            tonic_health::ServingStatus::NotServing
        };
        if let Some(rt) = &self.runtime {
            report_health(rt, &self.health, status);
        }
    }
}

/// Sets the health of the whole server (`""`) and of the learner service.
fn report_health(
    rt: &tokio::runtime::Runtime,
    health: &tonic_health::server::HealthReporter,
    status: tonic_health::ServingStatus,
) {
    rt.block_on(async {
        for name in ["", LEARNER_SERVICE] {
            health.set_service_status(name, status).await;
        }
    });
}

/// The learner service's full name, as health checks ask for it.
pub const LEARNER_SERVICE: &str = "delayrl.v1.Learner";

impl Drop for GrpcEndpoint {
    fn drop(&mut self) {
        self.set_serving(false);
        self.stop.cancel();
        if let (Some(rt), Some(server)) = (self.runtime.take(), self.server.take()) {
            let _ =
                rt.block_on(async { tokio::time::timeout(Duration::from_secs(2), server).await });
            rt.shutdown_timeout(Duration::from_millis(200));
        }
    }
}

impl LearnerEndpoint for GrpcEndpoint {
    // Snapshots reach `WatchPolicy` streams from the store's subscription.
    fn name(&self) -> &'static str {
        "grpc"
    }
}

/// The actor side of the gRPC transport.
#[derive(Debug)]
pub struct GrpcActor {
    addr: String,
    batches: Option<mpsc::Sender<v1::RecordBatch>>,
    /// Batches sent and not yet acknowledged, at most `limit` (by default
    /// [`MAX_IN_FLIGHT_BATCHES`]).
    in_flight: Arc<tokio::sync::Semaphore>,
    limit: usize,
    acks_done: Option<tokio::task::JoinHandle<()>>,
    failure: Arc<Mutex<Option<TransportError>>>,
    policies: watch::Receiver<Option<Arc<v1::PolicySnapshot>>>,
    seen: u64,
    #[cfg(test)]
    probe: Arc<SendProbe>,
    // Last: dropping the runtime ends the streams.
    _runtime: tokio::runtime::Runtime,
}

/// Test-only: what a [`GrpcActor`]'s sends have seen of its in-flight bound, so that
/// a test can tell a `send` that waits for good (the learner takes nothing more) from
/// one that is just slow, without sleeping.
#[cfg(test)]
#[derive(Debug, Default)]
pub(super) struct SendProbe(Mutex<Probed>);

/// What a [`SendProbe`] holds. An acknowledgement is counted and its permit given back
/// under the probe's lock, and a `send` looks at the permits under it too, so the two
/// agree: a `send` that found no permit free once every acknowledgement the learner
/// will send (one per batch it took) had arrived waits until the learner takes more,
/// and a `send` that waits so has found exactly that.
#[cfg(test)]
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub(super) struct Probed {
    /// Acknowledgements received.
    pub(super) acks: u64,
    /// For the latest `send` that found no permit free: `acks` when it looked.
    pub(super) stalled_after: Option<u64>,
}

#[cfg(test)]
impl SendProbe {
    fn lock(&self) -> std::sync::MutexGuard<'_, Probed> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The probe as it is now.
    // Read by the conformance suite, which is built with both transports.
    #[cfg_attr(not(feature = "shm"), allow(dead_code))]
    pub(super) fn now(&self) -> Probed {
        *self.lock()
    }

    /// An acknowledgement: counted; its permit is given back while the guard is held.
    fn acked(&self) -> std::sync::MutexGuard<'_, Probed> {
        let mut p = self.lock();
        p.acks += 1;
        p
    }

    /// Called by `send` just before it waits for a permit.
    fn before_acquire(&self, permits: &tokio::sync::Semaphore) {
        let mut p = self.lock();
        if permits.available_permits() == 0 {
            p.stalled_after = Some(p.acks);
        }
    }
}

/// A client channel to `host:port` (plain HTTP/2).
pub async fn channel(host_port: &str) -> Result<tonic::transport::Channel, TransportError> {
    channel_with(host_port, None).await
}

/// An error and its sources, one line.
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        let more = s.to_string();
        if !text.contains(&more) {
            text.push_str(": ");
            text.push_str(&more);
        }
        source = s.source();
    }
    text
}

/// A client channel to `host:port`: over TLS (`grpcs://`) when `tls` is given, trusting
/// its CA (or the system's roots) and showing its client certificate, if any. A
/// certificate the client does not trust is a [`TransportError::Tls`] (retrying will
/// not help); anything else that keeps it from connecting is `Unreachable`.
pub async fn channel_with(
    host_port: &str,
    tls: Option<&super::ClientTls>,
) -> Result<tonic::transport::Channel, TransportError> {
    let shown = format!(
        "{}://{host_port}",
        if tls.is_some() { "grpcs" } else { "grpc" }
    );
    let unreachable = |reason: String| TransportError::Unreachable {
        addr: shown.clone(),
        reason,
    };
    let scheme = if tls.is_some() { "https" } else { "http" };
    let mut endpoint = tonic::transport::Endpoint::from_shared(format!("{scheme}://{host_port}"))
        .map_err(|e| unreachable(e.to_string()))?
        .connect_timeout(Duration::from_secs(3))
        // A learner that stopped answering (a partition, a host gone without a reset)
        // is noticed within 2 × KEEPALIVE, and the actor reconnects.
        .http2_keep_alive_interval(KEEPALIVE)
        .keep_alive_timeout(KEEPALIVE)
        .keep_alive_while_idle(true)
        .initial_stream_window_size(Some(4 << 20))
        .initial_connection_window_size(Some(16 << 20))
        .tcp_nodelay(true);
    if let Some(tls) = tls {
        let mut cfg = tonic::transport::ClientTlsConfig::new()
            .domain_name(super::tls::host_of(host_port).to_owned())
            .assume_http2(true);
        cfg = match &tls.ca_pem {
            Some(ca) => cfg.ca_certificate(tonic::transport::Certificate::from_pem(ca)),
            None => cfg.with_native_roots(),
        };
        if let Some(id) = &tls.identity {
            cfg = cfg.identity(tonic::transport::Identity::from_pem(
                &id.cert_pem,
                &id.key_pem,
            ));
        }
        endpoint = endpoint.tls_config(cfg).map_err(|e| TransportError::Tls {
            addr: shown.clone(),
            reason: error_chain(&e),
        })?;
    }
    endpoint.connect().await.map_err(|e| {
        let reason = error_chain(&e);
        if reason.contains("certificate") {
            TransportError::Tls {
                addr: shown.clone(),
                reason,
            }
        } else {
            unreachable(reason)
        }
    })
}

fn status_error(s: &Status) -> TransportError {
    match s.code() {
        tonic::Code::InvalidArgument | tonic::Code::NotFound | tonic::Code::Unauthenticated => {
            TransportError::Rejected(format!("{:?}: {}", s.code(), s.message()))
        }
        _ => TransportError::Disconnected(format!("{:?}: {}", s.code(), s.message())),
    }
}

impl GrpcActor {
    /// Opens the record and policy streams to the learner at `host_port`.
    pub fn connect(host_port: &str, actor_id: u32) -> Result<Self, TransportError> {
        Self::connect_with(host_port, actor_id, None, None)
    }

    /// As [`GrpcActor::connect`], sending `authorization: Bearer <token>`.
    pub fn connect_with_token(
        host_port: &str,
        actor_id: u32,
        token: Option<&str>,
    ) -> Result<Self, TransportError> {
        Self::connect_with(host_port, actor_id, None, token)
    }

    /// As [`GrpcActor::connect`], over TLS when `tls` is given, sending the bearer
    /// `token` if any. A token goes only over TLS or to loopback: to any other host in
    /// clear text it is refused here, before anything is sent.
    pub fn connect_with(
        host_port: &str,
        _actor_id: u32,
        tls: Option<&super::ClientTls>,
        token: Option<&str>,
    ) -> Result<Self, TransportError> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("grpc-actor")
            .enable_all()
            .build()
            .map_err(|e| TransportError::Unreachable {
                addr: format!("grpc://{host_port}"),
                reason: format!("starting a runtime: {e}"),
            })?;
        let (batches, brx) = mpsc::channel::<v1::RecordBatch>(4);
        let failure = Arc::new(Mutex::new(None));
        let in_flight = Arc::new(tokio::sync::Semaphore::new(MAX_IN_FLIGHT_BATCHES));
        let acked = in_flight.clone();
        let (ptx, policies) = watch::channel(None);
        let failure_acks = failure.clone();
        #[cfg(test)]
        let probe = Arc::new(SendProbe::default());
        #[cfg(test)]
        let probe_acks = probe.clone();
        let runtime_acks = runtime.block_on(async {
            let mut client = learner_client(host_port, tls, token).await?;
            let watch_stream = client
                .watch_policy(v1::WatchPolicyRequest {
                    run_id: String::new(),
                    after_version: 0,
                })
                .await
                .map_err(|s| status_error(&s))?
                .into_inner();
            tokio::spawn(drain(watch_stream, failure.clone(), "policy", move |s| {
                ptx.send_replace(Some(Arc::new(s)));
            }));
            let acks = client
                .push_transitions(ReceiverStream::new(brx))
                .await
                .map_err(|s| status_error(&s))?
                .into_inner();
            let acks_done = tokio::spawn(async move {
                let freed = acked.clone();
                drain(acks, failure_acks, "record", move |_ack| {
                    #[cfg(test)]
                    let _counted = probe_acks.acked();
                    freed.add_permits(1);
                })
                .await;
                // Senders waiting for room hear of the failure.
                acked.close();
            });
            Ok::<_, TransportError>(acks_done)
        })?;
        Ok(Self {
            addr: host_port.to_owned(),
            batches: Some(batches),
            in_flight,
            limit: MAX_IN_FLIGHT_BATCHES,
            acks_done: Some(runtime_acks),
            failure,
            policies,
            seen: 0,
            #[cfg(test)]
            probe,
            _runtime: runtime,
        })
    }

    /// Test-only: what this link's sends have seen of its in-flight bound.
    #[cfg(test)]
    // Read by the conformance suite, which is built with both transports.
    #[cfg_attr(not(feature = "shm"), allow(dead_code))]
    pub(super) fn probe(&self) -> Arc<SendProbe> {
        self.probe.clone()
    }

    fn failed(&self) -> Option<TransportError> {
        self.failure
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }
}

impl Drop for GrpcActor {
    /// Ends the record stream and waits (up to 10 s) until the learner has
    /// acknowledged what was sent, so closing loses nothing in flight.
    fn drop(&mut self) {
        self.batches = None;
        if let Some(done) = self.acks_done.take() {
            let _ = self
                ._runtime
                .block_on(async { tokio::time::timeout(Duration::from_secs(10), done).await });
        }
    }
}

/// Reads a server stream to its end, handing each message to `each`; how it ended
/// (a status, or the end of the stream) goes into `fail`.
async fn drain<T>(
    mut stream: Streaming<T>,
    fail: Arc<Mutex<Option<TransportError>>>,
    what: &'static str,
    mut each: impl FnMut(T),
) {
    loop {
        match stream.next().await {
            Some(Ok(m)) => each(m),
            Some(Err(s)) => return set_failure(&fail, status_error(&s)),
            None => {
                return set_failure(
                    &fail,
                    TransportError::Disconnected(format!("the {what} stream ended")),
                );
            }
        }
    }
}

fn set_failure(slot: &Mutex<Option<TransportError>>, e: TransportError) {
    let mut slot = slot.lock().unwrap_or_else(|p| p.into_inner());
    if slot.is_none() {
        *slot = Some(e);
    }
}

impl ActorLink for GrpcActor {
    fn set_in_flight(&mut self, batches: usize) {
        let batches = batches.max(1);
        if batches > self.limit {
            self.in_flight.add_permits(batches - self.limit);
            self.limit = batches;
        } else {
            // Before the first send every permit is there to take back (one still out
            // stays in use; a later call takes it back).
            self.limit -= self.in_flight.forget_permits(self.limit - batches);
        }
    }

    fn send(&mut self, batch: &v1::RecordBatch) -> Result<(), TransportError> {
        if let Some(e) = self.failed() {
            return Err(e);
        }
        let Some(batches) = &self.batches else {
            return Err(TransportError::Disconnected("closed".into()));
        };
        // Room first: a learner that takes records slowly holds its actors here, with
        // at most `limit` batches unacknowledged (not megabytes of old records in
        // HTTP/2 windows, which it would train on long after they were chosen).
        #[cfg(test)]
        self.probe.before_acquire(&self.in_flight);
        let permit = self
            ._runtime
            .block_on(self.in_flight.clone().acquire_owned());
        match permit {
            Ok(p) => p.forget(),
            Err(_) => {
                return Err(self.failed().unwrap_or_else(|| {
                    TransportError::Disconnected(format!(
                        "the stream to grpc://{} closed",
                        self.addr
                    ))
                }));
            }
        }
        if batches.blocking_send(batch.clone()).is_err() {
            // The stream ended; its status arrives on the acknowledgement task.
            for _ in 0..100 {
                if let Some(e) = self.failed() {
                    return Err(e);
                }
                std::thread::sleep(Duration::from_millis(10));
            }
            return Err(self.failed().unwrap_or_else(|| {
                TransportError::Disconnected(format!("the stream to grpc://{} closed", self.addr))
            }));
        }
        Ok(())
    }

    fn poll_policy(&mut self) -> Result<Option<Arc<v1::PolicySnapshot>>, TransportError> {
        let newest = self.policies.borrow_and_update().clone();
        match newest.filter(|s| s.version > self.seen) {
            Some(s) => {
                self.seen = s.version;
                Ok(Some(s))
            }
            None => match self.failed() {
                Some(e) => Err(e),
                None => Ok(None),
            },
        }
    }
}
