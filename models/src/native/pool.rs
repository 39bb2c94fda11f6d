//! Worker threads kept for the life of the process, parked between chunks.
//!
//! Spawning a thread per chunk costs little on an idle machine, but on a loaded one the new
//! thread starts at the back of the scheduler's queue, while a parked thread that is woken gets
//! the credit of its sleep and runs at once; a 2-thread chunk waits for its slowest thread at
//! the first barrier, so that start-up latency lands on every chunk.
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::thread::Thread;
use std::time::{Duration, Instant};

const IDLE: u32 = 0;
const POSTED: u32 = 1;
const DONE: u32 = 2;
const PANICKED: u32 = 3;

/// How long the caller spins for its workers to finish before it parks.
const SPIN_FOR: Duration = Duration::from_micros(30);

/// A job as the worker sees it: the caller's closure with its lifetime erased (the caller does
/// not return before every worker has reported back, see [`Pool::run`]).
#[derive(Clone, Copy)]
struct Job {
    body: *const (dyn Fn(usize) + Sync),
    tid: usize,
}

// SAFETY: the closure is `Sync`, and it outlives the job (see above).
unsafe impl Send for Job {}

struct Slot {
    state: AtomicU32,
    job: Mutex<Option<(Job, Thread)>>,
}

struct Worker {
    thread: Thread,
    slot: Arc<Slot>,
}

/// The process's workers.
pub(crate) struct Pool {
    workers: Vec<Worker>,
}

static POOL: OnceLock<Mutex<Pool>> = OnceLock::new();

/// The pool, unless another chunk is using it (then the caller spawns its own threads). A
/// chunk that panicked leaves it usable: every job is posted afresh.
pub(crate) fn try_pool() -> Option<std::sync::MutexGuard<'static, Pool>> {
    let pool = POOL.get_or_init(|| {
        Mutex::new(Pool {
            workers: Vec::new(),
        })
    });
    match pool.try_lock() {
        Ok(pool) => Some(pool),
        Err(std::sync::TryLockError::Poisoned(p)) => Some(p.into_inner()),
        Err(std::sync::TryLockError::WouldBlock) => None,
    }
}

fn worker_loop(slot: Arc<Slot>) {
    loop {
        while slot.state.load(Ordering::Acquire) != POSTED {
            std::thread::park();
        }
        let job = slot.job.lock().map(|g| g.clone()).ok().flatten();
        let Some((job, caller)) = job else {
            slot.state.store(PANICKED, Ordering::Release);
            continue;
        };
        // SAFETY: the caller keeps the closure alive until this job is reported done.
        let body = unsafe { &*job.body };
        let ok = catch_unwind(AssertUnwindSafe(|| body(job.tid))).is_ok();
        slot.state
            .store(if ok { DONE } else { PANICKED }, Ordering::Release);
        caller.unpark();
    }
}

impl Pool {
    fn grow(&mut self, workers: usize) -> bool {
        while self.workers.len() < workers {
            let slot = Arc::new(Slot {
                state: AtomicU32::new(IDLE),
                job: Mutex::new(None),
            });
            let theirs = Arc::clone(&slot);
            let spawned = std::thread::Builder::new()
                .name(format!("avp-native-{}", self.workers.len() + 1))
                .spawn(move || worker_loop(theirs));
            match spawned {
                Ok(handle) => self.workers.push(Worker {
                    thread: handle.thread().clone(),
                    slot,
                }),
                Err(_) => return false,
            }
        }
        true
    }

    /// Run `body(t)` for t in 0..threads, t = 0 on the caller's thread; returns false (having
    /// run nothing) when the workers cannot be started.
    pub(crate) fn run(&mut self, threads: usize, body: &(dyn Fn(usize) + Sync)) -> bool {
        if !self.grow(threads - 1) {
            return false;
        }
        let body: *const (dyn Fn(usize) + Sync) = body;
        // SAFETY: only the lifetime is erased; `Wait` below blocks until every worker is done.
        let body: *const (dyn Fn(usize) + Sync) = unsafe { std::mem::transmute(body) };
        let me = std::thread::current();
        let posted = &self.workers[..threads - 1];
        for (i, w) in posted.iter().enumerate() {
            if let Ok(mut job) = w.slot.job.lock() {
                *job = Some((Job { body, tid: i + 1 }, me.clone()));
            }
            w.slot.state.store(POSTED, Ordering::Release);
            w.thread.unpark();
        }
        // Waits for the workers even if `body(0)` unwinds, so the closure outlives them.
        let wait = Wait(posted);
        // SAFETY: `body` is the caller's live closure.
        unsafe { (*body)(0) };
        drop(wait);
        if posted
            .iter()
            .any(|w| w.slot.state.swap(IDLE, Ordering::AcqRel) == PANICKED)
        {
            panic!("a native sampling thread panicked");
        }
        true
    }
}

struct Wait<'a>(&'a [Worker]);

impl Drop for Wait<'_> {
    fn drop(&mut self) {
        let start = Instant::now();
        for w in self.0 {
            while w.slot.state.load(Ordering::Acquire) == POSTED {
                if start.elapsed() < SPIN_FOR {
                    std::hint::spin_loop();
                } else {
                    std::thread::park_timeout(Duration::from_millis(1));
                }
            }
        }
    }
}
