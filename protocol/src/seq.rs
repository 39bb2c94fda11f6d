//! Loss accounting from frame sequence numbers.
//!
//! The edge numbers frames from 0 at boot, +1 per frame (wrapping at `u32::MAX`), and frames
//! it drops itself keep their number, so every missing number is a lost frame. Classification
//! of a new `seq` against the last accepted one (`last`), in modular u32 arithmetic:
//!
//! 1. `seq == last + 1`: in order.
//! 2. `seq == 0` (and neither the wrap from `u32::MAX` nor a repeat of 0): the edge
//!    rebooted. Restart.
//! 3. `seq` ahead by `d` ≤ 2³¹: `d − 1` frames lost. A link that was down for hours is still
//!    a gap: only a reboot moves numbers backwards.
//! 4. `seq` at most [`REORDER_WINDOW`] behind (or equal): a duplicate or late frame; it does
//!    not move `last`, and it does not un-count the loss already recorded for it.
//! 5. further behind: the edge rebooted and its first frames were lost. Restart.
//!
//! A restart counts no loss (the frames before and after a reboot are not one sequence) and
//! takes `seq` as the new `last`. Hosts do not reset the tracker on a Hello (they request one
//! after every reconnect, and the frames lost meanwhile must still count).
//!
//! These rules are for *counting* a stream that may restart. Commands to the robot use
//! [`CommandSeq`] instead, which has no restart class: within an authenticated session a
//! command is applied only when its number is greater than every number applied before, so a
//! delayed or captured-and-resent command can never move the arm back.

/// How far behind `last` a frame may be and still count as late or duplicate, not a restart.
pub const REORDER_WINDOW: u32 = 16;

/// Half the u32 circle: the largest forward distance read as a gap rather than backwards.
const HALF: u32 = 1 << 31;

/// What one observed sequence number meant.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SeqEvent {
    /// The first frame since construction or [`SeqTracker::reset`].
    First,
    /// Exactly the next number.
    InOrder,
    /// Ahead of the next number: `lost` frames never arrived.
    Gap {
        /// Frames missing between the previous frame and this one.
        lost: u32,
    },
    /// At or slightly behind the last number: a duplicate or a late (reordered) frame.
    Late,
    /// The edge restarted its numbering (reboot).
    Restart,
}

/// Totals over the tracker's life ([`SeqTracker::reset`] keeps them).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SeqCounters {
    /// Frames observed.
    pub received: u64,
    /// Frames inferred lost from gaps.
    pub lost: u64,
    /// Duplicate or late frames.
    pub late: u64,
    /// Restarts of the numbering.
    pub restarts: u64,
}

/// Observes [`crate::edge_link::FeatureFrame::seq`] values and counts losses; see the module
/// docs for the rules.
#[derive(Debug, Clone, Default)]
pub struct SeqTracker {
    last: Option<u32>,
    counters: SeqCounters,
}

impl SeqTracker {
    /// A tracker that has seen nothing.
    pub const fn new() -> Self {
        Self {
            last: None,
            counters: SeqCounters {
                received: 0,
                lost: 0,
                late: 0,
                restarts: 0,
            },
        }
    }

    /// Classifies `seq` and updates the counters.
    pub fn observe(&mut self, seq: u32) -> SeqEvent {
        self.counters.received += 1;
        let event = match self.last {
            None => SeqEvent::First,
            Some(last) => classify(last, seq),
        };
        match event {
            SeqEvent::Gap { lost } => self.counters.lost += u64::from(lost),
            SeqEvent::Late => self.counters.late += 1,
            SeqEvent::Restart => self.counters.restarts += 1,
            SeqEvent::First | SeqEvent::InOrder => {}
        }
        if event != SeqEvent::Late {
            self.last = Some(seq);
        }
        event
    }

    /// Forgets the last number (edge reboot announced, port reopened); counters stay.
    pub fn reset(&mut self) {
        self.last = None;
    }

    /// The last in-sequence number accepted, if any.
    pub fn last(&self) -> Option<u32> {
        self.last
    }

    /// Totals so far.
    pub fn counters(&self) -> &SeqCounters {
        &self.counters
    }
}

/// Command numbers within one session (host → NUC `Setpoint`, `Hold`, `Recover`, `Bye`):
/// the first is at least 1, each one applied must be strictly greater than the last applied,
/// and nothing wraps or restarts (a new session starts a new `CommandSeq`). An old or repeated
/// number is refused and counted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CommandSeq {
    last: u32,
    refused: u64,
}

impl CommandSeq {
    /// Nothing applied yet.
    pub const fn new() -> Self {
        Self {
            last: 0,
            refused: 0,
        }
    }

    /// Whether `seq` may be applied; records it if so, counts it if not.
    pub fn accept(&mut self, seq: u32) -> bool {
        if seq > self.last {
            self.last = seq;
            true
        } else {
            self.refused += 1;
            false
        }
    }

