//! The native U-Net: the conditional U-Net's inference, the same function as
//! [`crate::unet::Unet`] sampled over the fixed DDIM schedule without libtorch.
//!
//! At batch 1 the `cpu` configuration's U-Net is ~54 M multiply-adds per step spread over ~30
//! layers of at most 16 time steps; through libtorch each residual block is ~30 operator calls
//! whose dispatch costs more than their arithmetic. Here a step is one pass over a precomputed
//! program:
//!
//! - every convolution (k5 "same", the stride-2 down-sampling, both phases of the transposed
//!   up-sampling, the 1×1 shortcuts) is one call of the register-blocked kernel of
//!   [`super::kernels`] on weights packed once at build time;
//! - GroupNorm → Mish → FiLM (or → + shortcut) is one fused pass ([`super::epilogue`]) that
//!   also writes the next layer's input layout;
//! - FiLM's step-embedding part is precomputed for the schedule's steps, its condition part once
//!   per chunk (one GEMV), so no linear layer runs per step;
//! - all activations live in one preallocated arena (the skip concatenations are two halves of
//!   one buffer, written in place), so a chunk allocates nothing but its result;
//! - with T threads, each computes the whole GroupNorm groups of its share of every layer's
//!   output channels, and the threads meet at a spin barrier between layers ([`super::team`]).
//!
//! Reduced precision, every DDIM step but the last [`TAIL_STEPS_F32`] (whose clean-sample
//! prediction *is* the chunk, so it runs in f32):
//! - [`Precision::Bf16`] on AVX512-BF16: the convolutions that [`Bf16Rule`] picks with bf16
//!   weights and activations (`vdpbf16ps`, f32 accumulation), as the libtorch fast path does;
//! - [`Precision::Bf16`] on AVX2 only: bf16 weights widened to f32 in registers;
//! - [`Precision::Int8`] (AVX2): int8 weights with a scale per output channel, f32 activations
//!   and arithmetic. Where the CPU has no bf16 instructions, streaming the weights from DRAM
//!   bounds the U-Net (the `cpu` U-Net's weights do not fit in a small L3), so a quarter of the
//!   bytes is the lever (figures: `models/NOTES.md`).
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use tch::{nn, Device, Tensor};

use super::aligned::AlignedVec;
use super::epilogue::{self, Epilogue, Norm, Residual, MAX_GROUPS};
use super::kernels::{ConvIo, ConvWeights, Form, Isa, LANES};
use super::team::{run_team, share, SpinBarrier};
use super::weights::{bias_values, values};
use crate::config::PolicyConfig;
use crate::ddim::{Ddim, DdimStep};
use crate::engine::{Precision, TAIL_STEPS_F32};
use crate::error::ModelError;
use crate::unet::{Conv1dBlock, ResBlock, Unet};

/// Which convolutions the bf16 path runs in bf16: those with at least `min_weights` weights and
/// at most `max_rows` output time steps.
///
/// bf16 only pays where a layer streams its weights: this CPU's `vdpbf16ps` retires 32
/// multiply-adds in ~1.4 cycles against 32 per cycle for two f32 FMAs, so layers with L ≥ 8
/// (8+ multiply-adds per weight, compute-bound) are faster in f32, while the L = 4 levels (4 per
/// weight, bound by what one core draws from L3) gain from half the bytes. On a `cpu` chunk this
/// rule beat both all-f32 and bf16 by weight count alone, with fewer rounded layers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Bf16Rule {
    pub min_weights: usize,
    pub max_rows: usize,
}

impl Default for Bf16Rule {
    fn default() -> Self {
        Self {
            min_weights: 1 << 18,
            max_rows: 4,
        }
    }
}

impl Bf16Rule {
    /// Every convolution in bf16 (tests use it to exercise the bf16 kernels on tiny networks).
    pub fn all() -> Self {
        Self {
            min_weights: 0,
            max_rows: usize::MAX,
        }
    }
}

/// A channel range of an activation buffer.
#[derive(Debug, Clone, Copy)]
struct View {
    buf: usize,
    ch0: usize,
    ch: usize,
}

/// A channel-major activation: `ch` rows of `lp` columns (time steps between `pad` zero columns
/// on each side), plus optionally its bf16 pairs.
#[derive(Debug)]
struct Buf {
    off: usize,
    lp: usize,
    ch: usize,
    bf: Option<usize>,
    wants_bf: bool,
}

/// Where everything lives in the two arenas.
#[derive(Debug, Default)]
struct Layout {
    bufs: Vec<Buf>,
    f32_len: usize,
    u32_len: usize,
    pad: usize,
}

impl Layout {
    fn alloc(&mut self, len: usize) -> usize {
        let off = self.f32_len;
        self.f32_len += len.next_multiple_of(LANES);
        off
    }

    fn buffer(&mut self, ch: usize, rows: usize) -> View {
        let lp = (rows + 2 * self.pad).next_multiple_of(LANES);
        let off = self.alloc(ch * lp);
        self.bufs.push(Buf {
            off,
            lp,
            ch,
            bf: None,
            wants_bf: false,
        });
        View {
            buf: self.bufs.len() - 1,
            ch0: 0,
            ch,
        }
    }

    /// Mark that a bf16 layer reads `v`.
    fn reads_bf16(&mut self, v: View, conv: &ConvWeights) {
        if conv.w16.is_some() {
            self.bufs[v.buf].wants_bf = true;
        }
    }

