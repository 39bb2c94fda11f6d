//! Mutual information between a policy's fused embedding z_t and an episode's outcome y, the
//! paper's Table IV: the Kraskov–Stögbauer–Grassberger k-nearest-neighbour estimator
//! (KSG 2004, their first estimator, I⁽¹⁾), in nats.
//!
//! KSG needs no density model and no training, so it is the same computation for every method
//! compared; it adapts to the local density, so it copes with the few thousand samples a set of
//! rollouts gives. Its known weakness is a downward bias that grows with the dimension of z and
//! with the MI itself; the tests measure it on Gaussians whose MI is known in closed form, and
//! [`BIAS_NOTE`] states what they found, so a table can say how far to trust a figure.

use avp_protocol::rng::SplitMix64;

/// Neighbours per sample (KSG recommend 2–4: fewer is noisier, more is more biased).
pub const K: usize = 3;

/// Leading principal components of z kept before KSG (see [`principal_components`]).
pub const COMPONENTS: usize = 4;

/// What the tests measured on Gaussians with known MI (N = 2000, k = 3), said beside Table IV.
pub const BIAS_NOTE: &str = "KSG (k = 3), nats. On Gaussians with known MI, N = 2000: \
within 0.03 for 1-D pairs up to 0.83 nats; in 4-D it under-reads 0.81 nats by about 10 %, in \
8-D by more than 40 %. Table IV therefore reads z on its 4 leading principal components (a \
lower bound on I(z; y)): for 64- and 256-D embeddings with a decaying spectrum this read \
0.34 of 0.35 nats and 0.73 of 0.81, and independence within 0.03 of 0.";

/// One Table IV figure: I(z; y) in nats and what it was computed from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    pub nats: f64,
    pub samples: usize,
    pub components: usize,
    /// The share of z's variance the kept components hold.
    pub variance_kept: f64,
}

/// Table IV's estimator: KSG with [`K`] neighbours on z's [`COMPONENTS`] leading principal
/// components against y.
pub fn estimate(z: &Samples, y: &Samples) -> Result<Estimate, MiError> {
    let (reduced, variance_kept) = principal_components(z, COMPONENTS);
    Ok(Estimate {
        nats: ksg(&reduced, y, K)?,
        samples: z.len(),
        components: reduced.width,
        variance_kept,
    })
}

/// Why an estimate could not be made.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MiError {
    #[error("mutual information needs more samples than k = {k} (got {n})")]
    TooFewSamples { n: usize, k: usize },
    #[error("z has {z} samples but y has {y}")]
    LengthMismatch { z: usize, y: usize },
    #[error("sample {index} has width {width}, expected {expected}")]
    RaggedSample {
        index: usize,
        width: usize,
        expected: usize,
    },
    #[error("a sample holds a value that is not finite")]
    NotFinite,
    #[error("k must be at least 1")]
    ZeroK,
}

/// Samples as rows of equal width (one row per time step or episode).
#[derive(Debug, Clone)]
pub struct Samples {
    width: usize,
    values: Vec<f64>,
}

impl Samples {
    /// Rows of equal width, checked.
    pub fn from_rows<R: AsRef<[f64]>>(rows: &[R]) -> Result<Self, MiError> {
        let width = rows.first().map_or(0, |r| r.as_ref().len());
        let mut values = Vec::with_capacity(rows.len() * width);
        for (index, row) in rows.iter().enumerate() {
            let row = row.as_ref();
            if row.len() != width {
                return Err(MiError::RaggedSample {
                    index,
                    width: row.len(),
                    expected: width,
                });
            }
            if row.iter().any(|v| !v.is_finite()) {
                return Err(MiError::NotFinite);
            }
            values.extend_from_slice(row);
        }
        Ok(Self { width, values })
    }

    /// One scalar per sample.
    pub fn scalars(values: &[f64]) -> Result<Self, MiError> {
        if values.iter().any(|v| !v.is_finite()) {
            return Err(MiError::NotFinite);
        }
        Ok(Self {
            width: 1,
            values: values.to_vec(),
        })
    }

