//! The in-process transport: the actor side calls straight into the learner's [`Hub`].
//! Same checks, same bounded queue and same policy store as the real transports, no
//! copy through a socket or shared memory. For tests and one-process tools.

use std::sync::Arc;

use delayrl_proto::v1;
use prost::Message;

use super::{ActorLink, Hub, LearnerEndpoint, StreamCheck, TransportError};

/// The learner side: snapshots go to the hub's store, where actors read them.
#[derive(Debug)]
pub struct InProcEndpoint {
    hub: Hub,
}

impl InProcEndpoint {
    /// An endpoint on `hub`.
    pub fn new(hub: Hub) -> Self {
        Self { hub }
    }

    /// A new actor link to this learner.
    pub fn connect(&self) -> InProcActor {
        InProcActor {
            hub: self.hub.clone(),
            check: StreamCheck::new(),
            seen: 0,
        }
    }
}

impl LearnerEndpoint for InProcEndpoint {
    fn name(&self) -> &'static str {
        "inproc"
    }
}

/// The actor side of the in-process transport.
#[derive(Debug)]
pub struct InProcActor {
    hub: Hub,
    check: StreamCheck,
    seen: u64,
}

impl ActorLink for InProcActor {
    fn send(&mut self, batch: &v1::RecordBatch) -> Result<(), TransportError> {
        let size = batch.encoded_len();
        match self
            .hub
            .take(&mut self.check, batch.clone(), size, "inproc")
        {
            Ok(true) => Ok(()),
            Ok(false) => Err(TransportError::Disconnected("the learner stopped".into())),
            Err(r) => Err(TransportError::Rejected(r.to_string())),
        }
    }

    fn poll_policy(&mut self) -> Result<Option<Arc<v1::PolicySnapshot>>, TransportError> {
        Ok(self
            .hub
            .policies
            .latest()
            .filter(|s| s.version > self.seen)
            .inspect(|s| {
                self.seen = s.version;
            }))
    }
}
