//! The threads of one action chunk: the same sampling program runs on every thread (each computes
//! its share of every layer's output channels) and the threads meet at a spin barrier between
//! layers. A layer here takes a few to a few hundred µs, so a futex-based barrier (a few µs per
//! wake-up, ~30 barriers per U-Net step) would cost as much as the work; the spin barrier costs
//! well under a µs when both threads are on a core. When the other thread does not arrive within
//! [`SPIN_FOR`] it has been descheduled (a machine shared with other work), and the waiter parks
//! until the last thread to arrive unparks it: spinning then would burn the CPU share that the
//! scheduler hands this process, and yielding would give a whole time slice away. A waiter whose
//! partner was last seen on its own CPU (the scheduler put both threads on one core, as it does on
//! a loaded machine) parks at once: spinning there only delays the partner (a chunk in that state
//! took longer than on one thread).
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::OnceLock;
use std::thread::Thread;
use std::time::{Duration, Instant};

/// How long a waiting thread spins before it parks.
const SPIN_FOR: Duration = Duration::from_micros(30);

/// A CPU number no CPU has.
const NO_CPU: usize = usize::MAX;

thread_local! {
    /// This thread's index in the team it last joined.
    static MEMBER: Cell<usize> = const { Cell::new(0) };
}

/// The CPU the calling thread runs on, when the OS says.
fn current_cpu() -> usize {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: sched_getcpu has no preconditions.
        let cpu = unsafe { libc::sched_getcpu() };
        usize::try_from(cpu).unwrap_or(NO_CPU)
    }
    #[cfg(not(target_os = "linux"))]
    {
        NO_CPU
    }
}

/// A reusable barrier for a fixed number of threads; a thread that panics poisons it, so the
/// others panic instead of waiting for ever.
#[derive(Debug)]
pub(crate) struct SpinBarrier {
    threads: usize,
    arrived: AtomicUsize,
    generation: AtomicUsize,
    poisoned: AtomicBool,
    /// The team's threads, to unpark; set by [`run_team`].
    members: Vec<OnceLock<Thread>>,
    /// The CPU each member last arrived on.
    cpus: Vec<AtomicUsize>,
    /// Waits so far, and those that found another member last seen on the same CPU.
    waits: AtomicUsize,
    colocated: AtomicUsize,
}

impl SpinBarrier {
    pub(crate) fn new(threads: usize) -> Self {
        Self {
            threads: threads.max(1),
            arrived: AtomicUsize::new(0),
            generation: AtomicUsize::new(0),
            poisoned: AtomicBool::new(false),
            members: (0..threads.max(1)).map(|_| OnceLock::new()).collect(),
            cpus: (0..threads.max(1))
                .map(|_| AtomicUsize::new(NO_CPU))
                .collect(),
            waits: AtomicUsize::new(0),
            colocated: AtomicUsize::new(0),
        }
    }

    /// The share of waits so far that found the threads sharing a CPU (0 with one thread).
    pub(crate) fn colocated_share(&self) -> f64 {
        let waits = self.waits.load(Ordering::Relaxed);
        if waits == 0 {
            0.0
        } else {
            self.colocated.load(Ordering::Relaxed) as f64 / waits as f64
        }
    }

    /// Record this arrival's CPU; true when another member was last seen on the same CPU.
    fn shares_a_cpu(&self) -> bool {
        let (me, cpu) = (MEMBER.with(Cell::get), current_cpu());
        if let Some(slot) = self.cpus.get(me) {
            slot.store(cpu, Ordering::Relaxed);
        }
        cpu != NO_CPU
            && self
                .cpus
                .iter()
                .enumerate()
                .any(|(i, c)| i != me && c.load(Ordering::Relaxed) == cpu)
    }

    /// Record the calling thread as member `tid` (so that it can be unparked).
    fn join(&self, tid: usize) {
        MEMBER.with(|m| m.set(tid));
        if let Some(slot) = self.members.get(tid) {
            let _ = slot.set(std::thread::current());
        }
    }

    fn wake_all(&self) {
        let me = std::thread::current().id();
        for t in self.members.iter().filter_map(OnceLock::get) {
            if t.id() != me {
                t.unpark();
            }
        }
    }

