//! The baseline the smoother is measured against: chunks executed raw, by linear
//! interpolation of the actions at the streaming rate (slerp for orientation), no limits.
//! For benchmarks only; never drive a robot with it.

use nalgebra::{UnitQuaternion, Vector3};

use super::rotation::six_d_to_rotation;
use super::{Pose, Seconds, TimedActions};
use avp_protocol::layout::split_vec10;

/// Piecewise-linear execution of the executed actions, from where it is when a chunk arrives.
#[derive(Debug, Clone)]
pub struct RawExecutor {
    executed: usize,
    /// (time, position, orientation, closure), the first being the pose when the chunk arrived.
    knots: Vec<(f64, Vector3<f64>, UnitQuaternion<f64>, f64)>,
    last: Pose,
}

impl RawExecutor {
    /// At rest at `pose`; executes the first `executed` actions of each chunk.
    pub fn new(pose: Pose, executed: usize) -> Self {
        Self {
            executed,
            knots: Vec::new(),
            last: pose,
        }
    }

    /// Replaces the plan at time `now`; actions not after `now`, or with a degenerate
    /// rotation, are skipped.
    pub fn set_chunk(&mut self, now: Seconds, chunk: &TimedActions) {
        let pose = self.last;
        self.knots = vec![(now.0, pose.position, pose.orientation, pose.closure)];
        for timed in chunk.actions.iter().take(self.executed) {
            let (p, c1, c2, closure) = split_vec10(&timed.action);
            let Ok(r) = six_d_to_rotation(c1, c2) else {
                continue;
            };
            if timed.t.0 > self.knots.last().map_or(now.0, |k| k.0) {
                self.knots.push((timed.t.0, p, r, closure));
            }
        }
    }

    /// The interpolated pose and closure at `now` (the last knot's after the end).
    pub fn step(&mut self, now: Seconds) -> Pose {
        let t = now.0;
        if let Some(k) = self
            .knots
            .windows(2)
            .position(|w| t >= w[0].0 && t < w[1].0)
        {
            let (a, b) = (&self.knots[k], &self.knots[k + 1]);
            let s = (t - a.0) / (b.0 - a.0);
            let p = a.1 + (b.1 - a.1) * s;
            let r = a.2.slerp(&b.2, s);
            self.last = Pose::new(p, r, a.3 + (b.3 - a.3) * s);
        } else if let Some(end) = self.knots.last().filter(|k| t >= k.0) {
            self.last = Pose::new(end.1, end.2, end.3);
        }
        self.last
    }
}
