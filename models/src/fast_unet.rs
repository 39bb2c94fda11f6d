//! Fast inference for the conditional U-Net: the same function as [`crate::unet::Unet`], laid out
//! for batch-1 sampling where the weights, not the arithmetic, are the cost.
//!
//! - Everything fixed across the DDIM steps is computed once: the step embeddings of the fixed
//!   schedule and their FiLM contributions at build time, the global condition's FiLM
//!   contribution once per chunk (FiLM is linear in Mish([t_emb ‖ z]) = [Mish(t_emb) ‖ Mish(z)]).
//! - FiLM is one fused multiply-add (`addcmul`) per block; no per-step linear layers remain.
//! - [`Precision::Bf16`]: every kernel-5 convolution and 1×1 residual of at least
//!   [`BF16_MIN_WEIGHTS`] weights is a single GEMM on a pre-packed (C_out, C_in·K) bfloat16
//!   matrix against the im2col of the (tiny, L ≤ 16) activation, so oneDNN runs its AMX
//!   weight-streaming matmul (`brg_matmul:avx10_1_512_amx`) on half the bytes; plain bf16
//!   *convolutions* are slower than f32 on this CPU, GEMMs are not. GroupNorm, Mish, FiLM and the
//!   DDIM update stay in f32; smaller layers use the native f32 convolution.
//!
//! The reference path stays the ground truth: tests compare both on the same noise.
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::ddim::{Ddim, DdimStep};
use crate::unet::{Conv1dBlock, ResBlock, Unet};

/// How actions are computed at inference.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Precision {
    /// The plain U-Net forward in f32 (training's forward; the ground truth).
    Reference,
    /// The fast layout in f32 (precomputed FiLM, native convolutions): same numbers as the
    /// reference up to summation order. The default on CUDA.
    F32,
    /// The fast layout with the large convolutions as bf16 GEMMs (the CPU default where the CPU
    /// has AMX-BF16 or AVX512-BF16); within 1e-2 of the reference in normalised action units.
    Bf16,
    /// The native engine with int8 weights (a scale per output channel) and f32 arithmetic, the
    /// last DDIM step in f32 (the CPU default on AVX2 CPUs without bf16 instructions, where
    /// streaming the weights bounds the U-Net); within 1e-2 of the reference. On the libtorch
    /// engine it runs as [`Precision::F32`].
    Int8,
}

impl std::str::FromStr for Precision {
    type Err = crate::error::ModelError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "reference" => Ok(Self::Reference),
            "f32" => Ok(Self::F32),
            "bf16" => Ok(Self::Bf16),
            "int8" => Ok(Self::Int8),
            _ => Err(crate::error::ModelError::UnknownName {
                what: "precision",
                name: s.into(),
                known: "reference, f32, bf16, int8".into(),
            }),
        }
    }
}

impl Precision {
    pub fn name(self) -> &'static str {
        match self {
            Self::Reference => "reference",
            Self::F32 => "f32",
            Self::Bf16 => "bf16",
            Self::Int8 => "int8",
        }
    }

    /// The fastest precision known to stay within tolerance on `device`: bf16 on a CPU with
    /// native bf16 matrix instructions; int8 on other CPUs with AVX2 (native engine,
    /// [`crate::native`]); f32 elsewhere.
    pub fn fastest_for(device: Device) -> Self {
        if device != Device::Cpu {
            Self::F32
        } else if cpu_has_bf16_matmul() {
            Self::Bf16
        } else if crate::native::NativeUnet::has_int8_weights() {
            Self::Int8
        } else {
            Self::F32
        }
    }
}

/// Which implementation runs a fast (non-reference) [`Precision`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Engine {
    /// [`FastUnet`]: libtorch operators on precomputed FiLM and pre-packed GEMM weights (any
    /// device: the CUDA path, and the CPU fallback where the native kernels do not apply).
    Libtorch,
    /// [`crate::native::NativeUnet`]: hand-written CPU kernels with no per-operator dispatch
    /// (the fastest on an AVX-512 or AVX2 CPU, where dispatch dominates the small layers).
    Native,
}