    pub fn len(&self) -> usize {
        self.values.len().checked_div(self.width).unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn row(&self, i: usize) -> &[f64] {
        &self.values[i * self.width..(i + 1) * self.width]
    }

    /// Each column scaled to unit standard deviation (KSG's neighbourhoods are max-norm balls,
    /// so the columns must share a scale), with a jitter of 1e-10 of that scale so that equal
    /// values (every step of one episode shares its outcome) do not make distances of zero.
    fn standardised(&self, seed: u64) -> Self {
        let n = self.len();
        let mut values = self.values.clone();
        let mut rng = SplitMix64::new(seed);
        for c in 0..self.width {
            let mean = (0..n).map(|i| values[i * self.width + c]).sum::<f64>() / n as f64;
            let var = (0..n)
                .map(|i| (values[i * self.width + c] - mean).powi(2))
                .sum::<f64>()
                / n as f64;
            let scale = if var > 0.0 { var.sqrt() } else { 1.0 };
            for i in 0..n {
                let v = &mut values[i * self.width + c];
                *v = (*v - mean) / scale + 1e-10 * (rng.unit() - 0.5);
            }
        }
        Self {
            width: self.width,
            values,
        }
    }
}

/// The max-norm distance between two rows.
fn max_norm(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// ψ(n) for a positive integer: −γ + Σ_{m<n} 1/m.
fn digamma(n: usize) -> f64 {
    const EULER_GAMMA: f64 = 0.577_215_664_901_532_9;
    -EULER_GAMMA + (1..n).map(|m| 1.0 / m as f64).sum::<f64>()
}

/// I(z; y) in nats by KSG's first estimator with `k` neighbours:
/// ψ(k) + ψ(N) − ⟨ψ(n_z + 1) + ψ(n_y + 1)⟩, where ε_i is the max-norm distance from sample i
/// to its k-th neighbour in the joint space and n_z, n_y count the samples strictly closer than
/// ε_i in each marginal. Brute force, O(N² (d_z + d_y)): a few seconds for N = 5000, d_z = 64.
/// Negative estimates (independence read with noise) are returned as they are, not clipped, so
/// that averages over seeds stay unbiased.
pub fn ksg(z: &Samples, y: &Samples, k: usize) -> Result<f64, MiError> {
    if k == 0 {
        return Err(MiError::ZeroK);
    }
    let n = z.len();
    if n != y.len() {
        return Err(MiError::LengthMismatch { z: n, y: y.len() });
    }
    if n <= k {
        return Err(MiError::TooFewSamples { n, k });
    }
    let (z, y) = (z.standardised(0x5A), y.standardised(0xA5));
    let mut dz = vec![0.0; n];
    let mut dy = vec![0.0; n];
    let mut joint = vec![0.0; n];
    let mut sum = 0.0;
    for i in 0..n {
        for j in 0..n {
            dz[j] = max_norm(z.row(i), z.row(j));
            dy[j] = max_norm(y.row(i), y.row(j));
            joint[j] = dz[j].max(dy[j]);
        }
        joint[i] = f64::INFINITY;
        let eps = kth_smallest(&mut joint.clone(), k);
        let n_z = dz.iter().filter(|&&d| d < eps).count() - 1;
        let n_y = dy.iter().filter(|&&d| d < eps).count() - 1;
        sum += digamma(n_z + 1) + digamma(n_y + 1);
    }
    Ok(digamma(k) + digamma(n) - sum / n as f64)
}

/// The k-th smallest value (1-based) of a slice, reordering it.
fn kth_smallest(values: &mut [f64], k: usize) -> f64 {
    let (_, kth, _) = values.select_nth_unstable_by(k - 1, f64::total_cmp);
    *kth
}

/// The scores of `z` on its `components` leading principal directions (of the centred columns,
/// not standardised: the embedding's own scale says which directions carry its variance), and
/// the share of variance they keep. KSG's bias grows fast with dimension (the
/// tests measure it), so Table IV reads MI from a few leading components of the embedding:
/// by the data-processing inequality I(P z; y) ≤ I(z; y), so the reduced figure is a lower
/// bound, and PCA never sees y, so no outcome leaks into the projection.
pub fn principal_components(z: &Samples, components: usize) -> (Samples, f64) {
    let (n, d) = (z.len(), z.width);
    let p = components.min(d);
    let mut rows = nalgebra::DMatrix::from_row_slice(n, d, &z.values);
    for mut column in rows.column_iter_mut() {
        let mean = column.mean();
        column.add_scalar_mut(-mean);
    }
    let cov = rows.transpose() * &rows / n.max(1) as f64;
    let eigen = nalgebra::SymmetricEigen::new(cov);
    let mut order: Vec<usize> = (0..d).collect();
    order.sort_by(|&a, &b| eigen.eigenvalues[b].total_cmp(&eigen.eigenvalues[a]));
    let total: f64 = eigen.eigenvalues.iter().map(|v| v.max(0.0)).sum();
    let kept: f64 = order[..p]
        .iter()
        .map(|&c| eigen.eigenvalues[c].max(0.0))
        .sum();
    let mut values = Vec::with_capacity(n * p);
    for i in 0..n {
        let row = rows.row(i);
        for &c in &order[..p] {
            values.push(row.dot(&eigen.eigenvectors.column(c).transpose()));
        }
    }
    let share = if total > 0.0 { kept / total } else { 1.0 };
    (Samples { width: p, values }, share)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `n` samples of d independent pairs (x_c, y_c) with correlation ρ: I = −d/2 · ln(1 − ρ²).
    fn correlated_pairs(n: usize, d: usize, rho: f64, seed: u64) -> (Samples, Samples, f64) {
        let mut rng = SplitMix64::new(seed);
        let (mut xs, mut ys) = (Vec::new(), Vec::new());
        for _ in 0..n {
            let a = rng.normals(d);
            let b = rng.normals(d);
            let x: Vec<f64> = a.iter().map(|&v| v as f64).collect();
            let y: Vec<f64> = a
                .iter()
                .zip(&b)
                .map(|(&u, &e)| rho * u as f64 + (1.0 - rho * rho).sqrt() * e as f64)
                .collect();
            xs.push(x);
            ys.push(y);
        }
        let truth = -(d as f64) / 2.0 * (1.0 - rho * rho).ln();
        (
            Samples::from_rows(&xs).unwrap(),
            Samples::from_rows(&ys).unwrap(),
            truth,
        )
    }

    /// How a test embedding's variance spreads over its axes.
    #[derive(Clone, Copy)]
    enum Spectrum {
        /// Unit variance on every axis; the outcome reads all of them (w = 1/√d).
        Flat,
        /// σ_c = 0.85^c, as a learned embedding's spectrum decays; the outcome reads the two
        /// leading axes.
        Decaying,
    }

    /// A d-dimensional z and a scalar outcome y = √snr · u + noise, with u a unit-variance
    /// read-out of z: I = ½ ln(1 + snr), the shape of Table IV's question (many dimensions,
    /// one outcome).
    fn embedding_and_outcome(
        n: usize,
        d: usize,
        snr: f64,
        seed: u64,
        spectrum: Spectrum,
    ) -> (Samples, Samples, f64) {
        let mut rng = SplitMix64::new(seed);
        let (mut zs, mut ys) = (Vec::new(), Vec::new());
        for _ in 0..n {
            let mut z: Vec<f64> = rng.normals(d).into_iter().map(f64::from).collect();
            let signal = match spectrum {
                Spectrum::Flat => z.iter().sum::<f64>() / (d as f64).sqrt(),
                Spectrum::Decaying => (z[0] + z[1]) / 2f64.sqrt(),
            };
            if let Spectrum::Decaying = spectrum {
                for (c, v) in z.iter_mut().enumerate() {
                    *v *= 0.85f64.powi(c as i32);
                }
            }
            let noise = rng.normals(1)[0] as f64;
            zs.push(z);
            ys.push(snr.sqrt() * signal + noise);
        }
        (
            Samples::from_rows(&zs).unwrap(),
            Samples::scalars(&ys).unwrap(),
            0.5 * (1.0 + snr).ln(),
        )
    }

    fn decaying_embedding(n: usize, d: usize, snr: f64, seed: u64) -> (Samples, Samples, f64) {
        embedding_and_outcome(n, d, snr, seed, Spectrum::Decaying)
    }

    fn check(label: &str, estimate: f64, truth: f64, tolerance: f64) {
        eprintln!("{label}: true {truth:.3} nats, estimate {estimate:.3}");
        assert!(
            (estimate - truth).abs() <= tolerance,
            "{label}: {estimate:.3} nats against {truth:.3} (tolerance {tolerance})"
        );
    }

    fn ksg_of((z, y, _): &(Samples, Samples, f64)) -> f64 {
        ksg(z, y, K).unwrap()
    }

    #[test]
    fn ksg_reads_known_gaussian_mutual_information() {
        for (label, case, tolerance) in [
            ("1-D, rho 0", correlated_pairs(2000, 1, 0.0, 1), 0.03),
            ("1-D, rho 0.5", correlated_pairs(2000, 1, 0.5, 2), 0.03),
            ("1-D, rho 0.9", correlated_pairs(2000, 1, 0.9, 3), 0.03),
            (
                "2-D pairs, rho 0.6",
                correlated_pairs(2000, 2, 0.6, 5),
                0.05,
            ),
        ] {
            check(label, ksg_of(&case), case.2, tolerance);
        }
        // In four dimensions it starts to under-read large MI (by 10 % at 0.8 nats).
        let case = embedding_and_outcome(2000, 4, 4.0, 6, Spectrum::Flat);
        check("4-D z, snr 4", ksg_of(&case), case.2, 0.12 * case.2);
        // In eight dimensions much more, as its authors report: why Table IV reduces z first.
        let case = correlated_pairs(2000, 8, 0.9, 5);
        let estimate = ksg_of(&case);
        assert!(
            estimate < 0.6 * case.2,
            "8-D pairs: {estimate:.3} of {:.3}",
            case.2
        );
    }

    #[test]
    fn the_reduced_estimate_reads_an_outcome_hidden_in_a_wide_embedding() {
        for (d, snr, tolerance) in [
            (64, 1.0, 0.03),
            (64, 4.0, 0.1),
            (256, 4.0, 0.1),
            (64, 0.0, 0.03),
        ] {
            let (z, y, truth) = decaying_embedding(2000, d, snr, 11);
            let reduced = estimate(&z, &y).unwrap();
            check(
                &format!("{d}-D z, snr {snr}"),
                reduced.nats,
                truth,
                tolerance,
            );
            assert!(reduced.nats <= truth + 0.03, "a lower bound, up to noise");
            assert_eq!((reduced.components, reduced.samples), (COMPONENTS, 2000));
            if snr > 0.0 {
                let raw = ksg(&z, &y, K).unwrap();
                assert!(
                    raw < 0.5 * reduced.nats,
                    "raw {d}-D KSG {raw:.3} under-reads"
                );
            }
        }
    }

    #[test]
    fn more_information_reads_as_more() {
        let low = estimate_of(decaying_embedding(1000, 32, 0.5, 9));
        let high = estimate_of(decaying_embedding(1000, 32, 4.0, 9));
        assert!(
            high > low + 0.2,
            "snr 4 ({high:.3}) above snr 0.5 ({low:.3})"
        );
    }

    fn estimate_of((z, y, _): (Samples, Samples, f64)) -> f64 {
        estimate(&z, &y).unwrap().nats
    }
    #[test]
    fn a_constant_outcome_carries_no_information() {
        let (z, _, _) = embedding_and_outcome(500, 8, 1.0, 10, Spectrum::Flat);
        let y = Samples::scalars(&[2.5; 500]).unwrap();
        let estimate = estimate(&z, &y).unwrap().nats;
        assert!(estimate.abs() < 0.05, "tied outcomes read {estimate}");
    }

    #[test]
    fn refuses_what_it_cannot_estimate() {
        let y = Samples::scalars(&[1.0, 2.0, 3.0]).unwrap();
        let z = Samples::from_rows(&[[0.0], [1.0], [2.0]]).unwrap();
        assert_eq!(ksg(&z, &y, 3), Err(MiError::TooFewSamples { n: 3, k: 3 }));
        assert_eq!(ksg(&z, &y, 0), Err(MiError::ZeroK));
        let short = Samples::scalars(&[1.0, 2.0]).unwrap();
        assert_eq!(
            ksg(&z, &short, 1),
            Err(MiError::LengthMismatch { z: 3, y: 2 })
        );
        assert!(matches!(
            Samples::from_rows(&[vec![0.0, 1.0], vec![2.0]]),
            Err(MiError::RaggedSample { index: 1, .. })
        ));
        assert_eq!(
            Samples::scalars(&[f64::NAN]).map(|_| ()),
            Err(MiError::NotFinite)
        );
    }
}
