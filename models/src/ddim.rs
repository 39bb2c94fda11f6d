//! The DDIM scheduler of Diffusion Policy / DP3 (diffusers' `DDIMScheduler` with
//! `beta_schedule = squaredcos_cap_v2`, `prediction_type = sample`, `clip_sample = true`,
//! `set_alpha_to_one = true`, `steps_offset = 0`, η = 0), in closed form.
use tch::Tensor;

#[derive(Debug, Clone)]
pub struct Ddim {
    /// ᾱ_t for t in 0..train_steps.
    alphas_cumprod: Vec<f64>,
    train_steps: usize,
    inference_steps: usize,
}

fn alpha_bar(t: f64) -> f64 {
    ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2)
        .cos()
        .powi(2)
}

/// One deterministic DDIM update's coefficients: x_prev = c_x0·clip(x̂0) + c_x·x − c_eps·x̂0,
/// which is √ᾱ_prev·clip(x̂0) + √(1−ᾱ_prev)·ε̂ with ε̂ = (x − √ᾱ_t·x̂0)/√(1−ᾱ_t).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DdimStep {
    pub t: i64,
    pub sqrt_alpha_prev: f64,
    /// √(1−ᾱ_prev)/√(1−ᾱ_t)
    pub eps_scale: f64,
    pub sqrt_alpha_t: f64,
}

impl Ddim {
    pub fn new(train_steps: usize, inference_steps: usize) -> Self {
        let n = train_steps as f64;
        let mut acp = Vec::with_capacity(train_steps);
        let mut prod = 1.0;
        for i in 0..train_steps {
            let beta = (1.0 - alpha_bar((i + 1) as f64 / n) / alpha_bar(i as f64 / n)).min(0.999);
            prod *= 1.0 - beta;
            acp.push(prod);
        }
        Self {
            alphas_cumprod: acp,
            train_steps,
            inference_steps,
        }
    }

    pub fn train_steps(&self) -> usize {
        self.train_steps
    }

    pub fn alphas_cumprod(&self) -> &[f64] {
        &self.alphas_cumprod
    }

    /// The inference timesteps ("leading" spacing): 90, 80, …, 0 for 100/10.
    pub fn timesteps(&self) -> Vec<i64> {
        let ratio = self.train_steps / self.inference_steps;
        (0..self.inference_steps)
            .rev()
            .map(|i| (i * ratio) as i64)
            .collect()
    }

    /// The coefficients of every inference step, in order.
    pub fn steps(&self) -> Vec<DdimStep> {
        let ratio = (self.train_steps / self.inference_steps) as i64;
        self.timesteps()
            .into_iter()
            .map(|t| {
                let a_t = self.alphas_cumprod[t as usize];
                let a_prev = if t - ratio >= 0 {
                    self.alphas_cumprod[(t - ratio) as usize]
                } else {
                    1.0
                };
                DdimStep {
                    t,
                    sqrt_alpha_prev: a_prev.sqrt(),
                    eps_scale: (1.0 - a_prev).sqrt() / (1.0 - a_t).sqrt(),
                    sqrt_alpha_t: a_t.sqrt(),
                }
            })
            .collect()
    }

    /// x_{t_prev} from x_t and the model's clean-sample prediction (diffusers clips x̂0 but keeps
    /// ε̂ from the unclipped prediction, since `use_clipped_model_output` is false).
    pub fn step(step: &DdimStep, x: &Tensor, x0_pred: &Tensor) -> Tensor {
        let eps = (x - x0_pred * step.sqrt_alpha_t) * step.eps_scale;
        x0_pred.clamp(-1.0, 1.0) * step.sqrt_alpha_prev + eps
    }

    /// Forward diffusion q(x_t | x_0): √ᾱ_t·x0 + √(1−ᾱ_t)·noise, for (B,) timesteps `t`.
    pub fn add_noise(&self, x0: &Tensor, noise: &Tensor, t: &[i64]) -> Tensor {
        let a: Vec<f32> = t
            .iter()
            .map(|&t| self.alphas_cumprod[t as usize] as f32)
            .collect();
        let a = Tensor::from_slice(&a)
            .to_device(x0.device())
            .view([-1, 1, 1]);
        let keep = (-&a + 1.0).sqrt();
        x0 * a.sqrt() + noise * keep
    }
}
