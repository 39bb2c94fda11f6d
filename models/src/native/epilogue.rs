//! What follows a convolution in the U-Net, fused into one pass over its (time-major) output:
//! GroupNorm → Mish → FiLM (first conv of a residual block) or GroupNorm → Mish → + residual
//! (second conv), and the transposed store into the next layer's channel-major input, in f32
//! and, where a bf16 layer reads it, as bf16 pairs.
//!
//! The loops work on 16 consecutive channels of one time step, written as plain arrays so that
//! the compiler vectorises them; [`apply`] compiles them for AVX-512 when the CPU has it.
use super::kernels::{to_bf16, Isa, LANES};

/// Most GroupNorm groups a plan may have (the per-group statistics live on the stack).
pub(crate) const MAX_GROUPS: usize = 64;

/// A GroupNorm's affine parameters.
#[derive(Debug)]
pub(crate) struct Norm {
    pub gamma: Vec<f32>,
    pub beta: Vec<f32>,
    pub groups: usize,
    pub eps: f32,
}

/// What is added after Mish.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Residual {
    None,
    /// Time-major, like the convolution output (a 1×1 convolution's result).
    TimeMajor {
        ptr: *const f32,
        stride: usize,
    },
    /// The block's own (channel-major) input, for an identity shortcut.
    ChannelMajor {
        ptr: *const f32,
        lp: usize,
        col0: usize,
    },
}

/// One fused epilogue over the output channels of one thread.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Epilogue {
    /// Time-major convolution output, bias included: time t, channel c at `raw + t·stride + c`.
    pub raw: *const f32,
    pub raw_stride: usize,
    pub rows: usize,
    /// FiLM scale and shift per channel (this step's), or none.
    pub film: Option<(*const f32, *const f32)>,
    pub residual: Residual,
    /// Channel-major destination: channel c, time t at `dst + c·dst_lp + col0 + t`.
    pub dst: *mut f32,
    pub dst_lp: usize,
    pub col0: usize,
    /// bf16 pairs of the destination (channels 2i, 2i+1 at `dst_bf + i·dst_lp + col0 + t`), or
    /// null when no bf16 layer reads it this step.
    pub dst_bf: *mut u32,
}

/// e^x for x ≤ 88 (≈ 2 ulp): 2^n · p(r) with n = round(x·log2 e), |r| ≤ ln2 / 2, p of degree 6.
/// Plain arithmetic (no libm call) so that it vectorises.
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Adding and subtracting 1.5·2^23 rounds to the nearest integer.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let n = (x * LOG2E + ROUND) - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    p * f32::from_bits((((n as i32) + 127) << 23) as u32)
}

/// Mish(y) = y·tanh(softplus(y)) = y·n/(n + 2) with n = e^y(e^y + 2); past y = 20 the factor is 1
/// in f32 (PyTorch's softplus threshold), and clamping there keeps n finite.
#[inline(always)]
pub(crate) fn mish(y: f32) -> f32 {
    let e = exp(y.min(20.0));
    let n = e * (e + 2.0);
    y * (n / (n + 2.0))
}

