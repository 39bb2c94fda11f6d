//! The proprioception encoder f_s: a two-layer MLP with a ReLU (paper Section IV-A).
use tch::{nn, nn::Module, Tensor};

use crate::layers;

#[derive(Debug)]
pub struct StateEncoder {
    l1: nn::Linear,
    l2: nn::Linear,
}

impl StateEncoder {
    pub fn new(p: &nn::Path, state_dim: usize, d: usize) -> Self {
        Self {
            l1: layers::linear(p / "l1", state_dim as i64, d as i64),
            l2: layers::linear(p / "l2", d as i64, d as i64),
        }
    }
}

impl Module for StateEncoder {
    /// (B, S) normalised state → (B, D).
    fn forward(&self, state: &Tensor) -> Tensor {
        self.l2.forward(&self.l1.forward(state).relu())
    }
}
