//! The learner's own worker threads: a persistent pool that runs one closure on every
//! thread at once (`run(|t| …)`, thread 0 being the caller) and returns when all are
//! done — a fork–join barrier per call. Between calls a worker spins for a short while
//! (the next phase of an update comes within microseconds) and then parks, so an idle
//! learner costs no core. No OpenMP, no allocation per call, no channel: a generation
//! counter starts a call, a countdown ends it.
//!
//! The work a closure does is split by the caller (rows of a batch, ranges of a flat
//! buffer), so what each thread computes — and so every reduction's order — is fixed
//! by the thread count alone: the same inputs give the same bits, run after run.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How long an idle worker spins before it parks.
const SPIN: Duration = Duration::from_micros(100);

/// The closure of one call, its lifetime erased (see [`Pool::run`]).
type Job = *const (dyn Fn(usize) + Sync);

struct Shared {
    /// Bumped by every call; a worker runs the job of each generation once.
    generation: AtomicU64,
    /// The current call's closure (valid while `pending > 0`).
    job: Mutex<Option<SendJob>>,
    /// Workers still running the current call.
    pending: AtomicUsize,
    /// A worker's closure panicked in the current call.
    panicked: AtomicBool,
    /// Workers parked (or about to park) on `wake`.
    parked: AtomicUsize,
    lock: Mutex<()>,
    wake: Condvar,
    /// The caller waits (parked) on `done` for the last worker.
    caller_parked: AtomicBool,
    done: Condvar,
    shutdown: AtomicBool,
}

/// A job pointer that may cross to the workers: the pointee is `Sync` and outlives
/// the call that publishes it.
#[derive(Clone, Copy)]
struct SendJob(Job);

// SAFETY: the closure is `Sync` (shared by reference between the threads), and
// `Pool::run` does not return (so the closure is not dropped) before every worker has
// finished with it.
unsafe impl Send for SendJob {}

/// A fixed set of worker threads (see the module docs).
pub struct Pool {
    threads: usize,
    shared: Arc<Shared>,
    workers: Vec<JoinHandle<()>>,
}

impl std::fmt::Debug for Pool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pool")
            .field("threads", &self.threads)
            .finish_non_exhaustive()
    }
}

impl Pool {
    /// A pool of `threads` (at least 1): the caller and `threads − 1` workers.
    pub fn new(threads: usize) -> Self {
        let threads = threads.max(1);
        let shared = Arc::new(Shared {
            generation: AtomicU64::new(0),
            job: Mutex::new(None),
            pending: AtomicUsize::new(0),
            panicked: AtomicBool::new(false),
            parked: AtomicUsize::new(0),
            lock: Mutex::new(()),
            wake: Condvar::new(),
            caller_parked: AtomicBool::new(false),
            done: Condvar::new(),
            shutdown: AtomicBool::new(false),
        });
        let workers = (1..threads)
            .map(|t| {
                let shared = Arc::clone(&shared);
                std::thread::Builder::new()
                    .name(format!("learner-{t}"))
                    .spawn(move || worker(&shared, t))
                    .expect("invariant: the OS gives the learner its threads")
            })
            .collect();
        Self {
            threads,
            shared,
            workers,
        }
    }

    /// Threads, the caller included.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Runs `f(t)` for every thread `t` in `0..threads` at once (`t = 0` on the
    /// caller) and returns when all have returned. A panic in any of them is raised
    /// here, after all have stopped.
    pub fn run<F: Fn(usize) + Sync>(&self, f: F) {
        if self.threads == 1 {
            f(0);
            return;
        }
        let s = &*self.shared;
        let job: &(dyn Fn(usize) + Sync) = &f;
        // SAFETY: only the lifetime is erased; the pointer is not used after this call
        // returns (the countdown below reaches 0 only when every worker is done with it).
        let job: Job = unsafe { std::mem::transmute::<&(dyn Fn(usize) + Sync), Job>(job) };
        *s.job
            .lock()
            .expect("invariant: the job slot is never poisoned") = Some(SendJob(job));
        s.pending.store(self.threads - 1, Ordering::Relaxed);
        s.generation.fetch_add(1, Ordering::SeqCst);
        if s.parked.load(Ordering::SeqCst) > 0 {
            let _guard = s.lock.lock().expect("invariant: never poisoned");
            s.wake.notify_all();
        }
        let mine = catch_unwind(AssertUnwindSafe(|| f(0)));
        // Spin a while for the others, then park (a core shared with other work is
        // given back rather than burnt while the workers wait for it).
        let started = Instant::now();
        let mut spins = 0u32;
        while s.pending.load(Ordering::Acquire) > 0 {
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(64) && started.elapsed() >= SPIN {
                let mut guard = s.lock.lock().expect("invariant: never poisoned");
                s.caller_parked.store(true, Ordering::SeqCst);
                while s.pending.load(Ordering::SeqCst) > 0 {
                    guard = s.done.wait(guard).expect("invariant: never poisoned");
                }
                s.caller_parked.store(false, Ordering::SeqCst);
                break;
            }
            std::hint::spin_loop();
        }
        *s.job.lock().expect("invariant: never poisoned") = None;
        if let Err(e) = mine {
            std::panic::resume_unwind(e);
        }
        if s.panicked.swap(false, Ordering::Relaxed) {
            panic!("a learner thread panicked (its message is above)");
        }
    }
}