    fn finish(&mut self) {
        for b in &mut self.bufs {
            if b.wants_bf {
                b.bf = Some(self.u32_len);
                self.u32_len += (b.ch.div_ceil(2) * b.lp).next_multiple_of(LANES);
            }
        }
    }
}

/// GroupNorm plus how its channels are shared among threads: in units of whole groups that
/// start on a 16-channel panel.
#[derive(Debug)]
struct SharedNorm {
    norm: Norm,
    unit: usize,
}

impl SharedNorm {
    fn new(norm: Norm) -> Self {
        let c = norm.gamma.len();
        let cpg = c / norm.groups.max(1);
        let unit = lcm(cpg, LANES);
        let unit = if unit > 0 && c.is_multiple_of(unit) {
            unit
        } else {
            c
        };
        Self { norm, unit }
    }

    fn channels(&self, tid: usize, threads: usize) -> std::ops::Range<usize> {
        let units = share(self.norm.gamma.len() / self.unit.max(1), threads, tid);
        units.start * self.unit..units.end * self.unit
    }
}

fn lcm(a: usize, b: usize) -> usize {
    fn gcd(a: usize, b: usize) -> usize {
        if b == 0 {
            a
        } else {
            gcd(b, a % b)
        }
    }
    if a == 0 || b == 0 {
        0
    } else {
        a / gcd(a, b) * b
    }
}

fn panels_of(ch: &std::ops::Range<usize>) -> std::ops::Range<usize> {
    ch.start / LANES..ch.end.div_ceil(LANES)
}

#[derive(Debug)]
struct ResStage {
    conv0: ConvWeights,
    norm0: SharedNorm,
    conv1: ConvWeights,
    norm1: SharedNorm,
    residual: Option<ConvWeights>,
    /// Offset of this block's [scale ‖ shift] in a FiLM row.
    film: usize,
    cout: usize,
    rows: usize,
    src: View,
    hid: View,
    dst: View,
}

#[derive(Debug)]
enum Stage {
    Res(Box<ResStage>),
    /// Stride-2 down-sampling, or the two phases of the transposed up-sampling.
    Resample {
        convs: Vec<ConvWeights>,
        rows: usize,
        src: View,
        dst: View,
    },
    /// The final Conv1dBlock (no FiLM, no shortcut).
    Final {
        conv: Box<ConvWeights>,
        norm: SharedNorm,
        src: View,
        dst: View,
    },
}

impl Stage {
    /// "res 256→384 L=4", "down 128 L=16→8", "up 256 L=4→8", "final block 128 L=16".
    fn name(&self) -> String {
        match self {
            Stage::Res(r) => format!("res {}→{} L={}", r.conv0.cin, r.cout, r.rows),
            Stage::Resample { convs, rows, .. } => {
                let (kind, rows_in) = if convs.len() == 2 {
                    ("up", rows / 2)
                } else {
                    ("down", rows * 2)
                };
                format!("{kind} {} L={rows_in}→{rows}", convs[0].cin)
            }
            Stage::Final { conv, .. } => format!("final block {} L={}", conv.cin, conv.rows),
        }
    }
}

/// The scratch arenas of one chunk: its activations.
struct Scratch {
    f: AlignedVec<f32>,
    u: AlignedVec<u32>,
}

/// Raw arena pointers shared by the threads of a chunk (each writes disjoint channel panels
/// between two barriers).
#[derive(Clone, Copy)]
struct Arena {
    f: *mut f32,
    u: *mut u32,
}

// SAFETY: the team's threads only write disjoint output panels between barriers, and the
// barrier orders every write before every later read.
unsafe impl Send for Arena {}
// SAFETY: as above.
unsafe impl Sync for Arena {}

/// The U-Net packed for native sampling on one DDIM schedule.
pub struct NativeUnet {
    precision: Precision,
    isa: Isa,
    pad: usize,
    horizon: usize,
    action_dim: usize,
    cond_dim: usize,
    steps: Vec<DdimStep>,
    stages: Vec<Stage>,
    final_conv: ConvWeights,
    final_src: View,
    x_in: View,
    z_in: View,
    /// FiLM's condition part: (Σ 2·C_out) × G, as a 1-row convolution.
    film_z: ConvWeights,
    /// FiLM's step part (with the bias) per inference step, rows of `film_stride`.
    film_steps: AlignedVec<f32>,
    film_stride: usize,
    layout: Layout,
    /// Time-major scratch for convolution outputs, and for the 1×1 shortcuts.
    raw: usize,
    res: usize,
    raw_stride: usize,
    /// FiLM of the condition (one row) and of every step ([step][film_stride]).
    film_cond: usize,
    film_all: usize,
    work: Mutex<Scratch>,
    solo: SoloFallback,
}

/// Falls back to one thread while the scheduler keeps the team's threads on one CPU.
///
/// On a loaded machine Linux sometimes wakes the worker on the caller's CPU for a whole run;
/// the threads then take turns on one core and a chunk costs more than on one thread (one
/// thread's work plus a context switch per barrier). A chunk whose barrier waits
/// found the threads sharing a CPU at least half the time sends the next [`SOLO_CHUNKS`] chunks
/// to one thread; the one after probes the team again.
#[derive(Debug, Default)]
struct SoloFallback {
    chunks: AtomicUsize,
    solo_until: AtomicUsize,
}