    /// Block until every thread has called `wait` once more; all writes made before the call by
    /// any thread are visible after it to every thread.
    pub(crate) fn wait(&self) {
        if self.threads == 1 {
            return;
        }
        let generation = self.generation.load(Ordering::Acquire);
        self.waits.fetch_add(1, Ordering::Relaxed);
        let spin_for = if self.shares_a_cpu() {
            self.colocated.fetch_add(1, Ordering::Relaxed);
            Duration::ZERO
        } else {
            SPIN_FOR
        };
        if self.arrived.fetch_add(1, Ordering::AcqRel) + 1 == self.threads {
            self.arrived.store(0, Ordering::Relaxed);
            self.generation.fetch_add(1, Ordering::Release);
            // Unparking a thread that is still spinning only leaves it a token (its next park
            // returns at once), so waking everyone is always safe.
            self.wake_all();
            return;
        }
        let start = Instant::now();
        let mut spins = 0u32;
        while self.generation.load(Ordering::Acquire) == generation {
            if self.poisoned.load(Ordering::Relaxed) {
                panic!("another sampling thread panicked");
            }
            spins = spins.wrapping_add(1);
            if !spins.is_multiple_of(64) || start.elapsed() < spin_for {
                std::hint::spin_loop();
            } else {
                // Timeout: belt and braces against a member that was never recorded.
                std::thread::park_timeout(Duration::from_millis(1));
            }
        }
    }
}

/// Poisons the barrier if its thread unwinds.
struct PoisonOnPanic<'a>(&'a SpinBarrier);

impl Drop for PoisonOnPanic<'_> {
    fn drop(&mut self) {
        if std::thread::panicking() {
            self.0.poisoned.store(true, Ordering::Relaxed);
            self.0.wake_all();
        }
    }
}

/// Run `body(thread_index)` on `threads` threads (the caller's thread is index 0), sharing
/// `barrier`, and return when all have finished: on the process's parked workers
/// ([`super::pool`]), or on threads scoped to the call when another chunk holds them.
pub(crate) fn run_team<F>(threads: usize, barrier: &SpinBarrier, body: F)
where
    F: Fn(usize) + Sync,
{
    let threads = threads.max(1);
    if threads == 1 {
        body(0);
        return;
    }
    let member = |t: usize| {
        barrier.join(t);
        let _guard = PoisonOnPanic(barrier);
        body(t)
    };
    if let Some(mut pool) = super::pool::try_pool() {
        if pool.run(threads, &member) {
            return;
        }
    }
    std::thread::scope(|s| {
        for t in 1..threads {
            let member = &member;
            s.spawn(move || member(t));
        }
        member(0);
    });
}

/// Thread `tid`'s share of `units` work units (contiguous, sizes differing by at most one).
pub(crate) fn share(units: usize, threads: usize, tid: usize) -> std::ops::Range<usize> {
    let threads = threads.max(1);
    units * tid / threads..units * (tid + 1) / threads
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn barrier_orders_the_phases_of_every_thread() {
        let barrier = SpinBarrier::new(3);
        let counter = AtomicUsize::new(0);
        run_team(3, &barrier, |_| {
            for phase in 0..200 {
                counter.fetch_add(1, Ordering::Relaxed);
                barrier.wait();
                assert_eq!(counter.load(Ordering::Relaxed), 3 * (phase + 1));
                barrier.wait();
            }
        });
    }

    #[test]
    fn a_panicking_thread_fails_the_team_instead_of_hanging_it() {
        for _ in 0..2 {
            let barrier = SpinBarrier::new(2);
            let result = std::panic::catch_unwind(|| {
                run_team(2, &barrier, |t| {
                    if t == 1 {
                        panic!("worker fails");
                    }
                    barrier.wait();
                })
            });
            assert!(result.is_err());
        }
        // The team still runs afterwards.
        let barrier = SpinBarrier::new(2);
        let counter = AtomicUsize::new(0);
        run_team(2, &barrier, |_| {
            counter.fetch_add(1, Ordering::Relaxed);
        });
        assert_eq!(counter.load(Ordering::Relaxed), 2);
    }

    #[test]
    fn shares_cover_the_units_once() {
        for threads in 1..5 {
            let mut all: Vec<usize> = (0..threads).flat_map(|t| share(10, threads, t)).collect();
            all.sort();
            assert_eq!(all, (0..10).collect::<Vec<_>>());
        }
    }
}
