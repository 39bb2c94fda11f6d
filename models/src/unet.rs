//! DP3's conditional 1-D U-Net (`ConditionalUnet1D` of Diffusion Policy with FiLM conditioning),
//! layer for layer: residual blocks of Conv1d–GroupNorm–Mish, each FiLM-modulated by a linear map
//! of Mish([step embedding ‖ global condition]); strided-conv down-sampling, transposed-conv
//! up-sampling with skip concatenation, and a final Conv1d block plus a 1×1 convolution.
//!
//! This is the reference (fp32, autograd) forward used for training and as the ground truth of
//! the fast inference path in [`crate::fast_unet`].
use tch::{nn, nn::Module, Kind, Tensor};

use crate::config::PolicyConfig;
use crate::layers;

/// Conv1d → GroupNorm → Mish.
#[derive(Debug)]
pub struct Conv1dBlock {
    pub conv: nn::Conv1D,
    pub norm: nn::GroupNorm,
}

impl Conv1dBlock {
    pub fn new(p: &nn::Path, input: usize, output: usize, kernel: usize, groups: usize) -> Self {
        Self {
            conv: layers::conv1d(
                p / "conv",
                input as i64,
                output as i64,
                kernel as i64,
                1,
                (kernel / 2) as i64,
            ),
            norm: nn::group_norm(p / "norm", groups as i64, output as i64, Default::default()),
        }
    }
}

impl Module for Conv1dBlock {
    fn forward(&self, x: &Tensor) -> Tensor {
        self.norm.forward(&self.conv.forward(x)).mish()
    }
}

/// DP's `ConditionalResidualBlock1D` with `condition_type = film`.
#[derive(Debug)]
pub struct ResBlock {
    pub block0: Conv1dBlock,
    pub block1: Conv1dBlock,
    /// Linear(cond_dim → 2·out): FiLM scale and bias.
    pub cond: nn::Linear,
    /// 1×1 conv when the width changes.
    pub residual: Option<nn::Conv1D>,
    pub out: i64,
}

impl ResBlock {
    pub fn new(
        p: &nn::Path,
        input: usize,
        output: usize,
        cond_dim: usize,
        cfg: &PolicyConfig,
    ) -> Self {
        Self {
            block0: Conv1dBlock::new(&(p / "block0"), input, output, cfg.kernel, cfg.groups),
            block1: Conv1dBlock::new(&(p / "block1"), output, output, cfg.kernel, cfg.groups),
            cond: layers::linear(p / "cond", cond_dim as i64, 2 * output as i64),
            residual: (input != output)
                .then(|| layers::conv1d(p / "residual", input as i64, output as i64, 1, 1, 0)),
            out: output as i64,
        }
    }

    /// `x` (B, C_in, L), `cond` (B, cond_dim) → (B, C_out, L).
    pub fn forward(&self, x: &Tensor, cond: &Tensor) -> Tensor {
        let film = self.cond.forward(&cond.mish()).view([-1, 2, self.out, 1]);
        self.forward_film(x, &film.select(1, 0), &film.select(1, 1))
    }

    /// The block with its FiLM scale and bias (B, C_out, 1) given.
    pub fn forward_film(&self, x: &Tensor, scale: &Tensor, bias: &Tensor) -> Tensor {
        let out = self.block0.forward(x) * scale + bias;
        let out = self.block1.forward(&out);
        match &self.residual {
            Some(r) => out + r.forward(x),
            None => out + x,
        }
    }
}

/// One resolution level: two residual blocks and an optional resampling convolution.
#[derive(Debug)]
pub struct Level {
    pub res0: ResBlock,
    pub res1: ResBlock,
    pub down: Option<nn::Conv1D>,
    pub up: Option<nn::ConvTranspose1D>,
}

/// `ConditionalUnet1D`.
#[derive(Debug)]
pub struct Unet {
    pub step_embed: usize,
    pub step1: nn::Linear,
    pub step2: nn::Linear,
    pub down: Vec<Level>,
    pub mid: Vec<ResBlock>,
    pub up: Vec<Level>,
    pub final_block: Conv1dBlock,
    pub final_conv: nn::Conv1D,
}

/// DP's `SinusoidalPosEmb`: (B,) timesteps → (B, dim) [sin ‖ cos].
pub fn sinusoidal_embedding(t: &Tensor, dim: usize) -> Tensor {
    let half = (dim / 2) as i64;
    let scale = -(10000f64.ln()) / (half - 1) as f64;
    let freqs = (Tensor::arange(half, (Kind::Float, t.device())) * scale).exp();
    let args = t.to_kind(Kind::Float).unsqueeze(1) * freqs.unsqueeze(0);
    Tensor::cat(&[args.sin(), args.cos()], -1)
}