/// Chunks run on one thread after a chunk whose threads shared a CPU.
const SOLO_CHUNKS: usize = 8;

impl SoloFallback {
    fn threads_for(&self, wanted: usize) -> usize {
        let chunk = self.chunks.fetch_add(1, Ordering::Relaxed);
        if wanted > 1 && chunk < self.solo_until.load(Ordering::Relaxed) {
            1
        } else {
            wanted
        }
    }

    fn record(&self, threads: usize, colocated_share: f64) {
        if threads > 1 && colocated_share >= 0.5 {
            let next = self.chunks.load(Ordering::Relaxed);
            self.solo_until.store(next + SOLO_CHUNKS, Ordering::Relaxed);
        }
    }
}

impl std::fmt::Debug for NativeUnet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NativeUnet")
            .field("precision", &self.precision)
            .field("stages", &self.stages.len())
            .field("isa", &self.isa)
            .finish()
    }
}

/// Builds the program while walking the U-Net in the reference forward's order.
struct Builder {
    layout: Layout,
    /// The bf16 rule, when the plan is bf16 and the CPU has AVX512-BF16.
    bf16: Option<Bf16Rule>,
    /// The form every U-Net convolution adds to its f32 weights on AVX2: widened bf16 (a bf16
    /// plan without AVX512-BF16) or int8 (an int8 plan). Without AVX-512 streaming the weights
    /// bounds every layer.
    avx2_form: Option<Form>,
    pad: usize,
    dsed: i64,
    step_feats: Tensor,
    film_z_parts: Vec<Tensor>,
    film_step_parts: Vec<Tensor>,
    film_len: usize,
    stages: Vec<Stage>,
    raw_stride: usize,
}

impl Builder {
    fn use_bf16(&self, weights: usize, rows: usize) -> bool {
        self.bf16
            .is_some_and(|r| weights >= r.min_weights && rows <= r.max_rows)
    }

    /// Records a packed layer's output width, and gives it the AVX2 reduced form (widened bf16
    /// or int8) that the plan runs.
    fn track(&mut self, conv: &mut ConvWeights) {
        self.raw_stride = self.raw_stride.max(conv.panels * LANES);
        match self.avx2_form {
            Some(Form::Bf16) => conv.add_widened_bf16(),
            Some(Form::Int8) => conv.add_int8(),
            _ => {}
        }
    }

    /// A stride-1 convolution with "same" padding over `rows` time steps.
    fn same_conv(&mut self, conv: &nn::Conv1D, rows: usize) -> Result<ConvWeights, ModelError> {
        let size = conv.ws.size();
        let (cout, cin, k) = (size[0] as usize, size[1] as usize, size[2] as usize);
        let w = values(&conv.ws)?;
        let cols = (0..k).map(|t| self.pad + t - k / 2).collect();
        let mut packed = ConvWeights::pack(
            cout,
            cin,
            cols,
            1,
            rows,
            (0, 1),
            &bias_values(conv.bs.as_ref(), cout)?,
            self.use_bf16(w.len(), rows),
            |co, ci, t| w[(co * cin + ci) * k + t],
        )
        .with_data_columns(self.pad, rows);
        self.track(&mut packed);
        Ok(packed)
    }

    fn norm(&self, block: &Conv1dBlock) -> Result<SharedNorm, ModelError> {
        let gn = &block.norm;
        let c = gn.num_channels as usize;
        let gamma = match &gn.ws {
            Some(w) => values(w)?,
            None => vec![1.0; c],
        };
        Ok(SharedNorm::new(Norm {
            gamma,
            beta: bias_values(gn.bs.as_ref(), c)?,
            groups: gn.num_groups as usize,
            // tch's GroupNorm default, which the reference blocks use.
            eps: 1e-5,
        }))
    }

    /// A residual block reading `src` into `dst` (allocated when None).
    fn res(
        &mut self,
        b: &ResBlock,
        src: View,
        rows: usize,
        dst: Option<View>,
    ) -> Result<View, ModelError> {
        let cout = b.out as usize;
        let conv0 = self.same_conv(&b.block0.conv, rows)?;
        let conv1 = self.same_conv(&b.block1.conv, rows)?;
        let residual = match &b.residual {
            Some(r) => Some(self.same_conv(r, rows)?),
            None => None,
        };
        let hid = self.layout.buffer(cout, rows);
        let dst = dst.unwrap_or_else(|| self.layout.buffer(cout, rows));
        self.layout.reads_bf16(src, &conv0);
        self.layout.reads_bf16(hid, &conv1);
        if let Some(r) = &residual {
            self.layout.reads_bf16(src, r);
        }
        // FiLM = W[:, :dsed]·Mish(t_emb) + b (per step, now) + W[:, dsed:]·Mish(z) (per chunk).
        let w = b.cond.ws.detach();
        let g = w.size()[1] - self.dsed;
        let mut steps = self.step_feats.matmul(&w.narrow(1, 0, self.dsed).tr());
        if let Some(bias) = &b.cond.bs {
            steps += bias.detach();
        }
        self.film_step_parts.push(steps);
        self.film_z_parts.push(w.narrow(1, self.dsed, g));
        let film = self.film_len;
        self.film_len += 2 * cout;
        self.stages.push(Stage::Res(Box::new(ResStage {
            conv0,
            norm0: self.norm(&b.block0)?,
            conv1,
            norm1: self.norm(&b.block1)?,
            residual,
            film,
            cout,
            rows,
            src,
            hid,
            dst,
        })));
        Ok(dst)
    }

