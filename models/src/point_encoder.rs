//! DP3's point-cloud encoder f_p: a shared per-point MLP 3→64→128→256 (Linear, LayerNorm, ReLU),
//! max-pooled over the points, then projected to D with a LayerNorm.
use tch::{nn, nn::Module, Tensor};

use crate::layers;

const WIDTHS: [i64; 4] = [3, 64, 128, 256];

#[derive(Debug)]
pub struct PointEncoder {
    pub(crate) lin: Vec<nn::Linear>,
    pub(crate) ln: Vec<nn::LayerNorm>,
    pub(crate) proj: nn::Linear,
    pub(crate) proj_norm: nn::LayerNorm,
}

impl PointEncoder {
    pub fn new(p: &nn::Path, d: usize) -> Self {
        let pairs = WIDTHS.windows(2);
        Self {
            lin: pairs
                .clone()
                .enumerate()
                .map(|(i, w)| layers::linear(p / "lin" / i, w[0], w[1]))
                .collect(),
            ln: pairs
                .enumerate()
                .map(|(i, w)| nn::layer_norm(p / "ln" / i, vec![w[1]], Default::default()))
                .collect(),
            proj: layers::linear(p / "proj", WIDTHS[3], d as i64),
            proj_norm: nn::layer_norm(p / "proj_norm", vec![d as i64], Default::default()),
        }
    }
}

impl Module for PointEncoder {
    /// (B, N, 3) → (B, D).
    fn forward(&self, points: &Tensor) -> Tensor {
        let mut x = points.shallow_clone();
        for (lin, ln) in self.lin.iter().zip(&self.ln) {
            x = ln.forward(&lin.forward(&x)).relu();
        }
        self.proj_norm
            .forward(&self.proj.forward(&x.amax(1, false)))
    }
}
