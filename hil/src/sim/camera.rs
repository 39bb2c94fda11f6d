//! The simulated top-down depth camera (a RealSense D455 at reduced resolution): ray casting
//! against the scene's shapes, the D455's depth noise, dropout at depth edges and in its stereo
//! shadow band, no return from clear water or through a container's mouth; then the host's own
//! preprocessing ([`avp_host::point_cloud`]): deprojection, base frame, workspace crop and exact
//! farthest-point sampling.
//!
//! Only the window of the image that can see the workspace box is rendered (a region of
//! interest with shifted principal point), which is what the crop keeps anyway.

use avp_host::point_cloud::{
    deproject_crop, farthest_point_indices, Cloud, Intrinsics, WorkspaceBox,
};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

use crate::sim::rng::SimRng;

/// A solid the camera can see.
#[derive(Debug, Clone, Copy)]
pub enum Shape {
    /// The table top: the plane z = `z` (returns everywhere).
    Table { z: f64 },
    /// An oriented box.
    Box {
        center: Vector3<f64>,
        half: Vector3<f64>,
        rotation: UnitQuaternion<f64>,
    },
    /// A closed frustum (a cylinder when the radii are equal) from `base` along `axis`.
    Solid {
        base: Vector3<f64>,
        axis: Vector3<f64>,
        r0: f64,
        r1: f64,
        height: f64,
    },
    /// An open container: outer wall `wall` thick around an inner frustum; rays into its mouth
    /// give no return (clear water and the glossy inner wall give the D455 no valid depth).
    Vessel {
        base: Vector3<f64>,
        r0: f64,
        r1: f64,
        height: f64,
        wall: f64,
    },
}

/// What a ray hits first.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Hit {
    Surface(f64),
    NoReturn(f64),
}

impl Hit {
    fn t(&self) -> f64 {
        match *self {
            Hit::Surface(t) | Hit::NoReturn(t) => t,
        }
    }
}

impl Shape {
    fn intersect(&self, o: &Vector3<f64>, d: &Vector3<f64>) -> Option<Hit> {
        match *self {
            Shape::Table { z } => {
                if d.z.abs() < 1e-12 {
                    return None;
                }
                let t = (z - o.z) / d.z;
                (t > 0.0).then_some(Hit::Surface(t))
            }
            Shape::Box {
                center,
                half,
                rotation,
            } => {
                let inv = rotation.inverse();
                let lo = inv * (o - center);
                let ld = inv * d;
                slab(&lo, &ld, &half).map(Hit::Surface)
            }
            Shape::Solid {
                base,
                axis,
                r0,
                r1,
                height,
            } => frustum_hit(o, d, &base, &axis, r0, r1, height, true).map(Hit::Surface),
            Shape::Vessel {
                base,
                r0,
                r1,
                height,
                wall,
            } => {
                let axis = Vector3::z();
                let outer = frustum_hit(o, d, &base, &axis, r0 + wall, r1 + wall, height, false);
                // The top: the rim annulus returns, the mouth inside it does not.
                let t_rim = if d.z.abs() > 1e-12 {
                    (base.z + height - o.z) / d.z
                } else {
                    -1.0
                };
                let top = (t_rim > 0.0).then(|| o + d * t_rim - base).and_then(|p| {
                    let r2 = p.x * p.x + p.y * p.y;
                    if r2 <= r1 * r1 {
                        Some(Hit::NoReturn(t_rim))
                    } else if r2 <= (r1 + wall) * (r1 + wall) {
                        Some(Hit::Surface(t_rim))
                    } else {
                        None
                    }
                });
                match (outer.map(Hit::Surface), top) {
                    (Some(a), Some(b)) => Some(if a.t() <= b.t() { a } else { b }),
                    (a, b) => a.or(b),
                }
            }
        }
    }
}

/// Ray–box intersection in the box frame (slab method); the entry distance.
fn slab(o: &Vector3<f64>, d: &Vector3<f64>, half: &Vector3<f64>) -> Option<f64> {
    let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
    for a in 0..3 {
        if d[a].abs() < 1e-12 {
            if o[a].abs() > half[a] {
                return None;
            }
            continue;
        }
        let (mut ta, mut tb) = ((-half[a] - o[a]) / d[a], (half[a] - o[a]) / d[a]);
        if ta > tb {
            std::mem::swap(&mut ta, &mut tb);
        }
        t0 = t0.max(ta);
        t1 = t1.min(tb);
        if t0 > t1 {
            return None;
        }
    }
    (t0 > 0.0).then_some(t0)
}

