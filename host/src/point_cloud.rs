//! Point clouds from a top-down depth camera, as the policy sees them: deprojection with the
//! camera's intrinsics, extrinsics to the robot base frame, a crop to the workspace box, and
//! **exact** farthest-point sampling (FPS) down to N points.
//!
//! The same code runs on a real D455 frame (1280×720) and on the simulator's smaller frames, so
//! that a simulated dataset holds what the robot would see.
//!
//! # Farthest-point sampling
//! The textbook algorithm ([`farthest_point_indices_reference`]): start from index
//! [`FPS_FIRST_INDEX`] (0, the first cropped point in row-major pixel order); keep for every point
//! the squared distance `d[i]` to the nearest chosen point (initially +∞); after each choice `c`,
//! `d[i] = min(d[i], |p_i − p_c|²)` and the next choice is the *first* index with the largest
//! `d`. Squared distances are f32, computed as `dx·dx + dy·dy + dz·dz` (no fused multiply-add),
//! in this order, everywhere.
//!
//! [`farthest_point_indices`] returns exactly the same indices, faster: points are counting-sorted
//! into the cells of a uniform grid (stable, so a cell keeps the original order) and each cell
//! keeps its tight bounding box and its largest `d`. A cell whose box lies farther from the new
//! choice than its largest `d` cannot change and is skipped (with a safety margin for rounding);
//! the others are updated with a SIMD-friendly loop. The winner is the largest `d`, ties going to
//! the smallest original index, as in the textbook loop.
//!
//! When the cloud has fewer than `k` points, the choices run on as the textbook loop does: every
//! `d` is then 0, so index 0 ([`FPS_FIRST_INDEX`]) is chosen again for every remaining slot.

use nalgebra::{Isometry3, Point3};

/// The index the farthest-point sampling starts from.
pub const FPS_FIRST_INDEX: usize = 0;

/// Errors of the point-cloud preprocessing.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PointCloudError {
    /// The depth image does not have width × height pixels.
    #[error("depth image has {got} pixels, the intrinsics say {want}")]
    DepthSize { got: usize, want: usize },
    /// Nothing was left after the workspace crop, so there is nothing to sample.
    #[error("no depth point inside the workspace box")]
    EmptyCloud,
    /// Zero points were asked for.
    #[error("asked for 0 points")]
    ZeroPoints,
}

/// Pinhole intrinsics of a depth image (pixels).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

impl Intrinsics {
    /// A RealSense D455 depth stream at 1280×720 (87° × 58° field of view).
    pub fn d455_1280x720() -> Self {
        let fx = 640.0 / (87.0f32.to_radians() / 2.0).tan();
        let fy = 360.0 / (58.0f32.to_radians() / 2.0).tan();
        Self {
            width: 1280,
            height: 720,
            fx,
            fy,
            cx: 639.5,
            cy: 359.5,
        }
    }

    /// The same camera at `1/factor` of the resolution (e.g. 8 → 160×90).
    pub fn downscaled(&self, factor: u32) -> Self {
        let f = factor as f32;
        Self {
            width: self.width / factor,
            height: self.height / factor,
            fx: self.fx / f,
            fy: self.fy / f,
            cx: (self.cx + 0.5) / f - 0.5,
            cy: (self.cy + 0.5) / f - 0.5,
        }
    }

    /// Number of pixels.
    pub fn len(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// True for a 0×0 image.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The unit-depth ray (x/z, y/z, 1) through pixel (u, v) in the camera frame
    /// (x right, y down, z forward).
    pub fn ray(&self, u: u32, v: u32) -> [f32; 3] {
        [
            (u as f32 - self.cx) / self.fx,
            (v as f32 - self.cy) / self.fy,
            1.0,
        ]
    }
}

/// An axis-aligned box in the robot base frame (m); points outside are cropped.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorkspaceBox {
    pub min: [f32; 3],
    pub max: [f32; 3],
}

impl WorkspaceBox {
    /// True when `p` lies inside the box (bounds included).
    pub fn contains(&self, p: [f32; 3]) -> bool {
        (0..3).all(|a| p[a] >= self.min[a] && p[a] <= self.max[a])
    }
}

/// A point cloud in structure-of-arrays form (m).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Cloud {
    pub x: Vec<f32>,
    pub y: Vec<f32>,
    pub z: Vec<f32>,
}

impl Cloud {
    /// An empty cloud with room for `n` points.
    pub fn with_capacity(n: usize) -> Self {
        Self {
            x: Vec::with_capacity(n),
            y: Vec::with_capacity(n),
            z: Vec::with_capacity(n),
        }
    }

