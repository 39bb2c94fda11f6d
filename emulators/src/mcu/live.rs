//! A live microphone: PCM that arrives while the bench runs (the simulated world's audio, in
//! real time), instead of a recording known up front.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};

use avp_edge::HOP_LEN;

/// Samples pushed by a producer (16 kHz mono) and taken by the MCU; cloning shares the stream.
/// The producer sets the pace: the MCU hears each sample once, as soon as it is pushed.
#[derive(Debug, Clone, Default)]
pub struct LivePcm {
    inner: Arc<Mutex<Inner>>,
}

#[derive(Debug, Default)]
struct Inner {
    samples: VecDeque<i16>,
    closed: bool,
}

impl LivePcm {
    /// An open, empty stream.
    pub fn new() -> Self {
        Self::default()
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Appends samples (ignored once closed).
    pub fn push(&self, samples: &[i16]) {
        let mut inner = self.lock();
        if !inner.closed {
            inner.samples.extend(samples.iter().copied());
        }
    }

    /// Ends the stream: the MCU finishes once it has taken what is left.
    pub fn close(&self) {
        self.lock().closed = true;
    }

    /// The next whole hop, if one has arrived.
    pub fn take_hop(&self) -> Option<[i16; HOP_LEN]> {
        let mut inner = self.lock();
        if inner.samples.len() < HOP_LEN {
            return None;
        }
        let mut hop = [0i16; HOP_LEN];
        for (h, s) in hop.iter_mut().zip(inner.samples.drain(..HOP_LEN)) {
            *h = s;
        }
        Some(hop)
    }

    /// Moves every sample that has arrived into `out`.
    pub fn drain_into(&self, out: &mut Vec<i16>) {
        out.extend(self.lock().samples.drain(..));
    }

    /// True once closed and fewer than a hop's samples are left (those are never heard).
    pub fn is_over(&self) -> bool {
        let inner = self.lock();
        inner.closed && inner.samples.len() < HOP_LEN
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hops_come_out_whole_and_in_order() {
        let live = LivePcm::new();
        let feed = live.clone();
        feed.push(&(0..HOP_LEN as i16 - 1).collect::<Vec<_>>());
        assert!(live.take_hop().is_none());
        feed.push(&[HOP_LEN as i16 - 1, 7]);
        let hop = live.take_hop().unwrap();
        assert_eq!(hop[0], 0);
        assert_eq!(hop[HOP_LEN - 1], HOP_LEN as i16 - 1);
        assert!(!live.is_over());
        feed.close();
        feed.push(&[1; HOP_LEN]);
        assert!(live.is_over());
    }
}