impl std::str::FromStr for Engine {
    type Err = crate::error::ModelError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "libtorch" => Ok(Self::Libtorch),
            "native" => Ok(Self::Native),
            _ => Err(crate::error::ModelError::UnknownName {
                what: "engine",
                name: s.into(),
                known: "libtorch, native".into(),
            }),
        }
    }
}

impl Engine {
    pub fn name(self) -> &'static str {
        match self {
            Self::Libtorch => "libtorch",
            Self::Native => "native",
        }
    }

    /// The faster engine for `cfg` on `device`: native on an AVX-512 or AVX2 CPU when it supports
    /// the widths (multiples of 16), libtorch otherwise. Native is faster wherever it runs: its
    /// kernels stream the same weight bytes as oneDNN's GEMMs, without the operator calls around
    /// them (figures: `models/NOTES.md`, `avp bench policy --engine native|libtorch`).
    pub fn default_for(device: Device, cfg: &crate::config::PolicyConfig) -> Self {
        use crate::native::NativeUnet;
        if NativeUnet::supports(cfg, device) && NativeUnet::has_vector_kernels() {
            Self::Native
        } else {
            Self::Libtorch
        }
    }
}

/// Whether this CPU has native bf16 matrix instructions (without them bf16 GEMMs are emulated
/// and slow). Detected like every kernel choice, by `is_x86_feature_detected!` (the native
/// kernels' `Isa`): AVX512-BF16. AMX-BF16 is not detectable on stable Rust, but every CPU with
/// it (Sapphire Rapids on) also has AVX512-BF16, so the answer is the same.
pub fn cpu_has_bf16_matmul() -> bool {
    crate::native::NativeUnet::has_bf16_dot()
}

/// A stride-1 convolution with "same" padding, in one of two layouts:
/// - f32: libtorch's own convolution (oneDNN's direct kernels; fewest operator calls), and
/// - bf16: a GEMM on a pre-packed (C_out, C_in·K) bf16 matrix against the im2col of the
///   activation. The activation is split into a bf16 head and a bf16 remainder that share the
///   GEMM (twice the columns, the same weight traffic), so only the weights' and the output's
///   rounding remain.
#[derive(Debug)]
struct PackedConv {
    /// f32: (C_out, C_in, K); bf16: (C_out, C_in·K).
    w: Tensor,
    /// f32 (C_out) for the native path, (C_out, 1) for the GEMM path.
    b: Tensor,
    k: i64,
    gemm: bool,
    split: bool,
}

/// Convolutions with fewer weights than this stay in f32 even on the bf16 path: below it the
/// native f32 kernel beats the GEMM layout's extra operator calls, above it the bf16 GEMM wins
/// (the crossover was measured per layer on an AMX CPU). In the `cpu` configuration this puts
/// the 256- and 384-channel levels on bf16 GEMMs, in `dp3` all but the first level.
pub const BF16_MIN_WEIGHTS: i64 = 1 << 18;
/// DDIM steps at the end of the schedule that the bf16 path runs in f32.
pub const TAIL_STEPS_F32: usize = 1;

/// From this size on the bf16 GEMM also carries the activation's bf16 remainder (see
/// [`PackedConv`]): these layers are bound by weight traffic, so the extra columns are free, and
/// they hold most of `dp3`'s weights (max deviation over a chunk 6.2e-3 with it, 9.5e-3 without).
pub const BF16_SPLIT_MIN_WEIGHTS: i64 = 1 << 20;

