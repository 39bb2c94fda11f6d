//! The bounded ring of recent frames the policy reads: the last second (100 frames).

use super::session::FrameRecord;
use std::collections::VecDeque;

/// Frames the policy's audio window covers (1 s of 10 ms hops).
pub const WINDOW_FRAMES: usize = 100;

/// A frame with its host time.
#[derive(Debug, Clone, PartialEq)]
pub struct TimedFrame {
    /// Host time of the frame's first sample, µs: the clock mapping of its edge time, never
    /// later than `t_rx_us` (an edge clock that runs ahead cannot stamp the future).
    pub t_host_us: u64,
    /// Host time the frame was read, µs: what the audio watchdog goes by.
    pub t_rx_us: u64,
    /// The frame.
    pub frame: FrameRecord,
}

/// The most recent frames, oldest first; pushing into a full ring drops the oldest.
#[derive(Debug, Clone)]
pub struct FrameRing {
    frames: VecDeque<TimedFrame>,
    capacity: usize,
}

impl Default for FrameRing {
    fn default() -> Self {
        Self::new(WINDOW_FRAMES)
    }
}

impl FrameRing {
    /// A ring holding at most `capacity` frames.
    pub fn new(capacity: usize) -> Self {
        Self {
            // A large ring (a recorder's) grows as frames come, not all at once.
            frames: VecDeque::with_capacity(capacity.min(WINDOW_FRAMES)),
            capacity: capacity.max(1),
        }
    }

    /// Adds the newest frame.
    pub fn push(&mut self, frame: TimedFrame) {
        if self.frames.len() == self.capacity {
            self.frames.pop_front();
        }
        self.frames.push_back(frame);
    }

    /// Frames held.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// The newest frame.
    pub fn latest(&self) -> Option<&TimedFrame> {
        self.frames.back()
    }

    /// Frames whose host time is at most `t_host_us`, the newest `n` of them, oldest first.
    pub fn window_until(&self, t_host_us: u64, n: usize) -> Vec<&TimedFrame> {
        let end = self.frames.partition_point(|f| f.t_host_us <= t_host_us);
        self.frames.range(end.saturating_sub(n)..end).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(seq: u32) -> TimedFrame {
        TimedFrame {
            t_host_us: u64::from(seq) * 10_000,
            t_rx_us: u64::from(seq) * 10_000,
            frame: FrameRecord {
                seq,
                t_edge_us: 0,
                mel_q: [0; 64],
                mel_db: [0.0; 64],
                onset_strength: 0.0,
                onset_us: None,
                dsp_epoch: 0,
            },
        }
    }

    #[test]
    fn keeps_the_last_second_only() {
        let mut ring = FrameRing::default();
        for seq in 0..250 {
            ring.push(frame(seq));
        }
        assert_eq!(ring.len(), WINDOW_FRAMES);
        assert_eq!(ring.latest().unwrap().frame.seq, 249);
        let w = ring.window_until(2_000_000, 10);
        assert_eq!(
            w.iter().map(|f| f.frame.seq).collect::<Vec<_>>(),
            (191..=200).collect::<Vec<_>>()
        );
        assert!(
            ring.window_until(0, 10).is_empty(),
            "nothing that old is kept"
        );
    }
}
