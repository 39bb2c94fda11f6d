//! A tiny work queue over scoped threads: episodes are independent, so they run in parallel and
//! come back in order.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;

use avp_protocol::rng::{mix, SplitMix64};

/// Number of worker threads to use by default: the machine's cores.
pub fn default_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Runs `f(i)` for i in 0..n on `threads` threads and hands each result to `sink` in index order
/// as soon as it and all before it are done. Stops early (and returns the error) when `sink`
/// fails; episodes already running finish first.
pub fn ordered_map<T, E, F, S>(n: usize, threads: usize, f: F, mut sink: S) -> Result<(), E>
where
    T: Send,
    F: Fn(usize) -> T + Sync,
    S: FnMut(usize, T) -> Result<(), E>,
{
    let next = AtomicUsize::new(0);
    let stop = std::sync::atomic::AtomicBool::new(false);
    std::thread::scope(|scope| {
        let (tx, rx) = mpsc::channel::<(usize, T)>();
        for _ in 0..threads.clamp(1, n.max(1)) {
            let tx = tx.clone();
            let (next, stop, f) = (&next, &stop, &f);
            scope.spawn(move || loop {
                if stop.load(Ordering::Relaxed) {
                    break;
                }
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= n {
                    break;
                }
                if tx.send((i, f(i))).is_err() {
                    break;
                }
            });
        }
        drop(tx);
        let mut pending = std::collections::BTreeMap::new();
        let mut want = 0;
        for (i, t) in rx {
            pending.insert(i, t);
            while let Some(t) = pending.remove(&want) {
                if let Err(e) = sink(want, t) {
                    stop.store(true, Ordering::Relaxed);
                    return Err(e);
                }
                want += 1;
            }
        }
        Ok(())
    })
}

/// Seed of episode `i` of a run seeded with `seed` (SplitMix64's mix of both).
pub fn episode_seed(seed: u64, i: usize) -> u64 {
    mix(seed ^ (i as u64).wrapping_mul(SplitMix64::GAMMA))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Episode seeds are part of every pinned run: they must never change.
    #[test]
    fn episode_seeds_are_pinned() {
        let got: Vec<u64> = (0..3).map(|i| episode_seed(42, i)).collect();
        assert_eq!(
            got,
            [
                0xA759_EA27_D472_7622,
                0xBDD7_3226_2FEB_6E95,
                0xD963_9A00_6C85_ADB0
            ]
        );
    }

    #[test]
    fn results_come_in_order() {
        let mut got = Vec::new();
        ordered_map(
            50,
            3,
            |i| i * i,
            |i, v| -> Result<(), ()> {
                got.push((i, v));
                Ok(())
            },
        )
        .unwrap();
        assert_eq!(got, (0..50).map(|i| (i, i * i)).collect::<Vec<_>>());
        let r = ordered_map(50, 2, |i| i, |i, _| if i == 5 { Err(i) } else { Ok(()) });
        assert_eq!(r, Err(5));
    }
}