    /// Conv1d(C, C, 3, stride 2, padding 1) from `rows` to `rows / 2` time steps.
    fn down(&mut self, conv: &nn::Conv1D, src: View, rows: usize) -> Result<View, ModelError> {
        let size = conv.ws.size();
        let (cout, cin) = (size[0] as usize, size[1] as usize);
        let w = values(&conv.ws)?;
        let cols = (0..3).map(|t| self.pad + t - 1).collect();
        let mut packed = ConvWeights::pack(
            cout,
            cin,
            cols,
            2,
            rows / 2,
            (0, 1),
            &bias_values(conv.bs.as_ref(), cout)?,
            self.use_bf16(w.len(), rows / 2),
            |co, ci, t| w[(co * cin + ci) * 3 + t],
        )
        .with_data_columns(self.pad, rows);
        self.track(&mut packed);
        self.layout.reads_bf16(src, &packed);
        let dst = self.layout.buffer(cout, rows / 2);
        self.stages.push(Stage::Resample {
            convs: vec![packed],
            rows: rows / 2,
            src,
            dst,
        });
        Ok(dst)
    }

    /// ConvTranspose1d(C, C, 4, stride 2, padding 1) from `rows` to `2·rows` time steps, as two
    /// 2-tap convolutions: y[2m] = W₁x[m] + W₃x[m−1], y[2m+1] = W₀x[m+1] + W₂x[m].
    fn up(
        &mut self,
        conv: &nn::ConvTranspose1D,
        src: View,
        rows: usize,
        dst: View,
    ) -> Result<(), ModelError> {
        let size = conv.ws.size();
        let (cin, cout) = (size[0] as usize, size[1] as usize);
        let w = values(&conv.ws)?;
        let bias = bias_values(conv.bs.as_ref(), cout)?;
        let bf16 = self.use_bf16(w.len(), rows);
        let pad = self.pad;
        let mut convs = Vec::new();
        for (phase, taps, cols) in [(0, [1, 3], [pad, pad - 1]), (1, [0, 2], [pad + 1, pad])] {
            let mut packed = ConvWeights::pack(
                cout,
                cin,
                cols.to_vec(),
                1,
                rows,
                (phase, 2),
                &bias,
                bf16,
                |co, ci, t| w[(ci * cout + co) * 4 + taps[t]],
            )
            .with_data_columns(pad, rows);
            self.track(&mut packed);
            self.layout.reads_bf16(src, &packed);
            convs.push(packed);
        }
        self.stages.push(Stage::Resample {
            convs,
            rows: 2 * rows,
            src,
            dst,
        });
        Ok(())
    }
}

/// The input of an up level: [its input ‖ the skip of a down level], both halves of one
/// buffer, written in place by their producers.
#[derive(Debug, Clone, Copy)]
struct Concat {
    x: View,
    skip: View,
    whole: View,
}

impl Builder {
    /// One [`Concat`] per up level j, whose skip is down level n_down − 1 − j's output.
    fn concat_buffers(
        &mut self,
        unet: &Unet,
        cfg: &PolicyConfig,
    ) -> Result<Vec<Concat>, ModelError> {
        let n_down = unet.down.len();
        let mut rows = cfg.horizon >> n_down.saturating_sub(1);
        let mut x_ch = *cfg.down_dims.last().unwrap_or(&cfg.action_dim);
        let mut concat = Vec::new();
        for (j, level) in unet.up.iter().enumerate() {
            let skip_ch = n_down
                .checked_sub(1 + j)
                .and_then(|i| cfg.down_dims.get(i))
                .copied()
                .ok_or_else(|| {
                    ModelError::BadConfig("U-Net has more up than down levels".into())
                })?;
            let whole = self.layout.buffer(x_ch + skip_ch, rows);
            concat.push(Concat {
                x: View { ch: x_ch, ..whole },
                skip: View {
                    ch0: x_ch,
                    ch: skip_ch,
                    ..whole
                },
                whole,
            });
            x_ch = level.res1.out as usize;
            rows *= 2;
        }
        Ok(concat)
    }

    /// The down levels, the middle blocks and the up levels, from `x` (`rows` time steps); returns
    /// the last up level's output and its length.
    fn levels(
        &mut self,
        unet: &Unet,
        mut x: View,
        mut rows: usize,
        concat: &[Concat],
    ) -> Result<(View, usize), ModelError> {
        if unet.mid.is_empty() && !concat.is_empty() {
            // The last middle block is what writes the first up level's input in place.
            return Err(ModelError::BadConfig("U-Net without middle blocks".into()));
        }
        let n_down = unet.down.len();
        for (i, level) in unet.down.iter().enumerate() {
            let skip = n_down
                .checked_sub(1 + i)
                .and_then(|j| concat.get(j))
                .map(|c| c.skip);
            x = self.res(&level.res0, x, rows, None)?;
            x = self.res(&level.res1, x, rows, skip)?;
            if let Some(d) = &level.down {
                x = self.down(d, x, rows)?;
                rows /= 2;
            }
        }
        for (i, block) in unet.mid.iter().enumerate() {
            let last = i + 1 == unet.mid.len();
            let dst = concat.first().filter(|_| last).map(|c| c.x);
            x = self.res(block, x, rows, dst)?;
        }
        for (j, level) in unet.up.iter().enumerate() {
            x = concat.get(j).map(|c| c.whole).unwrap_or(x);
            x = self.res(&level.res0, x, rows, None)?;
            x = self.res(&level.res1, x, rows, None)?;
            if let Some(u) = &level.up {
                let dst = match concat.get(j + 1) {
                    Some(c) => c.x,
                    None => self.layout.buffer(level.res1.out as usize, 2 * rows),
                };
                self.up(u, x, rows, dst)?;
                x = dst;
                rows *= 2;
            }
        }
        Ok((x, rows))
    }

