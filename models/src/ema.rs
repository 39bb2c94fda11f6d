//! Exponential moving average of the weights (Diffusion Policy's `EMAModel`: warm-up decay
//! 1 − (1 + step)^−0.75, capped at 0.9999), kept in a second VarStore of the same network.
use tch::nn::VarStore;

use crate::error::ModelError;

pub const MAX_DECAY: f64 = 0.9999;
pub const POWER: f64 = 0.75;

/// Decay for optimisation step `step` (0-based).
pub fn decay(step: u64) -> f64 {
    let d = 1.0 - (1.0 + step as f64).powf(-POWER);
    d.clamp(0.0, MAX_DECAY)
}

/// ema ← d·ema + (1 − d)·model, for every variable (both stores were built by the same code, so
/// names and shapes agree; a mismatch is a bug reported as an error, not a panic).
pub fn update(ema: &VarStore, model: &VarStore, step: u64) -> Result<(), ModelError> {
    let d = decay(step);
    let src = model.variables();
    tch::no_grad(|| {
        for (name, mut e) in ema.variables() {
            let m = src.get(&name).ok_or_else(|| {
                ModelError::Training(format!("EMA: `{name}` missing from the model"))
            })?;
            let _ = e.f_mul_scalar_(d)?;
            let _ = e.f_add_(&(m * (1.0 - d)))?;
        }
        Ok(())
    })
}

/// Copy every variable of `src` into `dst` (EMA initialisation, weight loading).
pub fn copy(dst: &VarStore, src: &VarStore) -> Result<(), ModelError> {
    let s = src.variables();
    tch::no_grad(|| {
        for (name, mut d) in dst.variables() {
            let v = s
                .get(&name)
                .ok_or_else(|| ModelError::Training(format!("copy: `{name}` missing")))?;
            d.f_copy_(v)?;
        }
        Ok(())
    })
}