impl Unet {
    pub fn new(p: &nn::Path, cfg: &PolicyConfig, global_cond: usize) -> Self {
        let dsed = cfg.step_embed;
        let cond = dsed + global_cond;
        let mut dims = vec![cfg.action_dim];
        dims.extend(&cfg.down_dims);
        let pairs: Vec<(usize, usize)> = dims.windows(2).map(|w| (w[0], w[1])).collect();
        let down = pairs
            .iter()
            .enumerate()
            .map(|(i, &(a, b))| {
                let q = p / "down" / i;
                let last = i + 1 == pairs.len();
                Level {
                    res0: ResBlock::new(&(&q / "res0"), a, b, cond, cfg),
                    res1: ResBlock::new(&(&q / "res1"), b, b, cond, cfg),
                    down: (!last)
                        .then(|| layers::conv1d(&q / "sample", b as i64, b as i64, 3, 2, 1)),
                    up: None,
                }
            })
            .collect();
        let mid_dim = *dims.last().unwrap_or(&cfg.action_dim);
        let mid = (0..2)
            .map(|i| ResBlock::new(&(p / "mid" / i), mid_dim, mid_dim, cond, cfg))
            .collect();
        let up = pairs[1..]
            .iter()
            .rev()
            .enumerate()
            .map(|(i, &(a, b))| {
                let q = p / "up" / i;
                Level {
                    res0: ResBlock::new(&(&q / "res0"), 2 * b, a, cond, cfg),
                    res1: ResBlock::new(&(&q / "res1"), a, a, cond, cfg),
                    down: None,
                    up: Some(layers::conv_transpose1d(
                        &q / "sample",
                        a as i64,
                        a as i64,
                        4,
                        2,
                        1,
                    )),
                }
            })
            .collect();
        let start = cfg.down_dims[0];
        Self {
            step_embed: dsed,
            step1: layers::linear(p / "step1", dsed as i64, 4 * dsed as i64),
            step2: layers::linear(p / "step2", 4 * dsed as i64, dsed as i64),
            down,
            mid,
            up,
            final_block: Conv1dBlock::new(
                &(p / "final_block"),
                start,
                start,
                cfg.kernel,
                cfg.groups,
            ),
            final_conv: layers::conv1d(
                p / "final_conv",
                start as i64,
                cfg.action_dim as i64,
                1,
                1,
                0,
            ),
        }
    }

    /// Mish of the step embedding of every step of `ddim`'s inference schedule, in order:
    /// what the fast engines precompute their FiLM step terms from.
    pub fn schedule_step_features(&self, ddim: &crate::ddim::Ddim) -> Tensor {
        let ts: Vec<i64> = ddim.steps().iter().map(|s| s.t).collect();
        let device = self.step1.ws.device();
        self.step_embedding(&Tensor::from_slice(&ts).to_device(device))
            .mish()
    }

    /// The diffusion-step encoder: sinusoidal embedding → Linear → Mish → Linear.
    pub fn step_embedding(&self, t: &Tensor) -> Tensor {
        let e = sinusoidal_embedding(t, self.step_embed);
        self.step2.forward(&self.step1.forward(&e).mish())
    }

    /// `sample` (B, H, A), `t` (B,) int timesteps, `global_cond` (B, G) → predicted clean
    /// sample (B, H, A).
    pub fn forward(&self, sample: &Tensor, t: &Tensor, global_cond: &Tensor) -> Tensor {
        let cond = Tensor::cat(&[self.step_embedding(t), global_cond.shallow_clone()], -1);
        let mut x = sample.transpose(1, 2);
        let mut skips = Vec::with_capacity(self.down.len());
        for level in &self.down {
            x = level.res1.forward(&level.res0.forward(&x, &cond), &cond);
            skips.push(x.shallow_clone());
            if let Some(d) = &level.down {
                x = d.forward(&x);
            }
        }
        for block in &self.mid {
            x = block.forward(&x, &cond);
        }
        for level in &self.up {
            let skip = skips.pop().expect("one skip per up level");
            x = Tensor::cat(&[x, skip], 1);
            x = level.res1.forward(&level.res0.forward(&x, &cond), &cond);
            if let Some(u) = &level.up {
                x = u.forward(&x);
            }
        }
        self.final_conv
            .forward(&self.final_block.forward(&x))
            .transpose(1, 2)
    }
}