    /// The final Conv1dBlock as a stage, and the final 1×1 convolution with its input.
    fn final_stage(
        &mut self,
        unet: &Unet,
        x: View,
        rows: usize,
    ) -> Result<(ConvWeights, View), ModelError> {
        let conv = self.same_conv(&unet.final_block.conv, rows)?;
        self.layout.reads_bf16(x, &conv);
        let dst = self.layout.buffer(conv.panels * LANES, rows);
        let norm = self.norm(&unet.final_block)?;
        self.stages.push(Stage::Final {
            conv: Box::new(conv),
            norm,
            src: x,
            dst,
        });
        let final_conv = self.same_conv(&unet.final_conv, rows)?;
        let src = View {
            ch: unet.final_block.norm.num_channels as usize,
            ..dst
        };
        Ok((final_conv, src))
    }
}

impl NativeUnet {
    /// Whether this path can run `cfg` on `device` (CPU; widths in whole 16-channel panels).
    pub fn supports(cfg: &PolicyConfig, device: Device) -> bool {
        device == Device::Cpu
            && cfg.down_dims.iter().all(|c| c.is_multiple_of(LANES))
            && cfg.groups <= MAX_GROUPS
    }

    /// Whether this CPU runs the vector kernels (else the portable loops, correct but slow).
    pub fn has_vector_kernels() -> bool {
        Isa::detect().vector()
    }

    /// Whether this CPU has bf16 dot products (AVX512-BF16).
    pub fn has_bf16_dot() -> bool {
        Isa::detect().avx512_bf16
    }

    /// Whether this CPU runs [`Precision::Int8`] (AVX2 and FMA).
    pub fn has_int8_weights() -> bool {
        Isa::detect().avx2_fma
    }

    /// Pack `unet`'s current weights for `ddim`'s schedule (`precision` F32, Bf16 or Int8, with the
    /// default [`Bf16Rule`]).
    pub fn new(
        unet: &Unet,
        cfg: &PolicyConfig,
        ddim: &Ddim,
        precision: Precision,
    ) -> Result<Self, ModelError> {
        Self::with_rule(unet, cfg, ddim, precision, Bf16Rule::default())
    }

    /// As [`new`](Self::new) with a given choice of bf16 layers.
    pub fn with_rule(
        unet: &Unet,
        cfg: &PolicyConfig,
        ddim: &Ddim,
        precision: Precision,
        rule: Bf16Rule,
    ) -> Result<Self, ModelError> {
        tch::no_grad(|| Self::build(unet, cfg, ddim, precision, rule, Isa::detect()))
    }

    fn build(
        unet: &Unet,
        cfg: &PolicyConfig,
        ddim: &Ddim,
        precision: Precision,
        rule: Bf16Rule,
        isa: Isa,
    ) -> Result<Self, ModelError> {
        if !Self::supports(cfg, Device::Cpu) {
            return Err(ModelError::BadConfig(format!(
                "the native U-Net needs widths in multiples of {LANES} and at most {MAX_GROUPS} groups"
            )));
        }
        if precision == Precision::Int8 && !isa.avx2_fma {
            return Err(ModelError::BadConfig(
                "int8 weights need a CPU with AVX2 and FMA".into(),
            ));
        }
        let steps = ddim.steps();
        let step_feats = unet.schedule_step_features(ddim);
        let pad = (cfg.kernel / 2).max(1);
        let mut b = Builder {
            layout: Layout {
                pad,
                ..Default::default()
            },
            bf16: (precision == Precision::Bf16 && isa.avx512_bf16).then_some(rule),
            avx2_form: match precision {
                Precision::Bf16 if isa.widened_bf16_weights() => Some(Form::Bf16),
                Precision::Int8 => Some(Form::Int8),
                _ => None,
            },
            pad,
            dsed: unet.step_embed as i64,
            step_feats,
            film_z_parts: Vec::new(),
            film_step_parts: Vec::new(),
            film_len: 0,
            stages: Vec::new(),
            raw_stride: LANES,
        };
        let h = cfg.horizon;
        let x_in = b.layout.buffer(cfg.action_dim, h);
        let concat = b.concat_buffers(unet, cfg)?;
        let (x, rows) = b.levels(unet, x_in, h, &concat)?;
        let (final_conv, final_src) = b.final_stage(unet, x, rows)?;
        let (film_z, film_steps, film_stride) = Self::film(&b)?;
        let cond_dim = film_z.cin;
        let z_in = b.layout.buffer(cond_dim, 1);
        let raw_rows = h.max(1);
        let raw = b.layout.alloc(raw_rows * b.raw_stride);
        let res = b.layout.alloc(raw_rows * b.raw_stride);
        let film_cond = b.layout.alloc(film_stride);
        let film_all = b.layout.alloc(steps.len() * film_stride);
        // The sample and the condition are written in f32 only (by `sample`).
        b.layout.bufs[x_in.buf].wants_bf = false;
        b.layout.bufs[z_in.buf].wants_bf = false;
        b.layout.finish();
        let work = Mutex::new(Scratch {
            f: AlignedVec::zeroed(b.layout.f32_len),
            u: AlignedVec::zeroed(b.layout.u32_len.max(1)),
        });
        Ok(Self {
            precision,
            isa,
            pad,
            horizon: h,
            action_dim: cfg.action_dim,
            cond_dim,
            steps,
            stages: b.stages,
            final_conv,
            final_src,
            x_in,
            z_in,
            film_z,
            film_steps,
            film_stride,
            raw_stride: b.raw_stride,
            layout: b.layout,
            raw,
            res,
            film_cond,
            film_all,
            work,
            solo: SoloFallback::default(),
        })
    }

