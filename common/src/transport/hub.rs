//! What every endpoint of one learner shares: the [`Hub`] (spec, the bounded queue into
//! the learner, [`Counters`], the policy store, the closing token) and the first come,
//! first served [`Turns`] of senders waiting for room.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use delayrl_proto::v1;

use super::{Inbound, IngestSpec, PolicyStore, Rejection, StreamCheck};
use crate::wire;

/// Counters every endpoint of a learner adds to.
#[derive(Debug, Default)]
pub struct Counters {
    /// Batches taken.
    pub batches: AtomicU64,
    /// Records taken.
    pub records: AtomicU64,
    /// Batches refused (any [`Rejection`]).
    pub rejected_batches: AtomicU64,
    /// Of those: malformed, wrong width or out of order.
    pub malformed: AtomicU64,
    /// Of those: unknown run id.
    pub unknown_run: AtomicU64,
    /// Payload bytes taken.
    pub bytes: AtomicU64,
    /// Calls that failed inside the learner (a panic in an ingest task or an `Act`
    /// session), answered `INTERNAL`; other streams go on.
    pub internal_errors: AtomicU64,
    /// gRPC connections closed as they came: the learner served its most.
    pub refused_connections: AtomicU64,
}

impl Counters {
    pub(super) fn reject(&self, r: &Rejection) {
        self.rejected_batches.fetch_add(1, Ordering::Relaxed);
        match r {
            Rejection::UnknownRun { .. } => &self.unknown_run,
            _ => &self.malformed,
        }
        .fetch_add(1, Ordering::Relaxed);
    }
}

/// What every endpoint of one learner shares: the spec, the queue into the learner,
/// the counters, and the newest snapshot (for late joiners and `GetPolicy`).
#[derive(Debug, Clone)]
pub struct Hub {
    /// What is accepted.
    pub spec: Arc<IngestSpec>,
    /// The bounded queue into the learner.
    pub tx: crossbeam_channel::Sender<Inbound>,
    /// Counters.
    pub counters: Arc<Counters>,
    /// The latest snapshots published (newest last, a few kept).
    pub policies: Arc<PolicyStore>,
    /// Cancelled when the learner stops taking records: an endpoint waiting for room
    /// in the queue gives up instead of waiting forever.
    pub closed: tokio_util::sync::CancellationToken,
    /// Senders waiting for room are served in the order they came.
    pub turns: Arc<Turns>,
}

/// First come, first served among senders waiting for room in the queue: a ticket
/// each, served in ticket order (a thread that happens to be running when a slot
/// frees cannot take it ahead of those already waiting).
#[derive(Debug, Default)]
pub struct Turns {
    /// (next ticket to hand out, ticket being served)
    state: Mutex<(u64, u64)>,
    cv: std::sync::Condvar,
}

impl Turns {
    fn ticket(&self) -> u64 {
        let mut s = self.state.lock().unwrap_or_else(|p| p.into_inner());
        s.0 += 1;
        s.0 - 1
    }

    /// Waits until `ticket` is served (true), or until `give_up` says so (false).
    fn wait(&self, ticket: u64, give_up: impl Fn() -> bool) -> bool {
        let mut s = self.state.lock().unwrap_or_else(|p| p.into_inner());
        while s.1 != ticket {
            if give_up() {
                return false;
            }
            s = self
                .cv
                .wait_timeout(s, Duration::from_millis(50))
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
        true
    }

    /// The current ticket is done: serve the next.
    fn done(&self) {
        let mut s = self.state.lock().unwrap_or_else(|p| p.into_inner());
        s.1 += 1;
        self.cv.notify_all();
    }
}

impl Hub {
    /// Checks a batch that arrived as bytes and hands it on. `Err` when refused
    /// (counted); `Ok(false)` when the learner is gone.
    pub fn take_bytes(
        &self,
        check: &mut StreamCheck,
        bytes: &[u8],
        via: &'static str,
    ) -> Result<bool, Rejection> {
        // Bounded on the wire and in memory before anything is decoded.
        let batch =
            wire::decode_wire_batch(bytes, self.spec.max_batch_bytes).map_err(Rejection::Malformed);
        match batch {
            Ok(b) => self.take(check, b, bytes.len(), via),
            Err(r) => {
                self.counters.reject(&r);
                Err(r)
            }
        }
    }

    /// Checks a decoded batch (`size`: its encoded bytes) and hands it on.
    pub fn take(
        &self,
        check: &mut StreamCheck,
        batch: v1::RecordBatch,
        size: usize,
        via: &'static str,
    ) -> Result<bool, Rejection> {
        let inbound = match check.check(&self.spec, batch, size, via) {
            Ok(i) => i,
            Err(r) => {
                self.counters.reject(&r);
                return Err(r);
            }
        };
        let c = &self.counters;
        c.batches.fetch_add(1, Ordering::Relaxed);
        c.records
            .fetch_add(inbound.records.len() as u64, Ordering::Relaxed);
        c.bytes.fetch_add(size as u64, Ordering::Relaxed);
        Ok(self.deliver(inbound))
    }

    /// Waits for room in the queue, senders served in the order they came ([`Turns`]);
    /// false when the learner is gone or closing.
    fn deliver(&self, mut inbound: Inbound) -> bool {
        use crossbeam_channel::SendTimeoutError;
        let ticket = self.turns.ticket();
        if !self.turns.wait(ticket, || self.closed.is_cancelled()) {
            // Closing: every waiting sender gives up, so the turn need not move on.
            return false;
        }
        let delivered = loop {
            match self.tx.send_timeout(inbound, Duration::from_millis(50)) {
                Ok(()) => break true,
                Err(SendTimeoutError::Disconnected(_)) => break false,
                Err(SendTimeoutError::Timeout(back)) => {
                    if self.closed.is_cancelled() {
                        break false;
                    }
                    inbound = back;
                }
            }
        };
        self.turns.done();
        delivered
    }
}