impl PackedConv {
    fn new(ws: &Tensor, bs: Option<&Tensor>, kind: Kind) -> Self {
        let size = ws.size();
        let (cout, k) = (size[0], size[2]);
        let n = ws.numel() as i64;
        let gemm = kind == Kind::BFloat16 && n >= BF16_MIN_WEIGHTS;
        let split = n >= BF16_SPLIT_MIN_WEIGHTS;
        let b = match bs {
            Some(b) => b.detach().to_kind(Kind::Float),
            None => Tensor::zeros([cout], (Kind::Float, ws.device())),
        };
        if gemm {
            Self {
                w: ws.detach().reshape([cout, -1]).to_kind(kind).contiguous(),
                b: b.view([cout, 1]),
                k,
                gemm,
                split,
            }
        } else {
            Self {
                w: ws.detach().contiguous(),
                b,
                k,
                gemm,
                split,
            }
        }
    }

    /// (B, C_in, L) f32 → (B, C_out, L) f32.
    fn apply(&self, x: &Tensor) -> Tensor {
        if !self.gemm {
            return x.conv1d(&self.w, Some(&self.b), [1], [self.k / 2], [1], 1);
        }
        let size = x.size();
        let (b, l) = (size[0], size[2]);
        // im2col: rows ci·K + k, matching weight.reshape(C_out, C_in·K); batch folded into columns.
        let cols = if self.k == 1 {
            x.shallow_clone()
        } else {
            x.unsqueeze(2)
                .im2col([1, self.k], [1, 1], [0, self.k / 2], [1, 1])
        };
        let cols = cols.permute([1, 0, 2]).reshape([-1, b * l]);
        let cout = self.w.size()[0];
        if !self.split {
            let y = self
                .w
                .mm(&cols.to_kind(Kind::BFloat16))
                .to_kind(Kind::Float)
                + &self.b;
            return y.view([cout, b, l]).permute([1, 0, 2]);
        }
        let hi = cols.to_kind(Kind::BFloat16);
        let lo = (&cols - &hi).to_kind(Kind::BFloat16);
        let y = self.w.mm(&Tensor::cat(&[hi, lo], 1)).to_kind(Kind::Float);
        (y.view([cout, 2, b * l])
            .sum_dim_intlist(1, false, Kind::Float)
            + &self.b)
            .view([cout, b, l])
            .permute([1, 0, 2])
    }
}

#[derive(Debug)]
struct Norm {
    w: Tensor,
    b: Tensor,
    groups: i64,
    eps: f64,
}

impl Norm {
    fn apply(&self, x: &Tensor) -> Tensor {
        x.group_norm(self.groups, Some(&self.w), Some(&self.b), self.eps, false)
    }
}

#[derive(Debug)]
struct FastConvBlock {
    conv: PackedConv,
    norm: Norm,
}

impl FastConvBlock {
    fn new(block: &Conv1dBlock, kind: Kind) -> Self {
        let gn = &block.norm;
        let c = gn.num_channels;
        let opts = (Kind::Float, block.conv.ws.device());
        Self {
            conv: PackedConv::new(&block.conv.ws, block.conv.bs.as_ref(), kind),
            norm: Norm {
                w: gn
                    .ws
                    .as_ref()
                    .map(|w| w.detach())
                    .unwrap_or_else(|| Tensor::ones([c], opts)),
                b: gn
                    .bs
                    .as_ref()
                    .map(|b| b.detach())
                    .unwrap_or_else(|| Tensor::zeros([c], opts)),
                groups: gn.num_groups,
                // tch's GroupNorm default, which the reference blocks use.
                eps: 1e-5,
            },
        }
    }

    fn apply(&self, x: &Tensor) -> Tensor {
        self.norm.apply(&self.conv.apply(x)).mish()
    }
}

#[derive(Debug)]
struct FastResBlock {
    block0: FastConvBlock,
    block1: FastConvBlock,
    residual: Option<PackedConv>,
    out: i64,
    /// (S, 2·C_out): the step-embedding part of FiLM (with the bias) for each inference step.
    film_steps: Tensor,
}