    /// FiLM's condition part as a 1-row convolution, and its step part per inference step.
    fn film(b: &Builder) -> Result<(ConvWeights, AlignedVec<f32>, usize), ModelError> {
        let wz = Tensor::cat(&b.film_z_parts, 0);
        let (rows, g) = (wz.size()[0] as usize, wz.size()[1] as usize);
        let w = values(&wz)?;
        let film_z = ConvWeights::pack(
            rows,
            g,
            vec![b.pad],
            1,
            1,
            (0, 1),
            &[],
            false,
            |co, ci, _| w[co * g + ci],
        );
        let stride = film_z.panels * LANES;
        let steps = values(&Tensor::cat(&b.film_step_parts, 1))?;
        let n_steps = steps.len() / rows.max(1);
        let mut film_steps = AlignedVec::zeroed(n_steps * stride);
        for (k, row) in steps.chunks(rows).enumerate() {
            film_steps.as_mut_slice()[k * stride..k * stride + rows].copy_from_slice(row);
        }
        Ok((film_z, film_steps, stride))
    }

    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// DDIM sampling from `noise` (H·A, time-major) conditioned on `z` (G) → normalised actions
    /// (H·A), on `threads` threads.
    pub fn sample(&self, z: &[f32], noise: &[f32], threads: usize) -> Result<Vec<f32>, ModelError> {
        let (h, a) = (self.horizon, self.action_dim);
        if z.len() != self.cond_dim || noise.len() != h * a {
            return Err(ModelError::BadConfig(format!(
                "native U-Net: condition {} (expected {}), noise {} (expected {})",
                z.len(),
                self.cond_dim,
                noise.len(),
                h * a
            )));
        }
        let mut guard = self.work.lock().unwrap_or_else(|e| e.into_inner());
        let work = &mut *guard;
        let arena = Arena {
            f: work.f.as_mut_ptr(),
            u: work.u.as_mut_ptr(),
        };
        // SAFETY: single-threaded here; the views lie inside the arena by construction.
        unsafe {
            let x = self.f32_ptr(arena, self.x_in);
            let lp = self.lp(self.x_in);
            for (i, v) in noise.iter().enumerate() {
                *x.add((i % a) * lp + self.pad + i / a) = *v;
            }
            let zp = self.f32_ptr(arena, self.z_in);
            let lp = self.lp(self.z_in);
            for (c, v) in z.iter().enumerate() {
                *zp.add(c * lp + self.pad) = epilogue::mish(*v);
            }
        }
        let threads = self.solo.threads_for(threads.max(1));
        let barrier = SpinBarrier::new(threads);
        run_team(threads, &barrier, |tid| {
            // SAFETY: see `Arena`; every thread runs the same program and meets the barrier.
            unsafe { self.program(arena, &barrier, tid, threads) }
        });
        self.solo.record(threads, barrier.colocated_share());
        let mut out = vec![0f32; h * a];
        // SAFETY: the team has finished.
        unsafe {
            let x = self.f32_ptr(arena, self.x_in);
            let lp = self.lp(self.x_in);
            for (i, v) in out.iter_mut().enumerate() {
                *v = *x.add((i % a) * lp + self.pad + i / a);
            }
        }
        Ok(out)
    }

    /// [`sample`](Self::sample) on tensors: `z` (B, G), `noise` (B, H, A) → (B, H, A), one batch
    /// row at a time.
    pub fn sample_tensor(
        &self,
        z: &Tensor,
        noise: &Tensor,
        threads: usize,
    ) -> Result<Tensor, ModelError> {
        let b = noise.size().first().copied().unwrap_or(1);
        let zs = values(z)?;
        let ns = values(noise)?;
        let (g, n) = (self.cond_dim, self.horizon * self.action_dim);
        let mut out = Vec::with_capacity(ns.len());
        for i in 0..b as usize {
            let (zi, ni) = (zs.get(i * g..(i + 1) * g), ns.get(i * n..(i + 1) * n));
            match (zi, ni) {
                (Some(zi), Some(ni)) => out.extend(self.sample(zi, ni, threads)?),
                _ => {
                    return Err(ModelError::BadConfig(
                        "native U-Net: batch sizes differ".into(),
                    ))
                }
            }
        }
        Ok(Tensor::from_slice(&out)
            .view(noise.size().as_slice())
            .to_device(noise.device()))
    }

