//! The limits normaliser of Diffusion Policy: per dimension, an affine map of the data's
//! [min, max] onto [−1, 1]. A (near-)constant dimension cannot be stretched, so it is only shifted
//! to 0 and comes back exactly on the way out.
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

/// Ranges narrower than this count as constant.
pub const RANGE_EPS: f64 = 1e-4;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LimitsNormaliser {
    pub min: Vec<f64>,
    pub max: Vec<f64>,
}

impl LimitsNormaliser {
    /// Statistics of `rows` × `dim` values (row-major).
    pub fn fit(values: &[f32], dim: usize) -> Self {
        let mut min = vec![f64::INFINITY; dim];
        let mut max = vec![f64::NEG_INFINITY; dim];
        for row in values.chunks_exact(dim) {
            for (j, &v) in row.iter().enumerate() {
                min[j] = min[j].min(v as f64);
                max[j] = max[j].max(v as f64);
            }
        }
        for j in 0..dim {
            if !min[j].is_finite() {
                (min[j], max[j]) = (0.0, 0.0);
            }
        }
        Self { min, max }
    }

    pub fn dim(&self) -> usize {
        self.min.len()
    }

    /// (scale, offset) with normalised = x·scale + offset.
    pub fn affine(&self) -> (Vec<f32>, Vec<f32>) {
        self.min
            .iter()
            .zip(&self.max)
            .map(|(&lo, &hi)| {
                if hi - lo < RANGE_EPS {
                    (1.0f32, -(0.5 * (lo + hi)) as f32)
                } else {
                    let s = 2.0 / (hi - lo);
                    (s as f32, (-1.0 - s * lo) as f32)
                }
            })
            .unzip()
    }

    fn tensors(&self, device: Device) -> (Tensor, Tensor) {
        let (s, o) = self.affine();
        (
            Tensor::from_slice(&s).to_device(device),
            Tensor::from_slice(&o).to_device(device),
        )
    }

    /// Normalise a tensor whose last axis is the feature axis.
    pub fn normalise(&self, x: &Tensor) -> Tensor {
        let (s, o) = self.tensors(x.device());
        x.to_kind(Kind::Float) * s + o
    }

    /// Back to robot units. A constant dimension comes back as its constant whatever the
    /// network says (its normalised value is 0 in every training sample, but a sampled
    /// chunk can put anything in [−1, 1] there).
    pub fn unnormalise(&self, x: &Tensor) -> Tensor {
        let (s, o) = self.tensors(x.device());
        let varies: Vec<f32> = self
            .min
            .iter()
            .zip(&self.max)
            .map(|(&lo, &hi)| f32::from(u8::from(hi - lo >= RANGE_EPS)))
            .collect();
        let varies = Tensor::from_slice(&varies).to_device(x.device());
        (x.to_kind(Kind::Float) * varies - o) / s
    }

    /// Slice versions for the host side.
    pub fn normalise_slice(&self, x: &mut [f32]) {
        let (s, o) = self.affine();
        for row in x.chunks_exact_mut(self.dim().max(1)) {
            for ((v, s), o) in row.iter_mut().zip(&s).zip(&o) {
                *v = *v * s + o;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_constant_dimension_comes_back_exactly_whatever_the_network_says() {
        // Dimension 0 varies over [0, 2]; dimension 1 is always 1.0 (a held gripper).
        let n = LimitsNormaliser::fit(&[0.0, 1.0, 2.0, 1.0], 2);
        let sampled = Tensor::from_slice(&[-1.0f32, 0.7, 1.0, -0.3]).reshape([2, 2]);
        let back = Vec::<f32>::try_from(n.unnormalise(&sampled).flatten(0, -1)).unwrap();
        assert_eq!(back, vec![0.0, 1.0, 2.0, 1.0]);
        let round = Vec::<f32>::try_from(
            n.unnormalise(&n.normalise(&Tensor::from_slice(&[0.5f32, 1.0]).reshape([1, 2])))
                .flatten(0, -1),
        )
        .unwrap();
        assert!(
            (round[0] - 0.5).abs() < 1e-6 && round[1] == 1.0,
            "{round:?}"
        );
    }
}
