//! The newest policy snapshots a learner published: the one way to publish. Putting a
//! snapshot here is publishing it; every endpoint hands it on from here (shared memory
//! in its `maintain`, gRPC's `WatchPolicy` streams through [`PolicyStore::subscribe`]),
//! and late joiners, `GetPolicy` and `Act` read it.

use std::sync::{Arc, Mutex};

use delayrl_proto::v1;

/// The newest snapshots a learner published, for late joiners and `GetPolicy`.
#[derive(Debug)]
pub struct PolicyStore {
    kept: Mutex<Vec<Arc<v1::PolicySnapshot>>>,
    newest: tokio::sync::watch::Sender<Option<Arc<v1::PolicySnapshot>>>,
}

impl Default for PolicyStore {
    fn default() -> Self {
        Self {
            kept: Mutex::new(Vec::new()),
            newest: tokio::sync::watch::Sender::new(None),
        }
    }
}

/// How many past versions a [`PolicyStore`] answers for.
pub const POLICY_VERSIONS_KEPT: usize = 8;

impl PolicyStore {
    /// Publishes a snapshot (versions must increase): kept, and sent to subscribers.
    pub fn put(&self, s: Arc<v1::PolicySnapshot>) {
        let mut kept = self.kept.lock().unwrap_or_else(|p| p.into_inner());
        kept.push(s.clone());
        if kept.len() > POLICY_VERSIONS_KEPT {
            kept.remove(0);
        }
        drop(kept);
        self.newest.send_replace(Some(s));
    }

    /// A receiver that sees the newest snapshot now and each one put from here on.
    pub fn subscribe(&self) -> tokio::sync::watch::Receiver<Option<Arc<v1::PolicySnapshot>>> {
        self.newest.subscribe()
    }

    /// The receivers of [`PolicyStore::subscribe`] alive now: a gRPC endpoint holds one
    /// for as long as it serves, and each open `WatchPolicy` stream one more, dropped
    /// when its client hangs up (what a learner that closes waits for).
    pub fn subscribers(&self) -> usize {
        self.newest.receiver_count()
    }

    /// The newest snapshot.
    pub fn latest(&self) -> Option<Arc<v1::PolicySnapshot>> {
        self.kept
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .last()
            .cloned()
    }

    /// The snapshot of `version` (0: the newest), if still held.
    pub fn get(&self, version: u64) -> Option<Arc<v1::PolicySnapshot>> {
        let kept = self.kept.lock().unwrap_or_else(|p| p.into_inner());
        if version == 0 {
            return kept.last().cloned();
        }
        kept.iter().find(|s| s.version == version).cloned()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_store_answers_by_version() {
        let store = PolicyStore::default();
        assert!(store.latest().is_none());
        for v in 1..=10 {
            store.put(Arc::new(v1::PolicySnapshot {
                version: v,
                ..Default::default()
            }));
        }
        assert_eq!(store.get(0).map(|s| s.version), Some(10));
        assert_eq!(store.get(3).map(|s| s.version), Some(3));
        assert!(store.get(2).is_none(), "only the newest 8 are kept");
    }

    #[test]
    fn the_store_counts_its_live_subscribers() {
        let store = PolicyStore::default();
        assert_eq!(store.subscribers(), 0);
        let a = store.subscribe();
        let b = a.clone();
        assert_eq!(store.subscribers(), 2);
        drop((a, b));
        assert_eq!(store.subscribers(), 0);
    }
}