    fn lp(&self, v: View) -> usize {
        self.layout.bufs[v.buf].lp
    }

    /// # Safety
    /// `arena` must be this plan's workspace.
    unsafe fn f32_ptr(&self, arena: Arena, v: View) -> *mut f32 {
        let b = &self.layout.bufs[v.buf];
        unsafe { arena.f.add(b.off + v.ch0 * b.lp) }
    }

    /// The bf16 pairs of `v`, or null when it has none or `bf16` is off.
    unsafe fn bf_ptr(&self, arena: Arena, v: View, bf16: bool) -> *mut u32 {
        let b = &self.layout.bufs[v.buf];
        match (bf16, b.bf) {
            (true, Some(off)) => unsafe { arena.u.add(off + v.ch0 / 2 * b.lp) },
            _ => std::ptr::null_mut(),
        }
    }

    unsafe fn io(&self, arena: Arena, src: View, out: usize, bf16: bool) -> ConvIo {
        unsafe {
            ConvIo {
                src: self.f32_ptr(arena, src),
                src_bf: self.bf_ptr(arena, src, bf16),
                src_lp: self.lp(src),
                out: arena.f.add(out),
                out_stride: self.raw_stride,
            }
        }
    }

    unsafe fn epilogue(&self, arena: Arena, rows: usize, dst: View, bf16: bool) -> Epilogue {
        unsafe {
            Epilogue {
                raw: arena.f.add(self.raw),
                raw_stride: self.raw_stride,
                rows,
                film: None,
                residual: Residual::None,
                dst: self.f32_ptr(arena, dst),
                dst_lp: self.lp(dst),
                col0: self.pad,
                dst_bf: self.bf_ptr(arena, dst, bf16),
            }
        }
    }

    /// The weights DDIM step `k` runs on: the plan's reduced form, except the last
    /// [`TAIL_STEPS_F32`] step(s) in f32, whose clean-sample prediction *is* the chunk.
    fn step_form(&self, k: usize) -> Form {
        if k + TAIL_STEPS_F32 >= self.steps.len() {
            return Form::F32;
        }
        match self.precision {
            Precision::Bf16 => Form::Bf16,
            Precision::Int8 => Form::Int8,
            Precision::F32 | Precision::Reference => Form::F32,
        }
    }

    /// The whole chunk on thread `tid` of `threads`.
    unsafe fn program(&self, arena: Arena, barrier: &SpinBarrier, tid: usize, threads: usize) {
        unsafe {
            self.film_rows(arena, tid, threads);
            barrier.wait();
            for (k, step) in self.steps.iter().enumerate() {
                let form = self.step_form(k);
                for stage in &self.stages {
                    self.stage(stage, arena, k, form, barrier, tid, threads);
                }
                if tid == 0 {
                    self.ddim_update(arena, step);
                }
                barrier.wait();
            }
        }
    }

    /// FiLM rows of every step: step part + W_z·Mish(z), on this thread's share of columns.
    unsafe fn film_rows(&self, arena: Arena, tid: usize, threads: usize) {
        let panels = share(self.film_z.panels, threads, tid);
        unsafe {
            let io = ConvIo {
                src: self.f32_ptr(arena, self.z_in),
                src_bf: std::ptr::null(),
                src_lp: self.lp(self.z_in),
                out: arena.f.add(self.film_cond),
                out_stride: self.film_stride,
            };
            self.film_z.run(&io, panels.clone(), Form::F32, self.isa);
            let cond = arena.f.add(self.film_cond);
            let steps = self.film_steps.as_ptr();
            let all = arena.f.add(self.film_all);
            for k in 0..self.steps.len() {
                for j in panels.start * LANES..panels.end * LANES {
                    let at = k * self.film_stride + j;
                    *all.add(at) = *steps.add(at) + *cond.add(j);
                }
            }
        }
    }

