//! The reference trajectory through a chunk's actions: cubic Hermite between knots, with knot
//! velocities from central differences (see the method in [`super`]).

use nalgebra::{Matrix3, UnitQuaternion, Vector3};

use super::limits::Limits;
use super::rotation::{angular_rate, exp, left_jacobian, left_jacobian_inverse};

/// One knot: where the reference is at `t`, and how fast it moves there.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Knot {
    pub t: f64,
    pub p: Vector3<f64>,
    pub r: UnitQuaternion<f64>,
    pub g: f64,
    pub v: Vector3<f64>,
    pub w: Vector3<f64>,
    pub gv: f64,
}

impl Knot {
    /// A knot at rest.
    pub fn at(t: f64, p: Vector3<f64>, r: UnitQuaternion<f64>, g: f64) -> Self {
        Self {
            t,
            p,
            r,
            g,
            v: Vector3::zeros(),
            w: Vector3::zeros(),
            gv: 0.0,
        }
    }
}

/// The reference at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Sample {
    pub p: Vector3<f64>,
    pub v: Vector3<f64>,
    pub r: UnitQuaternion<f64>,
    pub w: Vector3<f64>,
    pub g: f64,
    pub gv: f64,
}

/// Per-segment orientation data, precomputed: the rotation vector from knot k to k + 1 and
/// the end tangent in knot k's chart.
#[derive(Debug, Clone, Copy)]
struct Segment {
    delta: Vector3<f64>,
    m1: Vector3<f64>,
}

/// A reference through knots with strictly increasing times.
#[derive(Debug, Clone)]
pub(crate) struct Reference {
    knots: Vec<Knot>,
    segments: Vec<Segment>,
}

impl Reference {
    /// Builds the reference: `start` keeps its velocities; the velocities of `knots` are set
    /// by central differences (the last one against `after` when given, else zero); every
    /// velocity is clamped to `speed_fraction` of the per-axis limits. Times must be strictly
    /// increasing from `start` through `knots` to `after`.
    pub fn new(
        start: Knot,
        knots: &[Knot],
        after: Option<&Knot>,
        limits: &Limits,
        speed_fraction: f64,
    ) -> Self {
        let mut all = Vec::with_capacity(knots.len() + 1);
        all.push(start);
        all.extend_from_slice(knots);
        let n = all.len();
        for k in 1..n {
            let prev = all[k - 1];
            let next = if k + 1 < n {
                Some(all[k + 1])
            } else {
                after.copied()
            };
            let knot = &mut all[k];
            match next {
                Some(next) => {
                    let dt = next.t - prev.t;
                    knot.v = (next.p - prev.p) / dt;
                    knot.w = angular_rate(&prev.r, &next.r, dt);
                    knot.gv = (next.g - prev.g) / dt;
                }
                None => {
                    knot.v = Vector3::zeros();
                    knot.w = Vector3::zeros();
                    knot.gv = 0.0;
                }
            }
        }
        let (vt, vr, vg) = (
            limits.translation.velocity * speed_fraction,
            limits.rotation.velocity * speed_fraction,
            limits.gripper.velocity * speed_fraction,
        );
        for knot in &mut all {
            knot.v = knot.v.map(|x| x.clamp(-vt, vt));
            knot.w = knot.w.map(|x| x.clamp(-vr, vr));
            knot.gv = knot.gv.clamp(-vg, vg);
        }
        let segments = all
            .windows(2)
            .map(|w| {
                let (a, b) = (&w[0], &w[1]);
                let delta = (b.r * a.r.inverse()).scaled_axis();
                let m1 = left_jacobian_inverse(&delta) * b.w * (b.t - a.t);
                Segment { delta, m1 }
            })
            .collect();
        Self {
            knots: all,
            segments,
        }
    }

    /// Time of the last knot: after it the reference stands still.
    pub fn end(&self) -> f64 {
        self.knots.last().map_or(f64::NEG_INFINITY, |k| k.t)
    }