/// Ray–frustum intersection: side wall between s = 0 and s = height (radius r0 → r1) and, when
/// `caps`, the top disc; the bottom is on the table and never seen from above.
#[allow(clippy::too_many_arguments)]
fn frustum_hit(
    o: &Vector3<f64>,
    d: &Vector3<f64>,
    base: &Vector3<f64>,
    axis: &Vector3<f64>,
    r0: f64,
    r1: f64,
    height: f64,
    caps: bool,
) -> Option<f64> {
    let k = (r1 - r0) / height;
    let w = o - base;
    let (ws, ds) = (w.dot(axis), d.dot(axis));
    let (wp, dp) = (w - axis * ws, d - axis * ds);
    // |wp + t dp|² = (r0 + k (ws + t ds))²
    let (rw, rd) = (r0 + k * ws, k * ds);
    let a = dp.dot(&dp) - rd * rd;
    let b = 2.0 * (wp.dot(&dp) - rw * rd);
    let c = wp.dot(&wp) - rw * rw;
    let mut best = f64::INFINITY;
    if a.abs() > 1e-14 {
        let disc = b * b - 4.0 * a * c;
        if disc >= 0.0 {
            let sq = disc.sqrt();
            for t in [(-b - sq) / (2.0 * a), (-b + sq) / (2.0 * a)] {
                let s = ws + t * ds;
                if t > 0.0 && (0.0..=height).contains(&s) && r0 + k * s >= 0.0 && t < best {
                    best = t;
                }
            }
        }
    }
    if caps && ds.abs() > 1e-12 {
        let t = (height - ws) / ds;
        let p = wp + dp * t;
        if t > 0.0 && p.dot(&p) <= r1 * r1 && t < best {
            best = t;
        }
    }
    best.is_finite().then_some(best)
}

/// A quick reject: the bounding sphere of a shape.
fn bounding_sphere(s: &Shape) -> Option<(Vector3<f64>, f64)> {
    match *s {
        Shape::Table { .. } => None,
        Shape::Box { center, half, .. } => Some((center, half.norm())),
        Shape::Solid {
            base,
            axis,
            r0,
            r1,
            height,
        } => Some((
            base + axis * (height / 2.0),
            (height / 2.0).hypot(r0.max(r1)),
        )),
        Shape::Vessel {
            base,
            r0,
            r1,
            height,
            wall,
        } => Some((
            base + Vector3::z() * (height / 2.0),
            (height / 2.0).hypot(r0.max(r1) + wall),
        )),
    }
}

/// The D455's depth noise and dropout.
#[derive(Debug, Clone, Copy)]
pub struct DepthNoise {
    /// σ(z) = `sigma0` + `sigma2` · z² (m).
    pub sigma0: f64,
    pub sigma2: f64,
    /// Depth step (m): the D455 reports millimetres.
    pub quantum: f64,
    /// Probability that a pixel at a depth edge (a jump above `edge_jump`) is dropped.
    pub edge_dropout: f64,
    pub edge_jump: f64,
    /// Stereo baseline (m): background just left of a nearer object is seen by one imager
    /// only, over f·B·(1/z_near − 1/z_far) pixels, and dropped with `shadow_dropout`.
    pub baseline: f64,
    pub shadow_dropout: f64,
    /// Probability of a random invalid pixel.
    pub random_dropout: f64,
    /// Width of the invalid band on the left of the full image (stereo shadow), in pixels of
    /// the full-resolution 1280-wide image.
    pub shadow_band_px: u32,
}

impl DepthNoise {
    /// The D455 at about 1 m: σ ≈ 2.5 mm, 1 mm steps.
    pub const D455: DepthNoise = DepthNoise {
        sigma0: 5e-4,
        sigma2: 2e-3,
        quantum: 1e-3,
        edge_dropout: 0.2,
        edge_jump: 0.02,
        baseline: 0.095,
        shadow_dropout: 0.9,
        random_dropout: 0.01,
        shadow_band_px: 64,
    };
}

/// The camera: intrinsics of the full (downscaled) image, pose, noise, and the rendered window.
#[derive(Debug, Clone)]
pub struct Camera {
    full: Intrinsics,
    /// Window (u0, v0, width, height) of the full image that is rendered.
    roi: (u32, u32, u32, u32),
    cam_to_base: Isometry3<f64>,
    noise: DepthNoise,
    downscale: u32,
    workspace: WorkspaceBox,
    rng: SimRng,
}

/// Downscale of the simulated D455 relative to 1280×720 (4 → 320×180, about 6 mm per pixel on
/// the table at 1 m).
pub const DOWNSCALE: u32 = 4;

/// Where the camera is: 1.0 m above the table at (0.50, 0.0), looking straight down, image x
/// along base x and image y along −base y.
pub fn default_extrinsics() -> Isometry3<f64> {
    let rot = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
    Isometry3::from_parts(Translation3::new(0.50, 0.0, 1.0), rot)
}

