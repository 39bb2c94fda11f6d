//! Exponential moving average of the weights (Diffusion Policy's `EMAModel`: warm-up decay
//! 1 − (1 + step)^−0.75, capped at 0.9999), kept in a second VarStore of the same network.
use tch::{nn::VarStore, Tensor};

use crate::error::ModelError;
use crate::multi_tensor;

pub const MAX_DECAY: f64 = 0.9999;
pub const POWER: f64 = 0.75;

/// Decay for optimisation step `step` (0-based).
pub fn decay(step: u64) -> f64 {
    let d = 1.0 - (1.0 + step as f64).powf(-POWER);
    d.clamp(0.0, MAX_DECAY)
}

/// The variables of an EMA store paired with the model's, by name, once (both stores were built
/// by the same code, so names and shapes agree; a mismatch is a bug reported as an error, not a
/// panic).
pub struct EmaPairs {
    ema: Vec<Tensor>,
    model: Vec<Tensor>,
}

impl EmaPairs {
    pub fn new(ema: &VarStore, model: &VarStore) -> Result<Self, ModelError> {
        let src = model.variables();
        let vars = ema.variables();
        if vars.len() != src.len() {
            return Err(ModelError::Training(format!(
                "EMA: {} variables against the model's {}",
                vars.len(),
                src.len()
            )));
        }
        let mut pairs = Self {
            ema: Vec::with_capacity(vars.len()),
            model: Vec::with_capacity(vars.len()),
        };
        for (name, e) in vars {
            let m = src
                .get(&name)
                .filter(|m| m.size() == e.size())
                .ok_or_else(|| {
                    ModelError::Training(format!("EMA: `{name}` missing from the model"))
                })?;
            pairs.ema.push(e);
            pairs.model.push(m.shallow_clone());
        }
        Ok(pairs)
    }

    /// ema ← d·ema + (1 − d)·model for the decay of optimisation step `step`, every variable in
    /// one multi-tensor lerp (a single pass over each; the two-op form made three).
    pub fn update(&self, step: u64) -> Result<(), ModelError> {
        multi_tensor::lerp_all(&self.ema, &self.model, 1.0 - decay(step))?;
        Ok(())
    }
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

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    fn store(values: &[(&str, [f32; 3])]) -> VarStore {
        let vs = VarStore::new(Device::Cpu);
        for (name, v) in values {
            let _ = vs.root().var_copy(name, &Tensor::from_slice(v));
        }
        vs
    }

    #[test]
    fn update_is_the_decayed_average_of_each_variable_by_name() {
        // Declared in another order than the model's: variables pair by name.
        let ema = store(&[("b", [0.0, 0.0, 1.0]), ("a", [1.0, -1.0, 2.0])]);
        let model = store(&[("a", [3.0, 5.0, -2.0]), ("b", [4.0, 8.0, 1.0])]);
        let pairs = EmaPairs::new(&ema, &model).unwrap();
        let mut want = [[1.0f64, -1.0, 2.0], [0.0, 0.0, 1.0]];
        let model_values = [[3.0f64, 5.0, -2.0], [4.0, 8.0, 1.0]];
        // From step 3 on (the decay of step 0 is 0: the EMA starts as a copy of the model).
        for step in 3..6 {
            pairs.update(step).unwrap();
            let d = decay(step);
            for (w, m) in want.iter_mut().zip(&model_values) {
                for (w, m) in w.iter_mut().zip(m) {
                    *w = d * *w + (1.0 - d) * m;
                }
            }
        }
        let vars = ema.variables();
        for (name, w) in ["a", "b"].iter().zip(&want) {
            let got = Vec::<f32>::try_from(&vars[*name]).unwrap();
            for (g, w) in got.iter().zip(w) {
                assert!((*g as f64 - w).abs() < 1e-6, "{name}: {g} against {w}");
            }
        }
    }

    #[test]
    fn stores_of_different_networks_do_not_pair() {
        let ema = store(&[("a", [0.0; 3])]);
        let model = store(&[("b", [0.0; 3])]);
        assert!(matches!(
            EmaPairs::new(&ema, &model),
            Err(ModelError::Training(_))
        ));
    }
}
