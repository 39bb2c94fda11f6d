//! Multi-head attention over a handful of tokens (the N_o observation steps of one or two
//! modalities), written out so that it matches the PyTorch reference term for term.
use tch::{nn, nn::Module, Tensor};

use crate::layers;

/// Scaled dot-product multi-head attention with separate query/key/value/output projections.
#[derive(Debug)]
pub struct Attention {
    pub(crate) q: nn::Linear,
    pub(crate) k: nn::Linear,
    pub(crate) v: nn::Linear,
    pub(crate) o: nn::Linear,
    pub(crate) heads: i64,
}

impl Attention {
    pub fn new(p: &nn::Path, d: usize, heads: usize) -> Self {
        let d = d as i64;
        let lin = |name: &str| layers::linear(p / name, d, d);
        Self {
            q: lin("q"),
            k: lin("k"),
            v: lin("v"),
            o: lin("o"),
            heads: heads as i64,
        }
    }

    /// `query` (B, Nq, D) attends to `context` (B, Nk, D); returns (B, Nq, D).
    pub fn forward(&self, query: &Tensor, context: &Tensor) -> Tensor {
        let (b, nq, d) = query.size3().expect("attention query is (B, N, D)");
        let h = self.heads;
        let split = |x: Tensor| x.view([b, -1, h, d / h]).transpose(1, 2);
        let q = split(self.q.forward(query));
        let k = split(self.k.forward(context));
        let v = split(self.v.forward(context));
        let scores = q.matmul(&k.transpose(-1, -2)) / ((d / h) as f64).sqrt();
        let out = scores.softmax(-1, q.kind()).matmul(&v);
        self.o.forward(&out.transpose(1, 2).reshape([b, nq, d]))
    }
}

/// `LayerNorm(query + Attention(query, context))`: the residual and normalisation the paper's
/// IMM prescribes, used for every attention in the fusion modules.
#[derive(Debug)]
pub struct AttnBlock {
    pub(crate) attn: Attention,
    pub(crate) norm: nn::LayerNorm,
}

impl AttnBlock {
    pub fn new(p: &nn::Path, d: usize, heads: usize) -> Self {
        Self {
            attn: Attention::new(&(p / "attn"), d, heads),
            norm: nn::layer_norm(p / "norm", vec![d as i64], Default::default()),
        }
    }

    pub fn forward(&self, query: &Tensor, context: &Tensor) -> Tensor {
        self.norm
            .forward(&(query + self.attn.forward(query, context)))
    }
}

/// Two linear layers with a ReLU between (the paper's MLPs inside the fusion modules).
#[derive(Debug)]
pub struct Mlp2 {
    pub(crate) l1: nn::Linear,
    pub(crate) l2: nn::Linear,
}

impl Mlp2 {
    pub fn new(p: &nn::Path, input: usize, hidden: usize, output: usize) -> Self {
        Self {
            l1: layers::linear(p / "l1", input as i64, hidden as i64),
            l2: layers::linear(p / "l2", hidden as i64, output as i64),
        }
    }
}

impl Module for Mlp2 {
    fn forward(&self, x: &Tensor) -> Tensor {
        self.l2.forward(&self.l1.forward(x).relu())
    }
}