impl Camera {
    /// A D455-like camera looking at `workspace`, with noise drawn from `rng`.
    pub fn new(workspace: WorkspaceBox, rng: SimRng) -> Self {
        Self::with_downscale(workspace, rng, DOWNSCALE)
    }

    /// The same camera at 1/`downscale` of 1280×720 (1 = the full D455 frame).
    pub fn with_downscale(workspace: WorkspaceBox, rng: SimRng, downscale: u32) -> Self {
        let full = Intrinsics::d455_1280x720().downscaled(downscale.max(1));
        let cam_to_base = default_extrinsics();
        let roi = roi_of(&full, &cam_to_base, &workspace);
        Self {
            full,
            roi,
            cam_to_base,
            noise: DepthNoise::D455,
            downscale: downscale.max(1),
            workspace,
            rng,
        }
    }

    /// Intrinsics of the rendered window (principal point shifted by the window's origin).
    pub fn roi_intrinsics(&self) -> Intrinsics {
        let (u0, v0, w, h) = self.roi;
        Intrinsics {
            width: w,
            height: h,
            cx: self.full.cx - u0 as f32,
            cy: self.full.cy - v0 as f32,
            ..self.full
        }
    }

    /// The camera pose in the base frame.
    pub fn extrinsics(&self) -> Isometry3<f64> {
        self.cam_to_base
    }

    /// The workspace box the clouds are cropped to.
    pub fn workspace(&self) -> WorkspaceBox {
        self.workspace
    }

    /// Renders a depth image of the window (m along the optical axis; 0 = no return).
    pub fn render(&mut self, shapes: &[Shape]) -> Vec<f32> {
        let intr = self.roi_intrinsics();
        let (w, h) = (intr.width as usize, intr.height as usize);
        let origin = self.cam_to_base.translation.vector;
        let rot = self.cam_to_base.rotation;
        let spheres: Vec<_> = shapes.iter().map(bounding_sphere).collect();
        let mut depth = vec![0.0f32; w * h];
        for v in 0..h {
            for u in 0..w {
                let r = intr.ray(u as u32, v as u32);
                let d_cam = Vector3::new(r[0] as f64, r[1] as f64, 1.0);
                let d = rot * d_cam;
                let mut best: Option<Hit> = None;
                for (s, sphere) in shapes.iter().zip(&spheres) {
                    if let Some((c, rad)) = sphere {
                        if !ray_near_sphere(&origin, &d, c, *rad) {
                            continue;
                        }
                    }
                    if let Some(hit) = s.intersect(&origin, &d) {
                        if best.is_none_or(|b| hit.t() < b.t()) {
                            best = Some(hit);
                        }
                    }
                }
                // With d_cam.z = 1 the ray parameter is the depth along the optical axis.
                if let Some(Hit::Surface(t)) = best {
                    depth[v * w + u] = t as f32;
                }
            }
        }
        self.apply_noise(&mut depth, w, h);
        depth
    }

    fn apply_noise(&mut self, depth: &mut [f32], w: usize, h: usize) {
        let n = self.noise;
        let clean = depth.to_vec();
        let band = (n.shadow_band_px / self.downscale).saturating_sub(self.roi.0) as usize;
        let fb = self.full.fx as f64 * n.baseline;
        for v in 0..h {
            for u in 0..w {
                let i = v * w + u;
                let z = clean[i] as f64;
                if z <= 0.0 {
                    continue;
                }
                let r = &mut self.rng;
                let shadowed = stereo_shadow(&clean[i..v * w + w], z, fb, n.edge_jump);
                let edge = [
                    (u > 0).then(|| i - 1),
                    (u + 1 < w).then(|| i + 1),
                    (v > 0).then(|| i - w),
                    (v + 1 < h).then(|| i + w),
                ]
                .into_iter()
                .flatten()
                .any(|j| (clean[j] as f64 - z).abs() > n.edge_jump);
                let drop = u < band
                    || (shadowed && r.chance(n.shadow_dropout))
                    || (edge && r.chance(n.edge_dropout))
                    || r.chance(n.random_dropout);
                if drop {
                    depth[i] = 0.0;
                    continue;
                }
                let noisy = z + r.normal() * (n.sigma0 + n.sigma2 * z * z);
                depth[i] = ((noisy / n.quantum).round() * n.quantum) as f32;
            }
        }
    }