impl FastResBlock {
    fn new(block: &ResBlock, kind: Kind, step_feats: &Tensor, dsed: i64) -> Self {
        let wt = block.cond.ws.detach().narrow(1, 0, dsed);
        let mut film_steps = step_feats.matmul(&wt.tr());
        if let Some(b) = &block.cond.bs {
            film_steps += b.detach();
        }
        Self {
            block0: FastConvBlock::new(&block.block0, kind),
            block1: FastConvBlock::new(&block.block1, kind),
            residual: block
                .residual
                .as_ref()
                .map(|r| PackedConv::new(&r.ws, r.bs.as_ref(), kind)),
            out: block.out,
            film_steps,
        }
    }

    /// `film_z` (B, 2·C_out): the condition's part of FiLM for this chunk.
    fn apply(&self, x: &Tensor, step: i64, film_z: &Tensor) -> Tensor {
        let film = (film_z + self.film_steps.get(step)).view([-1, 2, self.out, 1]);
        let out = film
            .select(1, 1)
            .addcmul(&self.block0.apply(x), &film.select(1, 0));
        let out = self.block1.apply(&out);
        match &self.residual {
            Some(r) => out + r.apply(x),
            None => out + x,
        }
    }
}

/// The plain convolution used for the (small) down/up-sampling layers.
#[derive(Debug)]
struct Resample {
    w: Tensor,
    b: Option<Tensor>,
    transposed: bool,
}

impl Resample {
    fn apply(&self, x: &Tensor) -> Tensor {
        if self.transposed {
            x.conv_transpose1d(&self.w, self.b.as_ref(), [2], [1], [0], 1, [1])
        } else {
            x.conv1d(&self.w, self.b.as_ref(), [2], [1], [1], 1)
        }
    }
}

#[derive(Debug)]
struct FastLevel {
    res0: FastResBlock,
    res1: FastResBlock,
    resample: Option<Resample>,
}

/// The U-Net prepared for fast sampling on one DDIM schedule.
#[derive(Debug)]
pub struct FastUnet {
    precision: Precision,
    steps: Vec<DdimStep>,
    down: Vec<FastLevel>,
    mid: Vec<FastResBlock>,
    up: Vec<FastLevel>,
    final_block: FastConvBlock,
    final_conv: PackedConv,
    /// (Σ 2·C_out, G): every block's condition part of FiLM stacked, one GEMM per chunk.
    film_z_weight: Tensor,
    /// Row offsets of each block in `film_z_weight`, in traversal order.
    film_rows: Vec<i64>,
    dsed: i64,
    /// For bf16: the same U-Net in f32 (sharing the f32 weights, no copy) for the last DDIM step,
    /// whose clean-sample prediction *is* the action chunk, so its rounding is not averaged out
    /// by later steps.
    f32_tail: Option<Box<FastUnet>>,
}

impl FastUnet {
    /// Pack `unet`'s current weights for `ddim`'s schedule. `precision` must not be Reference.
    pub fn new(unet: &Unet, ddim: &Ddim, precision: Precision) -> Self {
        tch::no_grad(|| Self::build(unet, ddim, precision))
    }