    #[allow(clippy::too_many_arguments)]
    unsafe fn stage(
        &self,
        stage: &Stage,
        arena: Arena,
        k: usize,
        form: Form,
        barrier: &SpinBarrier,
        tid: usize,
        threads: usize,
    ) {
        let isa = self.isa;
        // bf16 activations: read and written where an AVX512-BF16 layer reads them.
        let bf16 = form == Form::Bf16;
        unsafe {
            match stage {
                Stage::Res(r) => {
                    let ch = r.norm0.channels(tid, threads);
                    let panels = panels_of(&ch);
                    r.conv0.run(
                        &self.io(arena, r.src, self.raw, bf16),
                        panels.clone(),
                        form,
                        isa,
                    );
                    let film = arena.f.add(self.film_all + k * self.film_stride + r.film);
                    let mut e = self.epilogue(arena, r.rows, r.hid, bf16);
                    e.film = Some((film, film.add(r.cout)));
                    epilogue::apply(&e, Some(&r.norm0.norm), ch.clone(), isa);
                    barrier.wait();
                    r.conv1.run(
                        &self.io(arena, r.hid, self.raw, bf16),
                        panels.clone(),
                        form,
                        isa,
                    );
                    let mut e = self.epilogue(arena, r.rows, r.dst, bf16);
                    e.residual = match &r.residual {
                        Some(conv) => {
                            conv.run(&self.io(arena, r.src, self.res, bf16), panels, form, isa);
                            Residual::TimeMajor {
                                ptr: arena.f.add(self.res),
                                stride: self.raw_stride,
                            }
                        }
                        None => Residual::ChannelMajor {
                            ptr: self.f32_ptr(arena, r.src),
                            lp: self.lp(r.src),
                            col0: self.pad,
                        },
                    };
                    epilogue::apply(&e, Some(&r.norm1.norm), ch, isa);
                }
                Stage::Resample {
                    convs,
                    rows,
                    src,
                    dst,
                } => {
                    let panels = share(convs[0].panels, threads, tid);
                    for conv in convs {
                        conv.run(
                            &self.io(arena, *src, self.raw, bf16),
                            panels.clone(),
                            form,
                            isa,
                        );
                    }
                    let ch = panels.start * LANES..(panels.end * LANES).min(dst.ch);
                    let e = self.epilogue(arena, *rows, *dst, bf16);
                    epilogue::apply(&e, None, ch, isa);
                }
                Stage::Final {
                    conv,
                    norm,
                    src,
                    dst,
                } => {
                    let ch = norm.channels(tid, threads);
                    conv.run(
                        &self.io(arena, *src, self.raw, bf16),
                        panels_of(&ch),
                        form,
                        isa,
                    );
                    let e = self.epilogue(arena, conv.rows, *dst, false);
                    epilogue::apply(&e, Some(&norm.norm), ch, isa);
                }
            }
        }
        barrier.wait();
    }

    /// The final 1×1 convolution (x̂0) and the DDIM update of the sample, on one thread.
    unsafe fn ddim_update(&self, arena: Arena, step: &DdimStep) {
        let (h, a) = (self.horizon, self.action_dim);
        unsafe {
            let io = self.io(arena, self.final_src, self.raw, false);
            self.final_conv
                .run(&io, 0..self.final_conv.panels, Form::F32, self.isa);
            let x = self.f32_ptr(arena, self.x_in);
            let lp = self.lp(self.x_in);
            let x0 = arena.f.add(self.raw);
            // f32 coefficients, as the reference's tensor-by-scalar products.
            let (prev, eps, at) = (
                step.sqrt_alpha_prev as f32,
                step.eps_scale as f32,
                step.sqrt_alpha_t as f32,
            );
            for t in 0..h {
                for c in 0..a {
                    let xi = x.add(c * lp + self.pad + t);
                    let p = *x0.add(t * self.raw_stride + c);
                    *xi = p.clamp(-1.0, 1.0) * prev + (*xi - p * at) * eps;
                }
            }
        }
    }

    /// Single-threaded time of each stage of one U-Net step (µs, median of `reps`), after a
    /// chunk has been sampled from `z` and `noise`: where a step's time goes.
    pub fn profile_stages(
        &self,
        z: &[f32],
        noise: &[f32],
        reps: usize,
    ) -> Result<Vec<(String, f64)>, ModelError> {
        self.sample(z, noise, 1)?;
        let mut guard = self.work.lock().unwrap_or_else(|e| e.into_inner());
        let arena = Arena {
            f: guard.f.as_mut_ptr(),
            u: guard.u.as_mut_ptr(),
        };
        let barrier = SpinBarrier::new(1);
        let form = self.step_form(0);
        let mut out = Vec::new();
        for stage in &self.stages {
            let mut times: Vec<f64> = (0..reps.max(1))
                .map(|_| {
                    let start = std::time::Instant::now();
                    // SAFETY: one thread, this plan's arena.
                    unsafe { self.stage(stage, arena, 0, form, &barrier, 0, 1) };
                    start.elapsed().as_secs_f64() * 1e6
                })
                .collect();
            times.sort_by(|a, b| a.total_cmp(b));
            out.push((stage.name(), times[times.len() / 2]));
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::FusionKind;
    use crate::policy_net::PolicyNet;

    /// The vector kernels and epilogues against the portable loops, over a whole chunk.
    #[test]
    fn vector_and_portable_plans_agree() {
        if !Isa::detect().vector() {
            println!("SKIPPED: no AVX-512 or AVX2 on this CPU");
            return;
        }
        tch::set_num_threads(1);
        tch::manual_seed(3);
        let cfg = PolicyConfig::tiny();
        let vs = nn::VarStore::new(Device::Cpu);
        let net = PolicyNet::new(&vs.root(), &cfg, FusionKind::Hierarchical);
        let ddim = Ddim::new(cfg.train_steps, cfg.inference_steps);
        let z: Vec<f32> = (0..cfg.fused_dim(FusionKind::Hierarchical))
            .map(|i| (i as f32 * 0.37).sin())
            .collect();
        let noise: Vec<f32> = (0..cfg.horizon * cfg.action_dim)
            .map(|i| (i as f32 * 0.73).cos())
            .collect();
        let build = |isa| {
            tch::no_grad(|| {
                NativeUnet::build(&net.unet, &cfg, &ddim, Precision::F32, Bf16Rule::all(), isa)
            })
            .unwrap()
        };
        let fast = build(Isa::detect()).sample(&z, &noise, 2).unwrap();
        let slow = build(Isa::portable()).sample(&z, &noise, 1).unwrap();
        let worst = fast
            .iter()
            .zip(&slow)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-5, "vector vs portable: {worst}");
    }
}