    /// Renders the scene and runs the host's preprocessing: `n_points` points in the base frame.
    /// An empty crop (nothing in view) gives points at the workspace centre.
    pub fn point_cloud(&mut self, shapes: &[Shape], n_points: usize) -> Vec<[f32; 3]> {
        let depth = self.render(shapes);
        let intr = self.roi_intrinsics();
        let iso: Isometry3<f32> = self.cam_to_base.cast();
        let cloud = deproject_crop(&depth, &intr, &iso, &self.workspace).unwrap_or_default();
        sample_or_centre(&cloud, n_points, &self.workspace)
    }
}

fn sample_or_centre(cloud: &Cloud, n_points: usize, ws: &WorkspaceBox) -> Vec<[f32; 3]> {
    if cloud.is_empty() {
        let c = [0, 1, 2].map(|a| (ws.min[a] + ws.max[a]) / 2.0);
        return vec![c; n_points];
    }
    cloud.gather(&farthest_point_indices(cloud, n_points))
}

/// True when the pixel at `row[0]` (depth `z`) lies in the stereo shadow of a nearer surface to
/// its right.
fn stereo_shadow(row: &[f32], z: f64, fb: f64, jump: f64) -> bool {
    for (k, &zf) in row.iter().enumerate().skip(1).take(8) {
        let zf = zf as f64;
        if zf > 0.0 && z - zf > jump {
            return (k as f64) <= fb * (1.0 / zf - 1.0 / z);
        }
    }
    false
}

fn ray_near_sphere(o: &Vector3<f64>, d: &Vector3<f64>, c: &Vector3<f64>, r: f64) -> bool {
    let oc = c - o;
    let t = oc.dot(d) / d.dot(d);
    let closest = o + d * t - c;
    closest.norm_squared() <= r * r
}

/// The pixel window of the full image that sees the workspace box (its corners projected).
fn roi_of(
    intr: &Intrinsics,
    cam_to_base: &Isometry3<f64>,
    ws: &WorkspaceBox,
) -> (u32, u32, u32, u32) {
    let base_to_cam = cam_to_base.inverse();
    let (mut u_lo, mut u_hi, mut v_lo, mut v_hi) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for i in 0..8 {
        let c = [0, 1, 2].map(|a| if i >> a & 1 == 0 { ws.min[a] } else { ws.max[a] } as f64);
        let p = base_to_cam * Point3::new(c[0], c[1], c[2]);
        if p.z <= 1e-6 {
            return (0, 0, intr.width, intr.height);
        }
        let u = intr.fx as f64 * p.x / p.z + intr.cx as f64;
        let v = intr.fy as f64 * p.y / p.z + intr.cy as f64;
        (u_lo, u_hi, v_lo, v_hi) = (u_lo.min(u), u_hi.max(u), v_lo.min(v), v_hi.max(v));
    }
    let clamp = |x: f64, hi: u32| (x.max(0.0) as u32).min(hi);
    let (u0, v0) = (
        clamp(u_lo.floor() - 1.0, intr.width),
        clamp(v_lo.floor() - 1.0, intr.height),
    );
    let (u1, v1) = (
        clamp(u_hi.ceil() + 2.0, intr.width),
        clamp(v_hi.ceil() + 2.0, intr.height),
    );
    (
        u0,
        v0,
        u1.saturating_sub(u0).max(1),
        v1.saturating_sub(v0).max(1),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ws() -> WorkspaceBox {
        WorkspaceBox {
            min: [0.35, -0.15, -0.01],
            max: [0.75, 0.15, 0.40],
        }
    }

    #[test]
    fn sees_table_and_box_but_not_into_a_cup() {
        let mut cam = Camera::new(ws(), SimRng::new(1));
        let cup = Shape::Vessel {
            base: Vector3::new(0.55, 0.0, 0.0),
            r0: 0.036,
            r1: 0.036,
            height: 0.11,
            wall: 0.003,
        };
        let shapes = [Shape::Table { z: 0.0 }, cup];
        let pts = cam.point_cloud(&shapes, 512);
        assert_eq!(pts.len(), 512);
        // Nothing is seen inside the mouth, the rim is seen at its height.
        let inside = pts
            .iter()
            .filter(|p| (p[0] - 0.55).hypot(p[1]) < 0.03)
            .count();
        assert_eq!(inside, 0);
        assert!(pts.iter().any(|p| (p[2] - 0.11).abs() < 0.01));
        for p in &pts {
            assert!(ws().contains(*p));
        }
    }

    #[test]
    fn frustum_side_hit() {
        let o = Vector3::new(0.0, 0.0, 0.05);
        let d = Vector3::new(1.0, 0.0, 0.0);
        let t = frustum_hit(
            &o,
            &d,
            &Vector3::new(0.5, 0.0, 0.0),
            &Vector3::z(),
            0.02,
            0.04,
            0.1,
            true,
        )
        .unwrap();
        assert!((t - 0.47).abs() < 1e-9, "{t}");
    }
}
