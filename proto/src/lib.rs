//! The delayrl wire schema.
//!
//! This crate will own the protobuf messages and gRPC services of package
//! `delayrl.v1` (compiled from `proto/*.proto` in `build.rs`, without a system
//! `protoc`): the actor's per-step records in batches, policy snapshots, and the
//! `PushTransitions`, `WatchPolicy`, `GetPolicy`, `Act` and `Status` services.
//! It holds generated types only: no tch, no environment code. The same messages
//! travel over gRPC and over iceoryx2 shared memory.
//!
//! The schema is written (`proto/delayrl/v1/delayrl.proto`, every field documented,
//! checked with `protoc`); its Rust code generation (protox + tonic-prost-build in
//! `build.rs`) and the services arrive with the distributed runtime.

/// Protobuf package of the wire schema; bumped only for breaking changes.
pub const PACKAGE: &str = "delayrl.v1";