    /// The last number applied (0: none).
    pub fn last(&self) -> u32 {
        self.last
    }

    /// Numbers refused as old or repeated.
    pub fn refused(&self) -> u64 {
        self.refused
    }
}

fn classify(last: u32, seq: u32) -> SeqEvent {
    let ahead = seq.wrapping_sub(last);
    if ahead == 1 {
        SeqEvent::InOrder
    } else if seq == 0 && last != 0 {
        SeqEvent::Restart
    } else if ahead != 0 && ahead <= HALF {
        SeqEvent::Gap { lost: ahead - 1 }
    } else if last.wrapping_sub(seq) <= REORDER_WINDOW {
        SeqEvent::Late
    } else {
        SeqEvent::Restart
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(seqs: &[u32]) -> (SeqTracker, [SeqEvent; 8]) {
        let mut t = SeqTracker::new();
        let mut events = [SeqEvent::First; 8];
        for (e, &s) in events.iter_mut().zip(seqs) {
            *e = t.observe(s);
        }
        (t, events)
    }

    #[test]
    fn in_order_stream_counts_nothing_lost() {
        let (t, ev) = run(&[5, 6, 7, 8]);
        assert_eq!(
            ev[..4],
            [
                SeqEvent::First,
                SeqEvent::InOrder,
                SeqEvent::InOrder,
                SeqEvent::InOrder
            ]
        );
        assert_eq!(
            *t.counters(),
            SeqCounters {
                received: 4,
                ..Default::default()
            }
        );
    }

    #[test]
    fn gaps_count_the_missing_numbers() {
        let (t, ev) = run(&[10, 11, 15, 16, 20]);
        assert_eq!(ev[2], SeqEvent::Gap { lost: 3 });
        assert_eq!(ev[4], SeqEvent::Gap { lost: 3 });
        assert_eq!(t.counters().lost, 6);
        assert_eq!(t.last(), Some(20));
    }

    #[test]
    fn duplicates_and_late_frames_do_not_move_last() {
        let (t, ev) = run(&[10, 12, 11, 12, 13]);
        assert_eq!(ev[1], SeqEvent::Gap { lost: 1 });
        assert_eq!(ev[2], SeqEvent::Late);
        assert_eq!(ev[3], SeqEvent::Late);
        assert_eq!(ev[4], SeqEvent::InOrder);
        assert_eq!(t.counters().late, 2);
        assert_eq!(t.counters().lost, 1);
    }

    #[test]
    fn wrap_at_u32_max_is_in_order() {
        let (t, ev) = run(&[u32::MAX - 1, u32::MAX, 0, 1]);
        assert_eq!(ev[1..4], [SeqEvent::InOrder; 3]);
        assert_eq!(t.counters().restarts, 0);
    }

    #[test]
    fn seq_zero_is_a_reboot_even_just_after_boot() {
        let (t, ev) = run(&[0, 1, 2, 0, 1]);
        assert_eq!(ev[3], SeqEvent::Restart);
        assert_eq!(ev[4], SeqEvent::InOrder);
        assert_eq!(t.counters().restarts, 1);
        assert_eq!(t.counters().lost, 0);
    }

    #[test]
    fn big_backwards_jump_is_a_reboot_with_lost_first_frames() {
        let (t, ev) = run(&[50_000, 50_001, 3, 4]);
        assert_eq!(ev[2], SeqEvent::Restart);
        assert_eq!(ev[3], SeqEvent::InOrder);
        assert_eq!(t.counters().lost, 0);
    }

    #[test]
    fn long_outage_is_a_gap_not_a_restart() {
        let (t, ev) = run(&[100, 100 + 360_000]);
        assert_eq!(ev[1], SeqEvent::Gap { lost: 359_999 });
        assert_eq!(t.counters().restarts, 0);
    }

    #[test]
    fn commands_only_move_forward_even_far_back_or_across_the_wrap() {
        let mut c = CommandSeq::new();
        assert!(!c.accept(0), "0 is never a command number");
        assert!(c.accept(1) && c.accept(5) && c.accept(50_000));
        // A captured command from long ago is not a "restart": it is refused.
        assert!(!c.accept(3));
        assert!(!c.accept(50_000));
        assert!(!c.accept(49_999));
        assert!(c.accept(u32::MAX));
        assert!(!c.accept(0) && !c.accept(1), "no wrap");
        assert_eq!((c.last(), c.refused()), (u32::MAX, 6));
    }

    #[test]
    fn reset_starts_afresh_but_keeps_counters() {
        let mut t = SeqTracker::new();
        t.observe(7);
        t.observe(9);
        t.reset();
        assert_eq!(t.observe(3), SeqEvent::First);
        assert_eq!(t.counters().lost, 1);
        assert_eq!(t.counters().received, 3);
    }
}
