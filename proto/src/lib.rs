//! The delayrl wire schema.
//!
//! This crate owns the protobuf messages and gRPC services of package `delayrl.v1`,
//! generated in `build.rs` from `proto/delayrl/v1/delayrl.proto` (protox, no system
//! `protoc`): the actor's per-step records in batches, policy snapshots, and the
//! `Learner` service (`PushTransitions`, `WatchPolicy`, `GetPolicy`, `Act`, `Status`).
//! It holds the generated types and [`limits`] (how much untrusted bytes may decode
//! to, checked before decoding; the gRPC [`codec`] applies it): no tch, no environment
//! code. The same messages
//! travel over gRPC and over iceoryx2 shared memory; the conversions to and from the
//! project's own types live in `delayrl-common` (`wire`).

#[cfg(feature = "grpc")]
pub mod codec;
pub mod limits;

/// Protobuf package of the wire schema; bumped only for breaking changes.
pub const PACKAGE: &str = "delayrl.v1";

/// The generated `delayrl.v1` messages and (feature `grpc`, on by default) the `Learner`
/// service's client and server.
#[allow(
    missing_docs,
    unreachable_pub,
    missing_debug_implementations,
    clippy::all,
    clippy::pedantic
)]
pub mod v1 {
    include!(concat!(env!("OUT_DIR"), "/delayrl.v1.rs"));
}
