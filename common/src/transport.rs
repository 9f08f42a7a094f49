//! How records travel from actors to the learner and policies back: one small trait
//! pair and three implementations.
//!
//! - Actor side, [`ActorLink`]: send a `delayrl.v1.RecordBatch` (blocking while the
//!   learner is behind: a slow learner slows its actors down, nothing is dropped
//!   silently), and poll for the newest `delayrl.v1.PolicySnapshot`.
//! - Learner side, [`LearnerEndpoint`]: publish a snapshot to everyone on the transport.
//!   What arrives is checked ([`StreamCheck`]) and handed to the learner through one
//!   bounded queue shared by every endpoint ([`Hub`]), so a learner that stops taking
//!   records stops its actors, whichever transport they use.
//!
//! Implementations: [`inproc`] (one process, for tests), [`shm`] (iceoryx2 shared
//! memory, same host), [`grpc`] (tonic, across hosts). The bytes are the same on every
//! transport: the `delayrl.v1` protobuf encoding. The conformance suite in
//! `transport/conformance.rs` runs against all three.
//!
//! By concept: [`addr`] (learner addresses, run ids), [`link`] (the trait pair),
//! [`check`] (what is accepted and the per-stream checks), [`hub`] (what a learner's
//! endpoints share: the queue, counters, turns), [`store`] (the published snapshots).

pub mod addr;
pub mod check;
pub mod hub;
pub mod link;
pub mod store;
pub mod tls;

#[cfg(feature = "grpc")]
pub mod grpc;
pub mod inproc;
#[cfg(feature = "shm")]
pub mod shm;

// The suite runs every case on every transport: all of them must be built.
#[cfg(all(test, feature = "grpc", feature = "shm"))]
mod conformance;

pub use addr::{LearnerAddr, valid_run_id};
pub use check::{ExternalSlot, Inbound, IngestSpec, Rejection, StreamCheck};
pub use hub::{Counters, Hub, Turns};
pub use link::{ActorLink, LearnerEndpoint};
pub use store::{POLICY_VERSIONS_KEPT, PolicyStore};
pub use tls::{ClientAuth, ClientTls, ServerTls};

use crate::wire::WireError;

/// Errors of a transport.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TransportError {
    /// The address is not `grpc://HOST:PORT` or `shm://RUN_ID`.
    #[error("learner address {addr:?}: {reason}")]
    Address {
        /// What was given.
        addr: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The learner cannot be reached (not started yet, or gone).
    #[error("learner {addr} is not reachable: {reason}")]
    Unreachable {
        /// The learner's address.
        addr: String,
        /// Why.
        reason: String,
    },
    /// The connection broke; the caller may reconnect.
    #[error("connection to the learner lost: {0}")]
    Disconnected(String),
    /// The learner refused what was sent (a bug in the sender: do not resend it).
    #[error("the learner rejected a batch: {0}")]
    Rejected(String),
    /// An operation of the shared-memory layer failed.
    #[error("shared memory: {op}: {cause}")]
    Shm {
        /// What was being done (e.g. "creating the record subscriber").
        op: &'static str,
        /// What iceoryx2 (or the OS) said.
        cause: String,
    },
    /// A message that cannot be taken arrived (e.g. an undecodable snapshot).
    #[error(transparent)]
    Wire(#[from] WireError),
    /// TLS cannot be set up or the peer's certificate is not trusted (retrying will
    /// not help).
    #[error("TLS with {addr}: {reason}")]
    Tls {
        /// The learner's address (or the listen address).
        addr: String,
        /// What failed.
        reason: String,
    },
}

/// Connects an actor to the learner at `addr`; `auth`: the bearer token a gRPC
/// learner requires and what `grpcs://` trusts (shared memory needs neither: only the
/// same user can open it).
pub fn connect(
    addr: &LearnerAddr,
    actor_id: u32,
    auth: &ClientAuth,
) -> Result<Box<dyn ActorLink>, TransportError> {
    match addr {
        LearnerAddr::Grpc(host_port) => connect_grpc(addr, host_port, None, actor_id, auth),
        LearnerAddr::Grpcs(host_port) => {
            connect_grpc(addr, host_port, Some(&auth.tls), actor_id, auth)
        }
        LearnerAddr::Shm(run) => connect_shm(addr, run, actor_id),
    }
}

/// The error for an address whose transport this build leaves out.
#[allow(dead_code)] // used only when a transport feature is off
fn not_built(addr: &LearnerAddr, feature: &str) -> TransportError {
    TransportError::Address {
        addr: addr.to_string(),
        reason: format!("this build has no {feature} transport (cargo feature `{feature}`)"),
    }
}

#[cfg(feature = "grpc")]
fn connect_grpc(
    _: &LearnerAddr,
    host_port: &str,
    tls: Option<&ClientTls>,
    actor_id: u32,
    auth: &ClientAuth,
) -> Result<Box<dyn ActorLink>, TransportError> {
    Ok(Box::new(grpc::GrpcActor::connect_with(
        host_port,
        actor_id,
        tls,
        auth.token.as_deref(),
    )?))
}

#[cfg(not(feature = "grpc"))]
fn connect_grpc(
    addr: &LearnerAddr,
    _: &str,
    _: Option<&ClientTls>,
    _: u32,
    _: &ClientAuth,
) -> Result<Box<dyn ActorLink>, TransportError> {
    Err(not_built(addr, "grpc"))
}

#[cfg(feature = "shm")]
fn connect_shm(
    _: &LearnerAddr,
    run: &str,
    actor_id: u32,
) -> Result<Box<dyn ActorLink>, TransportError> {
    Ok(Box::new(shm::ShmActor::connect(run, actor_id)?))
}

#[cfg(not(feature = "shm"))]
fn connect_shm(addr: &LearnerAddr, _: &str, _: u32) -> Result<Box<dyn ActorLink>, TransportError> {
    Err(not_built(addr, "shm"))
}