    fn build(unet: &Unet, ddim: &Ddim, precision: Precision) -> Self {
        // int8 weights are the native engine's; here they run as f32.
        let precision = match precision {
            Precision::Int8 => Precision::F32,
            p => p,
        };
        let f32_tail = (precision == Precision::Bf16 && TAIL_STEPS_F32 > 0)
            .then(|| Box::new(Self::build(unet, ddim, Precision::F32)));
        let kind = if precision == Precision::Bf16 {
            Kind::BFloat16
        } else {
            Kind::Float
        };
        let steps = ddim.steps();
        let step_feats = unet.schedule_step_features(ddim);
        let dsed = unet.step_embed as i64;
        let block = |b: &ResBlock| FastResBlock::new(b, kind, &step_feats, dsed);
        let resample_down = |c: &tch::nn::Conv1D| Resample {
            w: c.ws.detach(),
            b: c.bs.as_ref().map(|b| b.detach()),
            transposed: false,
        };
        let resample_up = |c: &tch::nn::ConvTranspose1D| Resample {
            w: c.ws.detach(),
            b: c.bs.as_ref().map(|b| b.detach()),
            transposed: true,
        };
        let down = unet
            .down
            .iter()
            .map(|l| FastLevel {
                res0: block(&l.res0),
                res1: block(&l.res1),
                resample: l.down.as_ref().map(resample_down),
            })
            .collect();
        let mid = unet.mid.iter().map(block).collect();
        let up = unet
            .up
            .iter()
            .map(|l| FastLevel {
                res0: block(&l.res0),
                res1: block(&l.res1),
                resample: l.up.as_ref().map(resample_up),
            })
            .collect();
        let mut z_parts = Vec::new();
        let mut film_rows = Vec::new();
        let mut rows = 0;
        let mut add = |b: &ResBlock| {
            let w = b.cond.ws.detach();
            let g = w.size()[1] - dsed;
            film_rows.push(rows);
            rows += w.size()[0];
            z_parts.push(w.narrow(1, dsed, g));
        };
        for l in &unet.down {
            add(&l.res0);
            add(&l.res1);
        }
        unet.mid.iter().for_each(&mut add);
        for l in &unet.up {
            add(&l.res0);
            add(&l.res1);
        }
        film_rows.push(rows);
        Self {
            precision,
            steps,
            down,
            mid,
            up,
            final_block: FastConvBlock::new(&unet.final_block, kind),
            final_conv: PackedConv::new(
                &unet.final_conv.ws,
                unet.final_conv.bs.as_ref(),
                Kind::Float,
            ),
            film_z_weight: Tensor::cat(&z_parts, 0).contiguous(),
            film_rows,
            dsed,
            f32_tail,
        }
    }

    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// Each block's FiLM contribution of the global condition `z` (B, G), in traversal order.
    fn film_z(&self, z: &Tensor) -> Vec<Tensor> {
        let all = z.mish().matmul(&self.film_z_weight.tr());
        self.film_rows
            .windows(2)
            .map(|w| all.narrow(1, w[0], w[1] - w[0]))
            .collect()
    }

    /// One U-Net evaluation at inference step index `k` (into the schedule's steps).
    fn forward(&self, sample: &Tensor, k: i64, film: &[Tensor]) -> Tensor {
        let mut film = film.iter();
        let mut next = || film.next().expect("one FiLM term per block");
        let mut x = sample.transpose(1, 2);
        let mut skips = Vec::with_capacity(self.down.len());
        for level in &self.down {
            x = level.res0.apply(&x, k, next());
            x = level.res1.apply(&x, k, next());
            skips.push(x.shallow_clone());
            if let Some(r) = &level.resample {
                x = r.apply(&x);
            }
        }
        for block in &self.mid {
            x = block.apply(&x, k, next());
        }
        for level in &self.up {
            let skip = skips.pop().expect("one skip per up level");
            x = Tensor::cat(&[x, skip], 1);
            x = level.res0.apply(&x, k, next());
            x = level.res1.apply(&x, k, next());
            if let Some(r) = &level.resample {
                x = r.apply(&x);
            }
        }
        self.final_conv
            .apply(&self.final_block.apply(&x))
            .transpose(1, 2)
    }

    /// DDIM sampling from `noise` (B, H, A) conditioned on `z` (B, G) → normalised actions.
    pub fn sample(&self, z: &Tensor, noise: &Tensor) -> Tensor {
        tch::no_grad(|| {
            let film = self.film_z(z);
            let tail = self.f32_tail.as_ref().map(|t| (t, t.film_z(z)));
            let first_tail = self.steps.len().saturating_sub(TAIL_STEPS_F32);
            let mut x = noise.shallow_clone();
            for (k, step) in self.steps.iter().enumerate() {
                let x0 = match &tail {
                    Some((t, tfilm)) if k >= first_tail => t.forward(&x, k as i64, tfilm),
                    _ => self.forward(&x, k as i64, &film),
                };
                x = Ddim::step(step, &x, &x0);
            }
            x
        })
    }

    /// The step-embedding width this plan was built for.
    pub fn step_embed(&self) -> i64 {
        self.dsed
    }
}
