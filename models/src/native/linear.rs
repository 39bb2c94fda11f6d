//! Dense layers on a handful of rows: Linear, LayerNorm, and the encoders' last layer
//! (Linear → LayerNorm of one pooled vector). The fusion modules and the encoders' projections
//! run a few thousand multiply-adds per row, where libtorch's per-call cost dominated.
use tch::nn;

use super::weights::{bias_values, values};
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

    /// Normalises every row of `rows` (rows of γ's width) in place.
    pub(super) fn apply(&self, rows: &mut [f32]) {
        for y in rows.chunks_mut(self.gamma.len()) {
            let n = y.len() as f32;
            let mean = y.iter().sum::<f32>() / n;
            let var = y.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
            let rstd = 1.0 / (var + EPS).sqrt();
            for ((v, g), b) in y.iter_mut().zip(&self.gamma).zip(&self.beta) {
                *v = (*v - mean) * rstd * g + b;
            }
        }
    }
}

/// y = W x + b per row, W kept input-major so that each input value scales one contiguous
/// row of weights (a loop the compiler vectorises, unlike a dot product's reduction).
#[derive(Debug)]
pub(super) struct Linear {
    /// [input][output].
    w: Vec<f32>,
    b: Vec<f32>,
    cin: usize,
}

impl Linear {
    pub(super) fn new(lin: &nn::Linear) -> Result<Self, ModelError> {
        let size = lin.ws.size();
        let (cout, cin) = (size[0] as usize, size[1] as usize);
        let w = values(&lin.ws)?;
        let mut t = vec![0f32; cin * cout];
        for o in 0..cout {
            for i in 0..cin {
                t[i * cout + o] = w[o * cin + i];
            }
        }
        Ok(Self {
            w: t,
            b: bias_values(lin.bs.as_ref(), cout)?,
            cin,
        })
    }

    pub(super) fn out_dim(&self) -> usize {
        self.b.len()
    }

    /// Rows of `cin` values → rows of `cout` values.
    pub(super) fn forward(&self, x: &[f32]) -> Vec<f32> {
        let cout = self.out_dim();
        let mut y = Vec::with_capacity(x.len() / self.cin * cout);
        for row in x.chunks(self.cin) {
            let start = y.len();
            y.extend_from_slice(&self.b);
            let out = &mut y[start..];
            for (&xi, w) in row.iter().zip(self.w.chunks(cout)) {
                for (o, &wi) in out.iter_mut().zip(w) {
                    *o += xi * wi;
                }
            }
        }
        y
    }
}

/// Linear(C → D) → LayerNorm.
#[derive(Debug)]
pub(super) struct Projection {
    lin: Linear,
    norm: LayerNorm,
}

impl Projection {
    pub(super) fn new(lin: &nn::Linear, ln: &nn::LayerNorm) -> Result<Self, ModelError> {
        Ok(Self {
            lin: Linear::new(lin)?,
            norm: LayerNorm::new(ln)?,
        })
    }

    pub(super) fn out_dim(&self) -> usize {
        self.lin.out_dim()
    }

    /// Rows of C values → rows of D values.
    pub(super) fn forward(&self, x: &[f32]) -> Vec<f32> {
        let mut y = self.lin.forward(x);
        self.norm.apply(&mut y);
        y
    }
}