/// Per-group mean and 1/σ over `rows` time steps of the group's channels.
#[inline(always)]
unsafe fn group_stats(e: &Epilogue, c0: usize, c1: usize, eps: f32) -> (f32, f32) {
    let n = (e.rows * (c1 - c0)) as f32;
    let row = |t: usize| {
        // SAFETY: rows and channels in bounds by the caller's contract.
        unsafe { std::slice::from_raw_parts(e.raw.add(t * e.raw_stride + c0), c1 - c0) }
    };
    let mut lanes = [0f32; LANES];
    for t in 0..e.rows {
        for chunk in row(t).chunks(LANES) {
            for (l, v) in lanes.iter_mut().zip(chunk) {
                *l += v;
            }
        }
    }
    let mean = lanes.iter().sum::<f32>() / n;
    let mut lanes = [0f32; LANES];
    for t in 0..e.rows {
        for chunk in row(t).chunks(LANES) {
            for (l, v) in lanes.iter_mut().zip(chunk) {
                *l += (v - mean) * (v - mean);
            }
        }
    }
    let var = lanes.iter().sum::<f32>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

/// Store 16 (or fewer, at the end) channels of time `t` transposed into the destination.
#[inline(always)]
unsafe fn store(e: &Epilogue, c: usize, t: usize, v: &[f32; LANES], width: usize) {
    for (j, x) in v.iter().enumerate().take(width) {
        // SAFETY: in bounds by the caller's contract.
        unsafe { *e.dst.add((c + j) * e.dst_lp + e.col0 + t) = *x };
    }
    if !e.dst_bf.is_null() {
        for j in (0..width).step_by(2) {
            let hi = if j + 1 < width { to_bf16(v[j + 1]) } else { 0 };
            let pair = to_bf16(v[j]) as u32 | (hi as u32) << 16;
            // SAFETY: channel pairs are even-aligned (plan widths are multiples of 16).
            unsafe { *e.dst_bf.add(((c + j) / 2) * e.dst_lp + e.col0 + t) = pair };
        }
    }
}

/// GroupNorm → Mish → FiLM / residual over `channels` (whole groups, starting at a multiple of
/// 16): statistics per group, then per 16-channel chunk the affine coefficients once and every
/// time step.
#[inline(always)]
unsafe fn norm_mish_body(e: &Epilogue, norm: &Norm, channels: std::ops::Range<usize>) {
    let cpg = norm.gamma.len() / norm.groups;
    let (g0, g1) = (channels.start / cpg, channels.end.div_ceil(cpg));
    let mut stats = [(0f32, 0f32); MAX_GROUPS];
    for (g, slot) in stats.iter_mut().enumerate().take(g1).skip(g0) {
        *slot = unsafe { group_stats(e, g * cpg, (g + 1) * cpg, norm.eps) };
    }
    let mut c = channels.start;
    while c < channels.end {
        let width = LANES.min(channels.end - c);
        let (mut a, mut b) = ([0f32; LANES], [0f32; LANES]);
        let (mut scale, mut shift) = ([1f32; LANES], [0f32; LANES]);
        for j in 0..width {
            let (mean, rstd) = stats[((c + j) / cpg).min(MAX_GROUPS - 1)];
            a[j] = rstd * norm.gamma[c + j];
            b[j] = norm.beta[c + j] - mean * a[j];
            if let Some((s, h)) = e.film {
                // SAFETY: FiLM rows hold one value per output channel.
                unsafe {
                    scale[j] = *s.add(c + j);
                    shift[j] = *h.add(c + j);
                }
            }
        }
        for t in 0..e.rows {
            let mut v = [0f32; LANES];
            // SAFETY: in bounds by the caller's contract.
            let raw = unsafe { std::slice::from_raw_parts(e.raw.add(t * e.raw_stride + c), width) };
            for j in 0..width {
                v[j] = mish(raw[j] * a[j] + b[j]) * scale[j] + shift[j];
            }
            match e.residual {
                Residual::None => {}
                Residual::TimeMajor { ptr, stride } => {
                    for (j, x) in v.iter_mut().enumerate().take(width) {
                        *x += unsafe { *ptr.add(t * stride + c + j) };
                    }
                }
                Residual::ChannelMajor { ptr, lp, col0 } => {
                    for (j, x) in v.iter_mut().enumerate().take(width) {
                        *x += unsafe { *ptr.add((c + j) * lp + col0 + t) };
                    }
                }
            }
            unsafe { store(e, c, t, &v, width) };
        }
        c += width;
    }
}

#[inline(always)]
unsafe fn copy_body(e: &Epilogue, channels: std::ops::Range<usize>) {
    let mut c = channels.start;
    while c < channels.end {
        let width = LANES.min(channels.end - c);
        for t in 0..e.rows {
            let mut v = [0f32; LANES];
            let raw = unsafe { std::slice::from_raw_parts(e.raw.add(t * e.raw_stride + c), width) };
            v[..width].copy_from_slice(raw);
            unsafe { store(e, c, t, &v, width) };
        }
        c += width;
    }
}

/// `$body` compiled once for AVX-512 and once for AVX2 + FMA: the bodies are plain loops the
/// compiler vectorises for whichever instruction set their wrapper enables.
macro_rules! vector_variants {
    ($avx512:ident, $avx2:ident, $body:ident, ($($arg:ident: $ty:ty),*)) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx512f")]
        unsafe fn $avx512($($arg: $ty),*) {
            unsafe { $body($($arg),*) }
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,fma")]
        unsafe fn $avx2($($arg: $ty),*) {
            unsafe { $body($($arg),*) }
        }
    };
}

vector_variants!(norm_mish_avx512, norm_mish_avx2, norm_mish_body, (e: &Epilogue, norm: &Norm, channels: std::ops::Range<usize>));
vector_variants!(copy_avx512, copy_avx2, copy_body, (e: &Epilogue, channels: std::ops::Range<usize>));

/// GroupNorm (`norm`) → Mish → FiLM / residual, or a plain transposed copy when `norm` is none.
///
/// # Safety
/// Every pointer of `e` must address `rows` time steps of the channels in `channels`, and no
/// other thread may write those destination channels concurrently.
pub(crate) unsafe fn apply(
    e: &Epilogue,
    norm: Option<&Norm>,
    channels: std::ops::Range<usize>,
    isa: Isa,
) {
    #[cfg(target_arch = "x86_64")]
    if isa.avx512 {
        return unsafe {
            match norm {
                Some(n) => norm_mish_avx512(e, n, channels),
                None => copy_avx512(e, channels),
            }
        };
    }
    #[cfg(target_arch = "x86_64")]
    if isa.avx2_fma {
        return unsafe {
            match norm {
                Some(n) => norm_mish_avx2(e, n, channels),
                None => copy_avx2(e, channels),
            }
        };
    }
    let _ = isa;
    unsafe {
        match norm {
            Some(n) => norm_mish_body(e, n, channels),
            None => copy_body(e, channels),
        }
    }
}

/// Where [`layer_norm_relu`] puts a normalised row.
#[derive(Debug, Clone, Copy)]
pub(crate) enum RowsOut {
    /// Channel-major: channel c, row t at `ptr + c·lp + t` (the next layer's input).
    ChannelMajor { ptr: *mut f32, lp: usize },
    /// Running maximum over the rows, per channel (the point encoder's max-pool).
    Max { ptr: *mut f32 },
}

/// One time-major row of `c` channels: LayerNorm (biased variance) → affine → ReLU → `out`.
#[inline(always)]
unsafe fn ln_relu_body(
    raw: *const f32,
    stride: usize,
    rows: usize,
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
    out: RowsOut,
) {
    let c = gamma.len();
    for t in 0..rows {
        // SAFETY: in bounds by the caller's contract.
        let row = unsafe { std::slice::from_raw_parts(raw.add(t * stride), c) };
        let mut lanes = [0f32; LANES];
        for chunk in row.chunks(LANES) {
            for (l, v) in lanes.iter_mut().zip(chunk) {
                *l += v;
            }
        }
        let mean = lanes.iter().sum::<f32>() / c as f32;
        let mut lanes = [0f32; LANES];
        for chunk in row.chunks(LANES) {
            for (l, v) in lanes.iter_mut().zip(chunk) {
                *l += (v - mean) * (v - mean);
            }
        }
        let rstd = 1.0 / (lanes.iter().sum::<f32>() / c as f32 + eps).sqrt();
        for ((j, v), (g, b)) in row.iter().enumerate().zip(gamma.iter().zip(beta)) {
            let y = ((v - mean) * rstd * g + b).max(0.0);
            // SAFETY: in bounds by the caller's contract.
            unsafe {
                match out {
                    RowsOut::ChannelMajor { ptr, lp } => *ptr.add(j * lp + t) = y,
                    RowsOut::Max { ptr } => *ptr.add(j) = (*ptr.add(j)).max(y),
                }
            }
        }
    }
}

vector_variants!(ln_relu_avx512, ln_relu_avx2, ln_relu_body, (raw: *const f32, stride: usize, rows: usize, gamma: &[f32], beta: &[f32], eps: f32, out: RowsOut));

/// LayerNorm → ReLU of each of `rows` time-major rows at `raw` (row stride `stride`, as many
/// channels as `gamma`), into `out`.
///
/// # Safety
/// `raw` must hold `rows` rows of `gamma.len()` channels, `out` that many rows and channels.
pub(crate) unsafe fn layer_norm_relu(
    raw: *const f32,
    stride: usize,
    rows: usize,
    (gamma, beta, eps): (&[f32], &[f32], f32),
    out: RowsOut,
    isa: Isa,
) {
    #[cfg(target_arch = "x86_64")]
    if isa.avx512 {
        return unsafe { ln_relu_avx512(raw, stride, rows, gamma, beta, eps, out) };
    }
    #[cfg(target_arch = "x86_64")]
    if isa.avx2_fma {
        return unsafe { ln_relu_avx2(raw, stride, rows, gamma, beta, eps, out) };
    }
    let _ = isa;
    unsafe { ln_relu_body(raw, stride, rows, gamma, beta, eps, out) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_and_mish_match_libm() {
        for i in -2000..=2000 {
            let x = i as f32 * 0.05;
            let rel = (exp(x) - x.exp()).abs() / x.exp();
            assert!(
                rel < 5e-7 || x.abs() > 80.0,
                "exp({x}): {} vs {}",
                exp(x),
                x.exp()
            );
            let reference = x * ((1.0 + (x as f64).exp()).ln().tanh()) as f32;
            assert!(
                (mish(x) - reference).abs() <= 2e-6 * reference.abs().max(1.0),
                "mish({x})"
            );
        }
    }
}