    /// Builds a cloud from points.
    pub fn from_points(points: &[[f32; 3]]) -> Self {
        let mut c = Self::with_capacity(points.len());
        for &p in points {
            c.push(p);
        }
        c
    }

    /// Appends a point.
    pub fn push(&mut self, p: [f32; 3]) {
        self.x.push(p[0]);
        self.y.push(p[1]);
        self.z.push(p[2]);
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.x.len()
    }

    /// True when there is no point.
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }

    /// Point `i`.
    pub fn point(&self, i: usize) -> [f32; 3] {
        [self.x[i], self.y[i], self.z[i]]
    }

    /// The points at `indices`, in that order.
    pub fn gather(&self, indices: &[usize]) -> Vec<[f32; 3]> {
        indices.iter().map(|&i| self.point(i)).collect()
    }
}

/// Deprojects a depth image (metres along the optical axis, row-major; 0 or non-finite = no
/// return), moves the points to the base frame with `cam_to_base` and keeps those inside `ws`.
pub fn deproject_crop(
    depth_m: &[f32],
    intr: &Intrinsics,
    cam_to_base: &Isometry3<f32>,
    ws: &WorkspaceBox,
) -> Result<Cloud, PointCloudError> {
    if depth_m.len() != intr.len() {
        return Err(PointCloudError::DepthSize {
            got: depth_m.len(),
            want: intr.len(),
        });
    }
    let mut cloud = Cloud::with_capacity(depth_m.len() / 4);
    let w = intr.width as usize;
    for (v, row) in depth_m.chunks_exact(w.max(1)).enumerate() {
        let ry = (v as f32 - intr.cy) / intr.fy;
        for (u, &z) in row.iter().enumerate() {
            if !(z.is_finite() && z > 0.0) {
                continue;
            }
            let rx = (u as f32 - intr.cx) / intr.fx;
            let p = cam_to_base * Point3::new(rx * z, ry * z, z);
            let p = [p.x, p.y, p.z];
            if ws.contains(p) {
                cloud.push(p);
            }
        }
    }
    Ok(cloud)
}

/// The whole preprocessing of one depth frame: deproject, crop, farthest-point sample.
#[derive(Debug, Clone)]
pub struct Preprocessor {
    pub intrinsics: Intrinsics,
    pub cam_to_base: Isometry3<f32>,
    pub workspace: WorkspaceBox,
    /// Points per cloud (N; 1024 in the reference configurations).
    pub n_points: usize,
}

impl Preprocessor {
    /// `n_points` points (base frame, m) from one depth frame.
    pub fn process(&self, depth_m: &[f32]) -> Result<Vec<[f32; 3]>, PointCloudError> {
        if self.n_points == 0 {
            return Err(PointCloudError::ZeroPoints);
        }
        let cloud = deproject_crop(
            depth_m,
            &self.intrinsics,
            &self.cam_to_base,
            &self.workspace,
        )?;
        if cloud.is_empty() {
            return Err(PointCloudError::EmptyCloud);
        }
        let idx = farthest_point_indices(&cloud, self.n_points);
        Ok(cloud.gather(&idx))
    }
}

/// The squared distance used everywhere in the sampling (kept in one place so that every
/// implementation rounds identically).
#[inline(always)]
fn dist2(x: f32, y: f32, z: f32, c: [f32; 3]) -> f32 {
    let dx = x - c[0];
    let dy = y - c[1];
    let dz = z - c[2];
    dx * dx + dy * dy + dz * dz
}

/// The textbook O(N·K) farthest-point sampling (the definition the fast one is tested against).
pub fn farthest_point_indices_reference(cloud: &Cloud, k: usize) -> Vec<usize> {
    let n = cloud.len();
    if n == 0 || k == 0 {
        return Vec::new();
    }
    let mut d = vec![f32::INFINITY; n];
    let mut out = Vec::with_capacity(k);
    let mut last = FPS_FIRST_INDEX;
    out.push(last);
    while out.len() < k {
        let c = cloud.point(last);
        let mut best = 0usize;
        let mut best_d = f32::NEG_INFINITY;
        for (i, di) in d.iter_mut().enumerate().take(n) {
            let nd = dist2(cloud.x[i], cloud.y[i], cloud.z[i], c);
            if nd < *di {
                *di = nd;
            }
            if *di > best_d {
                best_d = *di;
                best = i;
            }
        }
        last = best;
        out.push(last);
    }
    out
}

