//! The learner's own worker threads: a persistent pool that runs one closure over a
//! fixed set of parts (`run(|p| …)`, `p` in `0..threads`) and returns when every part
//! is done — a fork–join barrier per call. A part is *claimed* by whichever thread gets
//! to it first, the caller included: a worker the OS has not scheduled yet (a core
//! shared with an actor, a busy machine) does not hold the call up — the caller takes
//! its part. Between calls a worker spins for a short while (the next phase of an
//! update comes within microseconds) and then parks, so an idle learner costs no core.
//! No OpenMP, no allocation per call, no channel: one atomic word carries a call's
//! generation, its part count and the next part to claim; a countdown ends it.
//!
//! The work is split by the caller into parts (rows of a batch, ranges of a flat
//! buffer) whose results depend on the part alone, never on the thread that ran it, so
//! every reduction's order — and the bits — are fixed by the part count: the same
//! inputs give the same bits, run after run, however the OS schedules the threads.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How long an idle worker spins before it parks.
const SPIN: Duration = Duration::from_micros(100);

/// The most parts one call may have (they are counted in 16 bits of the call's word).
pub const MAX_PARTS: usize = u16::MAX as usize;

/// The closure of one call, its lifetime erased (see [`Pool::run_parts`]).
type Job = *const (dyn Fn(usize) + Sync);

/// The call's word: generation (high 32 bits), parts (16), next part to claim (16).
fn word(generation: u64, parts: usize, next: usize) -> u64 {
    (generation << 32) | ((parts as u64) << 16) | next as u64
}

fn generation_of(w: u64) -> u64 {
    w >> 32
}

struct Shared {
    /// The current call: see [`word`].
    call: AtomicU64,
    /// The current call's closure (valid while a claimed part is not done).
    job: Mutex<Option<SendJob>>,
    /// Parts of the current call not yet done.
    remaining: AtomicUsize,
    /// A part's closure panicked in the current call.
    panicked: AtomicBool,
    /// Workers parked (or about to park) on `wake`.
    parked: AtomicUsize,
    lock: Mutex<()>,
    wake: Condvar,
    /// The caller waits (parked) on `done` for the last part.
    caller_parked: AtomicBool,
    done: Condvar,
    shutdown: AtomicBool,
}

/// A job pointer that may cross to the workers: the pointee is `Sync` and outlives
/// the call that publishes it.
#[derive(Clone, Copy)]
struct SendJob(Job);

// SAFETY: the closure is `Sync` (shared by reference between the threads), and
// `Pool::run_parts` does not return (so the closure is not dropped) before every
// claimed part has finished with it.
unsafe impl Send for SendJob {}