fn worker(s: &Shared, t: usize) {
    let mut seen = 0u64;
    loop {
        // Spin, then park, until a new generation (or shutdown).
        let started = Instant::now();
        let mut spins = 0u32;
        let generation = loop {
            let g = s.generation.load(Ordering::Acquire);
            if g != seen || s.shutdown.load(Ordering::Relaxed) {
                break g;
            }
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(64) && started.elapsed() >= SPIN {
                let mut guard = s.lock.lock().expect("invariant: never poisoned");
                s.parked.fetch_add(1, Ordering::SeqCst);
                while s.generation.load(Ordering::SeqCst) == seen
                    && !s.shutdown.load(Ordering::SeqCst)
                {
                    guard = s.wake.wait(guard).expect("invariant: never poisoned");
                }
                s.parked.fetch_sub(1, Ordering::SeqCst);
                drop(guard);
                spins = 0;
                continue;
            }
            std::hint::spin_loop();
        };
        if s.shutdown.load(Ordering::Relaxed) {
            return;
        }
        seen = generation;
        let job = s
            .job
            .lock()
            .expect("invariant: never poisoned")
            .expect("invariant: a job is published with its generation");
        // SAFETY: the caller of `run` keeps the closure alive until `pending` is 0,
        // which needs this worker's decrement below.
        let f = unsafe { &*job.0 };
        if catch_unwind(AssertUnwindSafe(|| f(t))).is_err() {
            s.panicked.store(true, Ordering::Relaxed);
        }
        if s.pending.fetch_sub(1, Ordering::SeqCst) == 1 && s.caller_parked.load(Ordering::SeqCst) {
            let _guard = s.lock.lock().expect("invariant: never poisoned");
            s.done.notify_one();
        }
    }
}

impl Drop for Pool {
    fn drop(&mut self) {
        self.shared.shutdown.store(true, Ordering::SeqCst);
        {
            let _guard = self.shared.lock.lock().expect("invariant: never poisoned");
            self.shared.wake.notify_all();
        }
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
    }
}

/// The part `t` of `n` items split over `threads`: contiguous, in order, sizes within
/// one of each other, each boundary a multiple of `align` (but the last).
pub fn part(n: usize, threads: usize, t: usize, align: usize) -> std::ops::Range<usize> {
    let threads = threads.max(1);
    let align = align.max(1);
    let blocks = n.div_ceil(align);
    let at = |i: usize| (blocks * i / threads * align).min(n);
    at(t)..at(t + 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_thread_runs_each_call_once_and_calls_do_not_overlap() {
        let pool = Pool::new(4);
        let hits: Vec<AtomicUsize> = (0..4).map(|_| AtomicUsize::new(0)).collect();
        for call in 1..=2000 {
            pool.run(|t| {
                hits[t].fetch_add(1, Ordering::Relaxed);
            });
            for h in &hits {
                assert_eq!(h.load(Ordering::Relaxed), call);
            }
        }
        // Long enough idle for every worker to park, then woken again.
        let parked = Instant::now();
        while pool.shared.parked.load(Ordering::SeqCst) < 3 {
            assert!(
                parked.elapsed() < Duration::from_secs(60),
                "workers never park"
            );
            std::thread::yield_now();
        }
        pool.run(|t| {
            hits[t].fetch_add(1, Ordering::Relaxed);
        });
        assert!(hits.iter().all(|h| h.load(Ordering::Relaxed) == 2001));
    }

    #[test]
    fn a_panic_in_a_worker_reaches_the_caller_and_the_pool_goes_on() {
        let pool = Pool::new(2);
        let caught = catch_unwind(AssertUnwindSafe(|| {
            pool.run(|t| assert!(t != 1, "worker one fails"));
        }));
        assert!(caught.is_err());
        let n = AtomicUsize::new(0);
        pool.run(|_| {
            n.fetch_add(1, Ordering::Relaxed);
        });
        assert_eq!(n.load(Ordering::Relaxed), 2);
    }

    #[test]
    fn parts_cover_in_order_with_aligned_boundaries() {
        for n in [0, 1, 7, 64, 100, 1000, 224_017] {
            for threads in 1..=5 {
                let mut next = 0;
                for t in 0..threads {
                    let r = part(n, threads, t, 16);
                    assert_eq!(r.start, next);
                    if r.end < n {
                        assert_eq!(r.end % 16, 0);
                    }
                    next = r.end;
                }
                assert_eq!(next, n);
            }
        }
    }
}