    /// The reference at `t`: at rest at the first knot before it and at the last knot after it.
    pub fn sample(&self, t: f64) -> Sample {
        let first = &self.knots[0];
        let last = &self.knots[self.knots.len() - 1];
        if self.knots.len() == 1 || t <= first.t {
            return still(first);
        }
        if t >= last.t {
            return still(last);
        }
        // Knot times are strictly increasing: the segment is where t falls.
        let k = self.knots.partition_point(|knot| knot.t <= t) - 1;
        self.sample_segment(k, t)
    }

    fn sample_segment(&self, k: usize, t: f64) -> Sample {
        let (a, b) = (&self.knots[k], &self.knots[k + 1]);
        let seg = &self.segments[k];
        let span = b.t - a.t;
        let s = (t - a.t) / span;
        let (s2, s3) = (s * s, s * s * s);
        let (h00, h10, h01, h11) = (
            2.0 * s3 - 3.0 * s2 + 1.0,
            s3 - 2.0 * s2 + s,
            -2.0 * s3 + 3.0 * s2,
            s3 - s2,
        );
        let (d00, d10, d01, d11) = (
            6.0 * s2 - 6.0 * s,
            3.0 * s2 - 4.0 * s + 1.0,
            -6.0 * s2 + 6.0 * s,
            3.0 * s2 - 2.0 * s,
        );
        let p = a.p * h00 + a.v * (span * h10) + b.p * h01 + b.v * (span * h11);
        let v = (a.p * d00 + a.v * (span * d10) + b.p * d01 + b.v * (span * d11)) / span;
        let g = a.g * h00 + a.gv * span * h10 + b.g * h01 + b.gv * span * h11;
        let gv = (a.g * d00 + a.gv * span * d10 + b.g * d01 + b.gv * span * d11) / span;
        // Orientation: h(s) in knot k's chart, from 0 to `delta`.
        let m0 = a.w * span;
        let h = m0 * h10 + seg.delta * h01 + seg.m1 * h11;
        let hdot = (m0 * d10 + seg.delta * d01 + seg.m1 * d11) / span;
        let jl: Matrix3<f64> = left_jacobian(&h);
        Sample {
            p,
            v,
            r: exp(&h) * a.r,
            w: jl * hdot,
            g,
            gv,
        }
    }
}

fn still(k: &Knot) -> Sample {
    Sample {
        p: k.p,
        v: Vector3::zeros(),
        r: k.r,
        w: Vector3::zeros(),
        g: k.g,
        gv: 0.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn knot(t: f64, x: f64, yaw: f64) -> Knot {
        Knot::at(
            t,
            Vector3::new(x, 0.0, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
            x,
        )
    }

    #[test]
    fn passes_through_knots_with_central_difference_velocities() {
        let knots = [
            knot(0.1, 0.01, 0.1),
            knot(0.2, 0.02, 0.2),
            knot(0.3, 0.03, 0.3),
        ];
        let r = Reference::new(
            knot(0.0, 0.0, 0.0),
            &knots,
            Some(&knot(0.4, 0.04, 0.4)),
            &Limits::default(),
            1.0,
        );
        for k in &knots {
            let s = r.sample(k.t);
            assert!((s.p - k.p).norm() < 1e-12);
            assert!(s.r.angle_to(&k.r) < 1e-12);
        }
        let mid = r.sample(0.15);
        assert!((mid.v.x - 0.1).abs() < 1e-9, "{}", mid.v.x);
        assert!((mid.w.z - 1.0).abs() < 1e-9, "{}", mid.w.z);
        assert!((mid.r.angle() - 0.15).abs() < 1e-9);
        // After the end: still at the last knot.
        let end = r.sample(1.0);
        assert_eq!(end.v, Vector3::zeros());
        assert!((end.p.x - 0.03).abs() < 1e-12);
    }

    #[test]
    fn velocities_are_clamped() {
        let knots = [knot(0.001, 1.0, 0.0), knot(0.002, 2.0, 0.0)];
        let l = Limits::default();
        let r = Reference::new(knot(0.0, 0.0, 0.0), &knots, None, &l, 0.9);
        assert!(r
            .knots
            .iter()
            .all(|k| k.v.x.abs() <= 0.9 * l.translation.velocity + 1e-12));
    }
}