/// Exact farthest-point sampling: the same indices as [`farthest_point_indices_reference`], on
/// the calling thread (`avp-hil bench fps` measures it; the README's Figures give the time).
pub fn farthest_point_indices(cloud: &Cloud, k: usize) -> Vec<usize> {
    let n = cloud.len();
    if n == 0 || k == 0 {
        return Vec::new();
    }
    let mut grid = Grid::build(cloud);
    let mut out = Vec::with_capacity(k);
    let mut last = FPS_FIRST_INDEX;
    out.push(last);
    while out.len() < k {
        grid.update(cloud.point(last));
        last = grid.argmax();
        out.push(last);
    }
    out
}

/// One grid cell: a run of the sorted arrays with its tight box and its largest `d`.
#[derive(Debug, Clone, Copy)]
struct Cell {
    start: usize,
    end: usize,
    lo: [f32; 3],
    hi: [f32; 3],
    /// Largest `d` in the cell and the original index of its first occurrence.
    max_d: f32,
    arg: usize,
}

impl Cell {
    /// A lower bound of the squared distance from `c` to any point of the cell.
    #[inline]
    fn lower_bound(&self, c: [f32; 3]) -> f32 {
        let mut s = 0.0f32;
        for ((&ca, &lo), &hi) in c.iter().zip(&self.lo).zip(&self.hi) {
            let e = if ca < lo {
                lo - ca
            } else if ca > hi {
                ca - hi
            } else {
                0.0
            };
            s += e * e;
        }
        s
    }
}

/// Points counting-sorted into grid cells (SoA, original order kept inside each cell).
struct Grid {
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    d: Vec<f32>,
    orig: Vec<u32>,
    cells: Vec<Cell>,
}

/// Points per non-empty cell the grid aims at (a compromise between the per-cell test, done for
/// every cell at every step, and the points updated in cells that cannot be skipped).
const TARGET_PER_CELL: f32 = 768.0;

impl Grid {
    fn build(cloud: &Cloud) -> Self {
        let n = cloud.len();
        let (lo, hi) = bounds(cloud);
        let dims = grid_dims(lo, hi, n);
        let cell_of = |i: usize| -> usize {
            let p = cloud.point(i);
            let mut c = 0usize;
            for a in 0..3 {
                let ext = hi[a] - lo[a];
                let q = if ext > 0.0 {
                    ((p[a] - lo[a]) / ext * dims[a] as f32) as usize
                } else {
                    0
                };
                c = c * dims[a] + q.min(dims[a] - 1);
            }
            c
        };
        let n_cells = dims[0] * dims[1] * dims[2];
        let mut counts = vec![0u32; n_cells + 1];
        let ids: Vec<u32> = (0..n).map(|i| cell_of(i) as u32).collect();
        for &c in &ids {
            counts[c as usize + 1] += 1;
        }
        for i in 0..n_cells {
            counts[i + 1] += counts[i];
        }
        let starts = counts.clone();
        let mut fill = counts;
        let mut orig = vec![0u32; n];
        for (i, &c) in ids.iter().enumerate() {
            let slot = &mut fill[c as usize];
            orig[*slot as usize] = i as u32;
            *slot += 1;
        }
        let x: Vec<f32> = orig.iter().map(|&i| cloud.x[i as usize]).collect();
        let y: Vec<f32> = orig.iter().map(|&i| cloud.y[i as usize]).collect();
        let z: Vec<f32> = orig.iter().map(|&i| cloud.z[i as usize]).collect();
        let mut cells = Vec::new();
        for c in 0..n_cells {
            let (s, e) = (starts[c] as usize, starts[c + 1] as usize);
            if s == e {
                continue;
            }
            let mut cl = [f32::INFINITY; 3];
            let mut ch = [f32::NEG_INFINITY; 3];
            for j in s..e {
                for (a, v) in [x[j], y[j], z[j]].into_iter().enumerate() {
                    cl[a] = cl[a].min(v);
                    ch[a] = ch[a].max(v);
                }
            }
            let arg = orig[s] as usize;
            cells.push(Cell {
                start: s,
                end: e,
                lo: cl,
                hi: ch,
                max_d: f32::INFINITY,
                arg,
            });
        }
        Self {
            x,
            y,
            z,
            d: vec![f32::INFINITY; n],
            orig,
            cells,
        }
    }

    /// Updates every cell for a new choice `c`.
    fn update(&mut self, c: [f32; 3]) {
        let Grid {
            x,
            y,
            z,
            d,
            orig,
            cells,
        } = self;
        for cell in cells.iter_mut() {
            update_cell(cell, c, x, y, z, d, orig);
        }
    }

