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
    /// (next ticket to hand out, ticket being served, tickets given up before their
    /// turn: skipped when it comes)
    state: Mutex<(u64, u64, std::collections::BTreeSet<u64>)>,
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

    /// The current ticket is done: serve the next (past any given up).
    fn done(&self) {
        let mut s = self.state.lock().unwrap_or_else(|p| p.into_inner());
        s.1 += 1;
        let next = s.1;
        let mut skip = next;
        while s.2.remove(&skip) {
            skip += 1;
        }
        s.1 = skip;
        self.cv.notify_all();
    }

    /// True while `ticket` is served.
    fn serving(&self, ticket: u64) -> bool {
        self.state.lock().unwrap_or_else(|p| p.into_inner()).1 == ticket
    }

    /// `ticket` will not be served after all (its waiter went away): pass the turn on
    /// now if it is its turn, else when it comes.
    fn give_up(&self, ticket: u64) {
        let serving = {
            let mut s = self.state.lock().unwrap_or_else(|p| p.into_inner());
            if s.1 != ticket {
                s.2.insert(ticket);
                false
            } else {
                true
            }
        };
        if serving {
            self.done();
        }
    }
}

/// A ticket of an async waiter: given up when dropped before it was done.
struct Turn<'a> {
    turns: &'a Turns,
    ticket: u64,
    finished: bool,
}

impl<'a> Turn<'a> {
    fn take(turns: &'a Turns) -> Self {
        Self {
            ticket: turns.ticket(),
            turns,
            finished: false,
        }
    }

    fn finish(mut self) {
        self.finished = true;
        self.turns.done();
    }
}

impl Drop for Turn<'_> {
    fn drop(&mut self) {
        if !self.finished {
            self.turns.give_up(self.ticket);
        }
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
        let inbound = self.admit(check, batch, size, via)?;
        Ok(self.deliver(inbound))
    }

    /// The checks and counters of [`Hub::take`]: the batch as it goes to the learner,
    /// or why it is refused (counted).
    pub fn admit(
        &self,
        check: &mut StreamCheck,
        batch: v1::RecordBatch,
        size: usize,
        via: &'static str,
    ) -> Result<Inbound, Rejection> {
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
        Ok(inbound)
    }

    /// Hands an admitted batch to the learner as [`Hub::take`] does, waiting for room
    /// without holding a thread (for async endpoints: a push that waits is a parked
    /// task, so waiting pushes cost no threads and the endpoint's other calls stay
    /// answered). Senders are still served in the order they came, with the blocking
    /// ones; false when the learner is gone or closing.
    pub async fn deliver_async(&self, mut inbound: Inbound) -> bool {
        use crossbeam_channel::TrySendError;
        let turn = Turn::take(&self.turns);
        // Polled: from 1 ms (the timer's grain) up to 5 ms while it waits.
        let mut pause = Duration::from_millis(1);
        let wait = |pause: &mut Duration| {
            let p = *pause;
            *pause = (*pause * 2).min(Duration::from_millis(5));
            tokio::time::sleep(p)
        };
        while !self.turns.serving(turn.ticket) {
            if self.closed.is_cancelled() {
                return false;
            }
            wait(&mut pause).await;
        }
        let delivered = loop {
            match self.tx.try_send(inbound) {
                Ok(()) => break true,
                Err(TrySendError::Disconnected(_)) => break false,
                Err(TrySendError::Full(back)) => {
                    if self.closed.is_cancelled() {
                        break false;
                    }
                    inbound = back;
                    wait(&mut pause).await;
                }
            }
        };
        turn.finish();
        delivered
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
