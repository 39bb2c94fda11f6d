//! The encoders' last layer, Linear → LayerNorm of one pooled vector, and the LayerNorm
//! parameters that the point encoder's per-point layers share.
use tch::nn;

use super::{bias_values, values};
use crate::error::ModelError;

/// tch's default LayerNorm ε.
const EPS: f32 = 1e-5;

/// LayerNorm parameters (γ, β).
#[derive(Debug)]
pub(super) struct LayerNorm {
    gamma: Vec<f32>,
    beta: Vec<f32>,
}

impl LayerNorm {
    pub(super) fn new(ln: &nn::LayerNorm) -> Result<Self, ModelError> {
        let c = ln.normalized_shape.iter().product::<i64>() as usize;
        Ok(Self {
            gamma: match &ln.ws {
                Some(w) => values(w)?,
                None => vec![1.0; c],
            },
            beta: bias_values(ln.bs.as_ref(), c)?,
        })
    }

    /// (γ, β, ε) for the vectorised epilogue.
    pub(super) fn params(&self) -> (&[f32], &[f32], f32) {
        (&self.gamma, &self.beta, EPS)
    }

    fn apply(&self, y: &mut [f32]) {
        let n = y.len() as f32;
        let mean = y.iter().sum::<f32>() / n;
        let var = y.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
        let rstd = 1.0 / (var + EPS).sqrt();
        for ((v, g), b) in y.iter_mut().zip(&self.gamma).zip(&self.beta) {
            *v = (*v - mean) * rstd * g + b;
        }
    }
}

/// Linear(C → D) → LayerNorm.
#[derive(Debug)]
pub(super) struct Projection {
    w: Vec<f32>,
    b: Vec<f32>,
    norm: LayerNorm,
    d: usize,
}

impl Projection {
    pub(super) fn new(lin: &nn::Linear, ln: &nn::LayerNorm) -> Result<Self, ModelError> {
        let d = lin.ws.size()[0] as usize;
        Ok(Self {
            w: values(&lin.ws)?,
            b: bias_values(lin.bs.as_ref(), d)?,
            norm: LayerNorm::new(ln)?,
            d,
        })
    }

    pub(super) fn out_dim(&self) -> usize {
        self.d
    }

    /// One pooled vector of C values → D values.
    pub(super) fn forward(&self, x: &[f32]) -> Vec<f32> {
        let c = x.len();
        let mut y: Vec<f32> = (0..self.d)
            .map(|o| {
                let w = &self.w[o * c..(o + 1) * c];
                self.b[o] + w.iter().zip(x).map(|(a, b)| a * b).sum::<f32>()
            })
            .collect();
        self.norm.apply(&mut y);
        y
    }
}