    /// The original index of the largest `d` (first occurrence).
    fn argmax(&self) -> usize {
        let mut best_d = f32::NEG_INFINITY;
        let mut best = usize::MAX;
        for cell in &self.cells {
            if cell.max_d > best_d || (cell.max_d == best_d && cell.arg < best) {
                best_d = cell.max_d;
                best = cell.arg;
            }
        }
        best
    }
}

fn bounds(cloud: &Cloud) -> ([f32; 3], [f32; 3]) {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for (a, v) in [&cloud.x, &cloud.y, &cloud.z].into_iter().enumerate() {
        for &t in v.iter() {
            lo[a] = lo[a].min(t);
            hi[a] = hi[a].max(t);
        }
    }
    (lo, hi)
}

/// Cells per axis: cubic cells, about `n / TARGET_PER_CELL` of them over the bounding box (fewer
/// on flat axes).
fn grid_dims(lo: [f32; 3], hi: [f32; 3], n: usize) -> [usize; 3] {
    let ext = [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]];
    let max_ext = ext.iter().cloned().fold(0.0f32, f32::max);
    if max_ext <= 0.0 || !max_ext.is_finite() {
        return [1, 1, 1];
    }
    // Table-top scenes are nearly flat, so size the cells as if the points lay on the two
    // largest axes.
    let mut sorted = ext;
    sorted.sort_by(|a, b| b.total_cmp(a));
    let area = (sorted[0] * sorted[1]).max(max_ext * max_ext * 1e-4);
    let cells_wanted = (n as f32 / TARGET_PER_CELL).max(1.0);
    let side = (area / cells_wanted).sqrt();
    let mut dims = [1usize; 3];
    for a in 0..3 {
        dims[a] = ((ext[a] / side).ceil() as usize).clamp(1, 256);
    }
    dims
}

/// Rounding margin for the skip test: a cell is skipped only when its box is farther than its
/// largest `d` by more than any rounding of the f32 distances could make up.
const SKIP_MARGIN: f32 = 1.0 - 1e-5;

/// Updates one cell for a new choice `c` (or skips it when it cannot change).
#[inline]
fn update_cell(
    cell: &mut Cell,
    c: [f32; 3],
    x: &[f32],
    y: &[f32],
    z: &[f32],
    d: &mut [f32],
    orig: &[u32],
) {
    if cell.max_d <= 0.0 || cell.lower_bound(c) * SKIP_MARGIN >= cell.max_d {
        return;
    }
    let r = cell.start..cell.end;
    let (m, pos) = min_update(&x[r.clone()], &y[r.clone()], &z[r.clone()], &mut d[r], c);
    cell.max_d = m;
    cell.arg = orig[cell.start + pos] as usize;
}