/// What each worker thread runs once when it starts (a library's per-thread setting).
pub type ThreadInit = Arc<dyn Fn() + Send + Sync>;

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
        Self::with_init(threads, Arc::new(|| {}))
    }

    /// [`Pool::new`], each worker running `init` once before its first part.
    pub fn with_init(threads: usize, init: ThreadInit) -> Self {
        let threads = threads.clamp(1, MAX_PARTS);
        let shared = Arc::new(Shared {
            call: AtomicU64::new(0),
            job: Mutex::new(None),
            remaining: AtomicUsize::new(0),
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
                let init = Arc::clone(&init);
                std::thread::Builder::new()
                    .name(format!("learner-{t}"))
                    .spawn(move || {
                        init();
                        worker(&shared);
                    })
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

    /// Runs `f(p)` for every part `p` in `0..threads` (see [`Pool::run_parts`]).
    pub fn run<F: Fn(usize) + Sync>(&self, f: F) {
        self.run_parts(self.threads, f);
    }

    /// Runs `f(p)` once for every part `p` in `0..parts` (at most [`MAX_PARTS`]), each
    /// on whichever thread claims it first, and returns when all are done. A panic in
    /// any of them is raised here, after all have stopped.
    pub fn run_parts<F: Fn(usize) + Sync>(&self, parts: usize, f: F) {
        assert!(
            parts <= MAX_PARTS,
            "a pool call has at most {MAX_PARTS} parts"
        );
        if parts == 0 {
            return;
        }
        if self.threads == 1 || parts == 1 {
            for p in 0..parts {
                f(p);
            }
            return;
        }
        let s = &*self.shared;
        let job: &(dyn Fn(usize) + Sync) = &f;
        // SAFETY: only the lifetime is erased; the pointer is not used after this call
        // returns (`remaining` reaches 0 only when every claimed part is done with it,
        // and a part is claimed only within its own call's generation).
        let job: Job = unsafe { std::mem::transmute::<&(dyn Fn(usize) + Sync), Job>(job) };
        *s.job
            .lock()
            .expect("invariant: the job slot is never poisoned") = Some(SendJob(job));
        s.remaining.store(parts, Ordering::SeqCst);
        let generation = (generation_of(s.call.load(Ordering::Relaxed)) + 1) & u64::from(u32::MAX);
        s.call.store(word(generation, parts, 0), Ordering::SeqCst);
        if s.parked.load(Ordering::SeqCst) > 0 {
            let _guard = s.lock.lock().expect("invariant: never poisoned");
            s.wake.notify_all();
        }
        let mut mine = Ok(());
        while let Some(p) = claim(s, generation) {
            if let Err(e) = catch_unwind(AssertUnwindSafe(|| f(p))) {
                mine = Err(e);
            }
            s.remaining.fetch_sub(1, Ordering::AcqRel);
        }
        // Every part is claimed: spin a while for those a worker holds, then park (a
        // core shared with other work is given back rather than burnt).
        let started = Instant::now();
        let mut spins = 0u32;
        while s.remaining.load(Ordering::Acquire) > 0 {
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(64) && started.elapsed() >= SPIN {
                let mut guard = s.lock.lock().expect("invariant: never poisoned");
                s.caller_parked.store(true, Ordering::SeqCst);
                while s.remaining.load(Ordering::SeqCst) > 0 {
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

/// The next unclaimed part of call `generation`, claimed; `None` once all are (or the
/// call is over).
fn claim(s: &Shared, generation: u64) -> Option<usize> {
    let mut cur = s.call.load(Ordering::Acquire);
    loop {
        if generation_of(cur) != generation {
            return None;
        }
        let parts = ((cur >> 16) & 0xffff) as usize;
        let next = (cur & 0xffff) as usize;
        if next >= parts {
            return None;
        }
        match s
            .call
            .compare_exchange_weak(cur, cur + 1, Ordering::AcqRel, Ordering::Acquire)
        {
            Ok(_) => return Some(next),
            Err(now) => cur = now,
        }
    }
}

fn worker(s: &Shared) {
    let mut seen = 0u64;
    loop {
        // Spin, then park, until a new generation (or shutdown).
        let started = Instant::now();
        let mut spins = 0u32;
        let generation = loop {
            let g = generation_of(s.call.load(Ordering::Acquire));
            if g != seen || s.shutdown.load(Ordering::Relaxed) {
                break g;
            }
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(64) && started.elapsed() >= SPIN {
                let mut guard = s.lock.lock().expect("invariant: never poisoned");
                s.parked.fetch_add(1, Ordering::SeqCst);
                while generation_of(s.call.load(Ordering::SeqCst)) == seen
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
        // The call's closure, read once its first part is claimed (the slot holds it
        // from before the generation was published until every part is done).
        let mut job: Option<SendJob> = None;
        while let Some(p) = claim(s, generation) {
            let job = *job.get_or_insert_with(|| {
                s.job
                    .lock()
                    .expect("invariant: never poisoned")
                    .expect("invariant: a job is published with its generation")
            });
            // SAFETY: the caller of `run_parts` keeps the closure alive until
            // `remaining` is 0, which needs this part's decrement below.
            let f = unsafe { &*job.0 };
            if catch_unwind(AssertUnwindSafe(|| f(p))).is_err() {
                s.panicked.store(true, Ordering::Relaxed);
            }
            if s.remaining.fetch_sub(1, Ordering::SeqCst) == 1
                && s.caller_parked.load(Ordering::SeqCst)
            {
                let _guard = s.lock.lock().expect("invariant: never poisoned");
                s.done.notify_one();
            }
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
    fn every_part_runs_once_per_call_and_calls_do_not_overlap() {
        let inits = Arc::new(AtomicUsize::new(0));
        let counted = Arc::clone(&inits);
        let pool = Pool::with_init(
            4,
            Arc::new(move || {
                counted.fetch_add(1, Ordering::Relaxed);
            }),
        );
        let hits: Vec<AtomicUsize> = (0..9).map(|_| AtomicUsize::new(0)).collect();
        for call in 1..=2000 {
            pool.run(|p| {
                hits[p].fetch_add(1, Ordering::Relaxed);
            });
            // More parts than threads, and fewer.
            pool.run_parts(9, |p| {
                hits[p].fetch_add(1, Ordering::Relaxed);
            });
            pool.run_parts(2, |p| {
                hits[p].fetch_add(1, Ordering::Relaxed);
            });
            for (p, h) in hits.iter().enumerate() {
                let want = call * (1 + usize::from(p < 4) + usize::from(p < 2));
                assert_eq!(h.load(Ordering::Relaxed), want, "part {p}, call {call}");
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
        pool.run(|p| {
            hits[p].fetch_add(1, Ordering::Relaxed);
        });
        assert!(hits[..4].iter().all(|h| h.load(Ordering::Relaxed) > 4000));
        assert_eq!(
            inits.load(Ordering::Relaxed),
            3,
            "each worker initialised once"
        );
    }

    #[test]
    fn the_caller_finishes_every_call_alone_while_the_worker_is_held() {
        // The worker is held in its start-up hook (as the OS may hold a worker off a
        // core shared with other work): calls do not wait for it, the caller claims
        // every part.
        let release = Arc::new(AtomicBool::new(false));
        let pool = {
            let release = Arc::clone(&release);
            Pool::with_init(
                2,
                Arc::new(move || {
                    while !release.load(Ordering::SeqCst) {
                        std::thread::yield_now();
                    }
                }),
            )
        };
        let caller = std::thread::current().id();
        let on_caller = AtomicUsize::new(0);
        for _ in 0..200 {
            pool.run_parts(4, |_| {
                if std::thread::current().id() == caller {
                    on_caller.fetch_add(1, Ordering::Relaxed);
                }
            });
        }
        assert_eq!(on_caller.load(Ordering::Relaxed), 800);
        release.store(true, Ordering::SeqCst);
        let ran = AtomicUsize::new(0);
        pool.run_parts(4, |_| {
            ran.fetch_add(1, Ordering::Relaxed);
        });
        assert_eq!(ran.load(Ordering::Relaxed), 4);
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
