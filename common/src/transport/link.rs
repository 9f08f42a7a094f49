//! The trait pair every transport implements: [`ActorLink`] (the actor's side) and
//! [`LearnerEndpoint`] (the learner's).

use std::sync::Arc;
use std::time::Duration;

use delayrl_proto::v1;

use super::TransportError;

/// The actor side of a transport.
pub trait ActorLink: Send {
    /// Sends a batch; blocks while the learner is behind.
    fn send(&mut self, batch: &v1::RecordBatch) -> Result<(), TransportError>;
    /// The newest snapshot not yet returned, if one arrived (does not block).
    fn poll_policy(&mut self) -> Result<Option<Arc<v1::PolicySnapshot>>, TransportError>;
    /// Waits up to `timeout` for a snapshot newer than any returned so far.
    fn wait_policy(
        &mut self,
        timeout: Duration,
    ) -> Result<Option<Arc<v1::PolicySnapshot>>, TransportError> {
        let deadline = std::time::Instant::now() + timeout;
        loop {
            if let Some(s) = self.poll_policy()? {
                return Ok(Some(s));
            }
            if std::time::Instant::now() >= deadline {
                return Ok(None);
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    /// At most `batches` record batches sent and not yet acknowledged, from now on;
    /// called after connecting, before the first send (transports with a bound of
    /// their own ignore it).
    fn set_in_flight(&mut self, _batches: usize) {}
}

/// The learner side of a transport: records arrive through its [`Hub`](super::Hub);
/// snapshots leave from the hub's [`PolicyStore`](super::PolicyStore), the one way to
/// publish.
pub trait LearnerEndpoint: Send {
    /// Housekeeping the learner calls every few milliseconds and right after putting a
    /// snapshot in the store: hand the store's newest snapshot to this transport's
    /// actors if they do not have it (shared memory: also connect new actors).
    fn maintain(&mut self) -> Result<(), TransportError> {
        Ok(())
    }
    /// The transport's name (`inproc`, `shm`, `grpc`) for logs.
    fn name(&self) -> &'static str;
}