/// `d[i] = min(d[i], dist2(p_i, c))` over a run; returns the largest new `d` and the position
/// of its first occurrence in the run.
#[inline]
fn min_update(x: &[f32], y: &[f32], z: &[f32], d: &mut [f32], c: [f32; 3]) -> (f32, usize) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F (checked just above).
            return unsafe { min_update_avx512(x, y, z, d, c) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            return unsafe { min_update_avx2(x, y, z, d, c) };
        }
    }
    min_update_generic(x, y, z, d, c)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn min_update_avx512(
    x: &[f32],
    y: &[f32],
    z: &[f32],
    d: &mut [f32],
    c: [f32; 3],
) -> (f32, usize) {
    min_update_generic(x, y, z, d, c)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn min_update_avx2(
    x: &[f32],
    y: &[f32],
    z: &[f32],
    d: &mut [f32],
    c: [f32; 3],
) -> (f32, usize) {
    min_update_generic(x, y, z, d, c)
}

/// Lanes of the portable kernel: wide enough for the compiler to fill AVX-512 registers.
const LANES: usize = 16;

/// The kernel: per lane, the running maximum and the first chunk where it was reached (a later
/// equal value does not replace it), so the first occurrence overall is the smallest position
/// among the lanes that hold the maximum.
#[inline(always)]
fn min_update_generic(x: &[f32], y: &[f32], z: &[f32], d: &mut [f32], c: [f32; 3]) -> (f32, usize) {
    let n = d.len();
    let (x, y, z) = (&x[..n], &y[..n], &z[..n]);
    let mut mx = [f32::NEG_INFINITY; LANES];
    let mut at = [0u32; LANES];
    let body = n - n % LANES;
    for ((((dc, xc), yc), zc), chunk) in d[..body]
        .chunks_exact_mut(LANES)
        .zip(x[..body].chunks_exact(LANES))
        .zip(y[..body].chunks_exact(LANES))
        .zip(z[..body].chunks_exact(LANES))
        .zip(0u32..)
    {
        for l in 0..LANES {
            let nd = dist2(xc[l], yc[l], zc[l], c);
            let v = if nd < dc[l] { nd } else { dc[l] };
            dc[l] = v;
            let gt = v > mx[l];
            mx[l] = if gt { v } else { mx[l] };
            at[l] = if gt { chunk } else { at[l] };
        }
    }
    let mut best = f32::NEG_INFINITY;
    let mut pos = usize::MAX;
    for l in 0..LANES {
        let p = at[l] as usize * LANES + l;
        if mx[l] > best || (mx[l] == best && p < pos) {
            best = mx[l];
            pos = p;
        }
    }
    for i in body..n {
        let nd = dist2(x[i], y[i], z[i], c);
        let v = if nd < d[i] { nd } else { d[i] };
        d[i] = v;
        if v > best {
            best = v;
            pos = i;
        }
    }
    (best, if pos == usize::MAX { 0 } else { pos })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    /// A small deterministic generator for test clouds.
    fn lcg(seed: &mut u64) -> f32 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*seed >> 40) as f32) / (1u64 << 24) as f32
    }

    fn table_scene(n: usize, seed: u64) -> Cloud {
        let mut s = seed;
        let mut c = Cloud::with_capacity(n);
        for i in 0..n {
            let (u, v) = (lcg(&mut s), lcg(&mut s));
            // A table plane with a few boxes on it, plus noise and some exact duplicates.
            let mut z = 0.001 * lcg(&mut s);
            if (u - 0.3).abs() < 0.1 && (v - 0.5).abs() < 0.1 {
                z += 0.12;
            }
            if i % 97 == 0 && i > 0 {
                let p = c.point(i - 1);
                c.push(p);
                continue;
            }
            c.push([0.6 * u, 0.5 * v - 0.25, z]);
        }
        c
    }

    #[test]
    fn fast_fps_equals_reference() {
        for (n, k, seed) in [
            (1, 4, 1),
            (5, 5, 2),
            (300, 64, 3),
            (5000, 256, 4),
            (20_000, 1024, 5),
        ] {
            let cloud = table_scene(n, seed);
            let want = farthest_point_indices_reference(&cloud, k);
            assert_eq!(farthest_point_indices(&cloud, k), want, "n={n} k={k}");
        }
    }

    #[test]
    fn fps_on_a_degenerate_cloud() {
        let cloud = Cloud::from_points(&[[0.1, 0.2, 0.3]; 50]);
        assert_eq!(farthest_point_indices(&cloud, 8), vec![0; 8]);
        let line: Vec<[f32; 3]> = (0..100).map(|i| [i as f32 * 0.01, 0.0, 0.0]).collect();
        let cloud = Cloud::from_points(&line);
        assert_eq!(farthest_point_indices(&cloud, 3), vec![0, 99, 49]);
        assert_eq!(
            farthest_point_indices(&cloud, 3),
            farthest_point_indices_reference(&cloud, 3)
        );
    }

    #[test]
    fn fewer_points_than_asked_repeat_the_first() {
        let cloud = Cloud::from_points(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]);
        assert_eq!(farthest_point_indices(&cloud, 4), vec![0, 1, 0, 0]);
    }

    #[test]
    fn deprojection_and_crop() {
        let intr = Intrinsics::d455_1280x720().downscaled(8);
        assert_eq!((intr.width, intr.height), (160, 90));
        // Camera 1 m above the base origin looking straight down (camera z = −base z).
        let rot = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f32::consts::PI);
        let cam = Isometry3::from_parts(Translation3::new(0.0, 0.0, 1.0), rot);
        let mut depth = vec![1.0f32; intr.len()];
        depth[0] = 0.0;
        depth[1] = f32::NAN;
        let ws = WorkspaceBox {
            min: [-0.2, -0.2, -0.01],
            max: [0.2, 0.2, 0.5],
        };
        let cloud = deproject_crop(&depth, &intr, &cam, &ws).unwrap();
        assert!(!cloud.is_empty());
        for i in 0..cloud.len() {
            let p = cloud.point(i);
            assert!(ws.contains(p));
            assert!(p[2].abs() < 1e-5);
        }
        let pre = Preprocessor {
            intrinsics: intr,
            cam_to_base: cam,
            workspace: ws,
            n_points: 64,
        };
        assert_eq!(pre.process(&depth).unwrap().len(), 64);
        assert_eq!(
            pre.process(&depth[1..]),
            Err(PointCloudError::DepthSize {
                got: intr.len() - 1,
                want: intr.len()
            })
        );
        let far = vec![5.0f32; intr.len()];
        assert_eq!(pre.process(&far), Err(PointCloudError::EmptyCloud));
    }
}
