//! The convolution kernel of the native U-Net: output channels in the 16 lanes of a vector,
//! output time steps in separate accumulators.
//!
//! A convolution over a (C_in, L ≤ 16) activation is a GEMM with at most 16 columns: every
//! weight is used only L times, so at L = 4 the weights' bytes set the speed (one core draws
//! only so many bytes per second from L3) and from L = 8 on the multiply-adds do.
//! The weights are packed per panel of 16 output channels as [tap][c_in][16] (f32) or
//! [tap][c_in/2][16][2] (bf16 pairs for `vdpbf16ps`), so one panel streams linearly from memory;
//! each input value is broadcast from a channel-major activation ([C][L_padded], zero padding
//! columns), so the R time steps of one channel sit in one cache line and one pointer with
//! immediate offsets addresses them. Outputs are written time-major ([L][channels]) for the
//! epilogue, which normalises across channels.
//!
//! AVX-512F (f32) and AVX512-BF16 kernels are used when the CPU has them, an AVX2 + FMA f32
//! kernel (a panel is two 8-lane vectors) on CPUs without AVX-512 (e.g. AMD EPYC before Zen 4);
//! otherwise a portable loop computes the same sums (it keeps tests running on any machine).

/// Output channels per panel (lanes of a 512-bit f32 vector).
pub(crate) const LANES: usize = 16;

/// Which instruction sets the kernels may use (detected once per plan).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Isa {
    pub avx512: bool,
    pub avx512_bf16: bool,
    pub avx2_fma: bool,
}

impl Isa {
    pub(crate) fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            let avx512 = std::arch::is_x86_feature_detected!("avx512f");
            Self {
                avx512,
                avx512_bf16: avx512 && std::arch::is_x86_feature_detected!("avx512bf16"),
                avx2_fma: std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma"),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            Self::portable()
        }
    }

    /// Whether any vector kernel (AVX-512 or AVX2) runs the f32 convolutions.
    pub(crate) fn vector(self) -> bool {
        self.avx512 || self.avx2_fma
    }

    /// Whether reduced precision means bf16 weights widened in registers with f32 arithmetic
    /// (AVX2 without AVX512-BF16), where streaming the weights bounds the U-Net. A shift and a
    /// mask widen 16 of them; `vcvtph2ps` (f16) cost the FMA pipes twice that on Zen.
    pub(crate) fn widened_bf16_weights(self) -> bool {
        !self.avx512_bf16 && self.avx2_fma
    }

    /// The portable loops only (tests compare them with the vector kernels).
    #[allow(dead_code)]
    pub(crate) fn portable() -> Self {
        Self {
            avx512: false,
            avx512_bf16: false,
            avx2_fma: false,
        }
    }
}

/// f32 → bf16, round to nearest even (inputs are finite; ±inf stays ±inf).
#[inline(always)]
pub(crate) fn to_bf16(v: f32) -> u16 {
    let b = v.to_bits();
    ((b + 0x7FFF + ((b >> 16) & 1)) >> 16) as u16
}

#[inline(always)]
pub(crate) fn from_bf16(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// The weights a convolution call runs on, where the layer has that form (else f32).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Form {
    F32,
    /// bf16: with bf16 activations on AVX512-BF16, widened to f32 in registers on AVX2.
    Bf16,
    /// int8 with a scale per output channel (AVX2).
    Int8,
}

/// Where one convolution call reads and writes. Pointers are raw because the threads of a
/// chunk share the activation arena (each writes only its own output panels).
#[derive(Debug, Clone, Copy)]
pub(crate) struct ConvIo {
    /// f32 input, channel-major: channel c, padded column j at `src + c·src_lp + j`.
    pub src: *const f32,
    /// bf16 input pairs: channels (2i, 2i+1) at padded column j in the u32 at `src_bf + i·src_lp + j`
    /// (null when the layer runs in f32).
    pub src_bf: *const u32,
    pub src_lp: usize,
    /// Time-major output: row r (already mapped by the layer's row step), channel c at
    /// `out + r·out_stride + c`.
    pub out: *mut f32,
    pub out_stride: usize,
}

/// Symmetric int8 weights: w ≈ q · scale[output channel]. The scale multiplies the sum, so
/// the kernel widens q without a multiply (a sign extension and a conversion per 8).
#[derive(Debug)]
pub(crate) struct Int8Weights {
    pub q: super::aligned::AlignedVec<i8>,
    /// panels·16 (zero beyond C_out).
    pub scale: super::aligned::AlignedVec<f32>,
}

/// The fixed geometry and packed weights of one convolution-like layer.
#[derive(Debug)]
pub(crate) struct ConvWeights {
    pub cin: usize,
    pub panels: usize,
    /// Per tap: the padded input column of output row 0.
    pub cols: Vec<usize>,
    /// Input columns per output row (2 for the stride-2 down-sampling).
    pub in_step: usize,
    /// Output rows produced; output row r goes to time row `out_first + r·out_step`.
    pub rows: usize,
    pub out_first: usize,
    pub out_step: usize,
    /// [panel][tap][c_in][16].
    pub w32: super::aligned::AlignedVec<f32>,
    /// [panel][tap][c_in/2 rounded up][16][2], when the layer has a bf16 form.
    pub w16: Option<super::aligned::AlignedVec<u16>>,
    /// `w32` as bf16 for the AVX2 kernel ([`Self::add_widened_bf16`]): the same order, each
    /// 16-channel row as 8 u32 that hold channels (j, j + 8).
    pub wb: Option<super::aligned::AlignedVec<u16>>,
    /// `w32` as int8 with a scale per output channel ([`Self::add_int8`]), same order.
    pub wq: Option<Int8Weights>,
    /// panels·16 (zero beyond C_out).
    pub bias: super::aligned::AlignedVec<f32>,
    /// The padded input columns that hold data; the rest are zero padding, whose products
    /// the AVX2 kernel skips (at L = 4 a 5-tap "same" convolution is 30 % padding).
    pub data_cols: std::ops::Range<usize>,
}

impl ConvWeights {
    /// Pack `weight(co, ci, tap)`; `bf16` also packs the bf16 form.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn pack(
        cout: usize,
        cin: usize,
        cols: Vec<usize>,
        in_step: usize,
        rows: usize,
        (out_first, out_step): (usize, usize),
        bias: &[f32],
        bf16: bool,
        weight: impl Fn(usize, usize, usize) -> f32,
    ) -> Self {
        let taps = cols.len();
        let panels = cout.div_ceil(LANES);
        let mut w32 = super::aligned::AlignedVec::zeroed(panels * taps * cin * LANES);
        let dst = w32.as_mut_slice();
        for p in 0..panels {
            for t in 0..taps {
                for ci in 0..cin {
                    for j in 0..LANES.min(cout - p * LANES) {
                        dst[((p * taps + t) * cin + ci) * LANES + j] = weight(p * LANES + j, ci, t);
                    }
                }
            }
        }
        let w16 = bf16.then(|| {
            let pairs = cin.div_ceil(2);
            let mut w16 = super::aligned::AlignedVec::zeroed(panels * taps * pairs * 2 * LANES);
            let dst = w16.as_mut_slice();
            for p in 0..panels {
                for t in 0..taps {
                    for ci in 0..cin {
                        for j in 0..LANES.min(cout - p * LANES) {
                            let at = (((p * taps + t) * pairs + ci / 2) * LANES + j) * 2 + ci % 2;
                            dst[at] = to_bf16(weight(p * LANES + j, ci, t));
                        }
                    }
                }
            }
            w16
        });
        let mut b = super::aligned::AlignedVec::zeroed(panels * LANES);
        b.as_mut_slice()[..bias.len()].copy_from_slice(bias);
        Self {
            cin,
            panels,
            cols,
            in_step,
            rows,
            out_first,
            out_step,
            w32,
            w16,
            wb: None,
            wq: None,
            bias: b,
            data_cols: 0..usize::MAX,
        }
    }

    /// Adds the int8 form of the weights: per output channel, the largest |w| maps to 127.
    pub(crate) fn add_int8(&mut self) {
        let w = self.w32.as_slice();
        let lanes = self.panels * LANES;
        let mut scale = super::aligned::AlignedVec::<f32>::zeroed(lanes);
        let sc = scale.as_mut_slice();
        for (i, &v) in w.iter().enumerate() {
            let c = self.channel_of(i);
            sc[c] = sc[c].max(v.abs() / 127.0);
        }
        let mut q = super::aligned::AlignedVec::zeroed(w.len());
        for (i, (d, &v)) in q.as_mut_slice().iter_mut().zip(w).enumerate() {
            let sc = scale.as_slice()[self.channel_of(i)];
            *d = if sc > 0.0 {
                (v / sc).round().clamp(-127.0, 127.0) as i8
            } else {
                0
            };
        }
        self.wq = Some(Int8Weights { q, scale });
    }

    /// The weights as the int8 form represents them (tests compare the kernel with these).
    #[cfg(test)]
    pub(crate) fn int8_values(&self) -> Option<Vec<f32>> {
        let Int8Weights { q, scale } = self.wq.as_ref()?;
        Some(
            q.as_slice()
                .iter()
                .enumerate()
                .map(|(i, &v)| v as f32 * scale.as_slice()[self.channel_of(i)])
                .collect(),
        )
    }

    /// The output channel of packed weight `i` ([panel][tap][c_in][16] order).
    fn channel_of(&self, i: usize) -> usize {
        let per_panel = self.w32.len() / self.panels.max(1);
        (i / per_panel) * LANES + i % LANES
    }

    /// Marks the input columns `first..first + len` as the only ones holding data.
    pub(crate) fn with_data_columns(mut self, first: usize, len: usize) -> Self {
        self.data_cols = first..first + len;
        self
    }

    fn taps(&self) -> usize {
        self.cols.len()
    }

    /// Of the `rows` rows from `r0` that one tap (reading column `col` for row 0) feeds, how
    /// many at the front and at the back read only zero padding.
    fn padding_rows(&self, col: usize, r0: usize, rows: usize) -> (usize, usize) {
        let s = self.in_step;
        let first = col + r0 * s;
        let last = first + (rows - 1) * s;
        let front = self.data_cols.start.saturating_sub(first).div_ceil(s);
        let back = match last.checked_sub(self.data_cols.end) {
            Some(over) => over / s + 1,
            None => 0,
        };
        (front.min(rows), back.min(rows))
    }

    /// Adds the bf16 form of the weights that the AVX2 kernel widens in registers.
    pub(crate) fn add_widened_bf16(&mut self) {
        let w = self.w32.as_slice();
        let mut b = super::aligned::AlignedVec::zeroed(w.len());
        for (row, src) in b.as_mut_slice().chunks_mut(LANES).zip(w.chunks(LANES)) {
            for j in 0..LANES / 2 {
                row[2 * j] = to_bf16(src[j]);
                row[2 * j + 1] = to_bf16(src[j + LANES / 2]);
            }
        }
        self.wb = Some(b);
    }

    /// Compute output panels `panels` (all rows), bias included, on the weights of `form` when
    /// the layer has that form and the CPU its kernel (else f32).
    ///
    /// # Safety
    /// `io` must address an input of `cin` channels with every column in `cols` (+ row steps) in
    /// bounds, an output of `out_first + rows·out_step` rows by `panels·16` channels, and no other
    /// thread may write the output panels concurrently.
    pub(crate) unsafe fn run(
        &self,
        io: &ConvIo,
        panels: std::ops::Range<usize>,
        form: Form,
        isa: Isa,
    ) {
        #[cfg(target_arch = "x86_64")]
        if isa.avx2_fma {
            if form == Form::Int8 && self.wq.is_some() {
                return unsafe { avx2::run::<{ avx2::INT8 }>(self, io, panels) };
            }
            if form == Form::Bf16 && self.wb.is_some() {
                return unsafe { avx2::run::<{ avx2::BF16 }>(self, io, panels) };
            }
        }
        let bf16 = form == Form::Bf16 && self.w16.is_some() && !io.src_bf.is_null();
        #[cfg(target_arch = "x86_64")]
        {
            if bf16 && isa.avx512_bf16 {
                return unsafe { avx512::run_bf16(self, io, panels) };
            }
            if !bf16 && isa.avx512 {
                return unsafe { avx512::run_f32(self, io, panels) };
            }
            if !bf16 && isa.avx2_fma {
                return unsafe { avx2::run::<{ avx2::F32 }>(self, io, panels) };
            }
        }
        let _ = isa;
        unsafe { portable(self, io, panels, bf16) }
    }
}

/// The same sums in plain loops (any CPU).
unsafe fn portable(w: &ConvWeights, io: &ConvIo, panels: std::ops::Range<usize>, bf16: bool) {
    let taps = w.taps();
    let pairs = w.cin.div_ceil(2);
    for p in panels {
        for r in 0..w.rows {
            let mut acc = [0f32; LANES];
            for (t, &col) in w.cols.iter().enumerate() {
                let col = col + r * w.in_step;
                if bf16 {
                    let w16 = w.w16.as_ref().map(|v| v.as_slice()).unwrap_or(&[]);
                    for i in 0..pairs {
                        // SAFETY: in bounds by the caller's contract.
                        let x = unsafe { *io.src_bf.add(i * io.src_lp + col) };
                        let (x0, x1) = (from_bf16(x as u16), from_bf16((x >> 16) as u16));
                        let base = (((p * taps + t) * pairs + i) * LANES) * 2;
                        for (j, a) in acc.iter_mut().enumerate() {
                            *a += x0 * from_bf16(w16[base + 2 * j])
                                + x1 * from_bf16(w16[base + 2 * j + 1]);
                        }
                    }
                } else {
                    let w32 = w.w32.as_slice();
                    for ci in 0..w.cin {
                        // SAFETY: in bounds by the caller's contract.
                        let x = unsafe { *io.src.add(ci * io.src_lp + col) };
                        let base = ((p * taps + t) * w.cin + ci) * LANES;
                        for (j, a) in acc.iter_mut().enumerate() {
                            *a += x * w32[base + j];
                        }
                    }
                }
            }
            let row = w.out_first + r * w.out_step;
            for (j, a) in acc.iter().enumerate() {
                // SAFETY: in bounds by the caller's contract.
                unsafe {
                    *io.out.add(row * io.out_stride + p * LANES + j) =
                        a + w.bias.as_slice()[p * LANES + j]
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{ConvIo, ConvWeights, LANES};
    use std::arch::x86_64::*;

    /// Everything a micro-kernel needs for one block of R rows × P panels.
    struct Block<'a> {
        w: &'a ConvWeights,
        io: &'a ConvIo,
        r0: usize,
        p0: usize,
    }

    /// R rows × P panels of f32 output: per input channel, P weight vectors and R broadcasts
    /// feed R·P fused multiply-adds (register-resident accumulators). S is the input step.
    #[target_feature(enable = "avx512f")]
    unsafe fn micro_f32<const R: usize, const P: usize, const S: usize>(b: &Block) {
        let (w, io) = (b.w, b.io);
        let cin = w.cin;
        let panel_len = w.cols.len() * cin * LANES;
        let mut acc = [[_mm512_setzero_ps(); P]; R];
        for (t, &col) in w.cols.iter().enumerate() {
            unsafe {
                let mut x = io.src.add(col + b.r0 * S);
                let mut wp = [std::ptr::null::<f32>(); P];
                for (p, q) in wp.iter_mut().enumerate() {
                    *q = w.w32.as_ptr().add((b.p0 + p) * panel_len + t * cin * LANES);
                }
                for _ in 0..cin {
                    let mut wv = [_mm512_setzero_ps(); P];
                    for p in 0..P {
                        wv[p] = _mm512_load_ps(wp[p]);
                        wp[p] = wp[p].add(LANES);
                    }
                    for (r, row) in acc.iter_mut().enumerate() {
                        let xb = _mm512_set1_ps(*x.add(r * S));
                        for p in 0..P {
                            row[p] = _mm512_fmadd_ps(xb, wv[p], row[p]);
                        }
                    }
                    x = x.add(io.src_lp);
                }
            }
        }
        unsafe { store::<R, P>(b, &acc) }
    }

    /// As [`micro_f32`] with bf16 weights and activations: one `vdpbf16ps` per channel pair.
    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn micro_bf16<const R: usize, const P: usize, const S: usize>(b: &Block) {
        let (w, io) = (b.w, b.io);
        let pairs = w.cin.div_ceil(2);
        let panel_len = w.cols.len() * pairs * 2 * LANES;
        let Some(w16) = w.w16.as_ref() else { return };
        let mut acc = [[_mm512_setzero_ps(); P]; R];
        for (t, &col) in w.cols.iter().enumerate() {
            unsafe {
                let mut x = io.src_bf.add(col + b.r0 * S) as *const i32;
                let mut wp = [std::ptr::null::<u16>(); P];
                for (p, q) in wp.iter_mut().enumerate() {
                    *q = w16
                        .as_ptr()
                        .add((b.p0 + p) * panel_len + t * pairs * 2 * LANES);
                }
                for _ in 0..pairs {
                    let mut wv = [_mm512_setzero_si512(); P];
                    for p in 0..P {
                        wv[p] = _mm512_load_si512(wp[p] as *const __m512i);
                        wp[p] = wp[p].add(2 * LANES);
                    }
                    for (r, row) in acc.iter_mut().enumerate() {
                        let xb: __m512bh = std::mem::transmute(_mm512_set1_epi32(*x.add(r * S)));
                        for p in 0..P {
                            let wb: __m512bh = std::mem::transmute(wv[p]);
                            row[p] = _mm512_dpbf16_ps(row[p], xb, wb);
                        }
                    }
                    x = x.add(io.src_lp);
                }
            }
        }
        unsafe { store::<R, P>(b, &acc) }
    }

    #[target_feature(enable = "avx512f")]
    unsafe fn store<const R: usize, const P: usize>(b: &Block, acc: &[[__m512; P]; R]) {
        let (w, io) = (b.w, b.io);
        for (r, row) in acc.iter().enumerate() {
            let t = w.out_first + (b.r0 + r) * w.out_step;
            for (p, v) in row.iter().enumerate() {
                let c = (b.p0 + p) * LANES;
                unsafe {
                    let bias = _mm512_load_ps(w.bias.as_ptr().add(c));
                    _mm512_storeu_ps(io.out.add(t * io.out_stride + c), _mm512_add_ps(*v, bias));
                }
            }
        }
    }

    /// The (rows, panels) block shapes, largest first: at most 16 accumulators, so that the
    /// weight vectors and a broadcast also stay in the 32 vector registers.
    const SHAPES: [(usize, usize); 6] = [(16, 1), (8, 2), (4, 4), (2, 4), (1, 4), (1, 1)];

    macro_rules! dispatch {
        ($kernel:ident, $block:expr, $r:expr, $p:expr, $s:expr) => {
            match ($r, $p, $s) {
                (16, 1, 1) => $kernel::<16, 1, 1>($block),
                (8, 2, 1) => $kernel::<8, 2, 1>($block),
                (8, 1, 1) => $kernel::<8, 1, 1>($block),
                (4, 4, 1) => $kernel::<4, 4, 1>($block),
                (4, 1, 1) => $kernel::<4, 1, 1>($block),
                (2, 4, 1) => $kernel::<2, 4, 1>($block),
                (2, 1, 1) => $kernel::<2, 1, 1>($block),
                (1, 4, 1) => $kernel::<1, 4, 1>($block),
                (1, 1, 1) => $kernel::<1, 1, 1>($block),
                (8, 2, 2) => $kernel::<8, 2, 2>($block),
                (8, 1, 2) => $kernel::<8, 1, 2>($block),
                (4, 4, 2) => $kernel::<4, 4, 2>($block),
                (4, 1, 2) => $kernel::<4, 1, 2>($block),
                (2, 4, 2) => $kernel::<2, 4, 2>($block),
                (2, 1, 2) => $kernel::<2, 1, 2>($block),
                (1, 4, 2) => $kernel::<1, 4, 2>($block),
                (1, 1, 2) => $kernel::<1, 1, 2>($block),
                _ => unreachable!("block shapes come from SHAPES"),
            }
        };
    }

    /// Cover rows × panels with blocks: rows in the largest block height that fits, panels in
    /// that height's width, then the leftover panels one at a time.
    fn blocks(
        rows: usize,
        panels: std::ops::Range<usize>,
        stride2: bool,
        mut f: impl FnMut(usize, usize, usize, usize),
    ) {
        let mut r0 = 0;
        while r0 < rows {
            let left = rows - r0;
            let &(r, pw) = SHAPES
                .iter()
                .find(|&&(r, _)| r <= left && !(stride2 && r == 16))
                .unwrap_or(&(1, 1));
            let mut p0 = panels.start;
            while p0 < panels.end {
                let p = if panels.end - p0 >= pw { pw } else { 1 };
                f(r0, r, p0, p);
                p0 += p;
            }
            r0 += r;
        }
    }

    /// # Safety
    /// As [`ConvWeights::run`], on a CPU with AVX-512F.
    pub(super) unsafe fn run_f32(w: &ConvWeights, io: &ConvIo, panels: std::ops::Range<usize>) {
        let s = w.in_step;
        blocks(w.rows, panels, s == 2, |r0, r, p0, p| {
            let block = Block { w, io, r0, p0 };
            let s = if s == 2 { 2 } else { 1 };
            unsafe { dispatch!(micro_f32, &block, r, p, s) }
        });
        debug_assert!(w.in_step <= 2);
    }

    /// # Safety
    /// As [`ConvWeights::run`], on a CPU with AVX512-BF16, with `io.src_bf` set.
    pub(super) unsafe fn run_bf16(w: &ConvWeights, io: &ConvIo, panels: std::ops::Range<usize>) {
        let s = w.in_step;
        blocks(w.rows, panels, s == 2, |r0, r, p0, p| {
            let block = Block { w, io, r0, p0 };
            let s = if s == 2 { 2 } else { 1 };
            unsafe { dispatch!(micro_bf16, &block, r, p, s) }
        });
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{ConvIo, ConvWeights, LANES};
    use std::arch::x86_64::*;

    /// Weight forms of the AVX2 kernel.
    pub(super) const F32: u8 = 0;
    pub(super) const BF16: u8 = 1;
    pub(super) const INT8: u8 = 2;

    /// The 16 weights of a panel row at `off`, as channels 0..8 and 8..16: f32; bf16 widened
    /// by a shift (channel j, low half of u32 j) and a mask (channel j + 8); or int8 widened
    /// by a sign extension and a conversion (unscaled: the store applies the scale).
    #[inline(always)]
    unsafe fn load16<const FORM: u8>(w: &ConvWeights, off: usize) -> [__m256; 2] {
        unsafe {
            if FORM == INT8 {
                if let Some(q) = w.wq.as_ref() {
                    let p = q.q.as_ptr().add(off) as *const __m128i;
                    let widen = |p: *const __m128i| {
                        _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(_mm_loadl_epi64(p)))
                    };
                    return [widen(p), widen((p as *const i8).add(8) as *const __m128i)];
                }
            }
            match (FORM == BF16, w.wb.as_ref()) {
                (true, Some(b)) => {
                    let v = _mm256_load_si256(b.as_ptr().add(off) as *const __m256i);
                    let high = _mm256_set1_epi32(0xFFFF_0000_u32 as i32);
                    [
                        _mm256_castsi256_ps(_mm256_slli_epi32::<16>(v)),
                        _mm256_castsi256_ps(_mm256_and_si256(v, high)),
                    ]
                }
                _ => {
                    let p = w.w32.as_ptr().add(off);
                    [_mm256_load_ps(p), _mm256_load_ps(p.add(8))]
                }
            }
        }
    }

    /// R rows × P panels of f32 output, a panel being two 8-lane halves: per input channel,
    /// R broadcasts and 2P weight vectors (widened from FORM) feed 2·R·P fused multiply-adds. S is
    /// the input step. At most 12 accumulators, so they, a broadcast and the weights fit the 16
    /// ymm registers. Rows that one tap would feed only from zero padding are skipped.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn micro<const R: usize, const P: usize, const S: usize, const FORM: u8>(
        w: &ConvWeights,
        io: &ConvIo,
        r0: usize,
        p0: usize,
    ) {
        let panel_len = w.cols.len() * w.cin * LANES;
        let mut acc = [[[_mm256_setzero_ps(); 2]; P]; R];
        for (t, &col) in w.cols.iter().enumerate() {
            let tap = Tap {
                x: unsafe { io.src.add(col + r0 * S) },
                lp: io.src_lp,
                w: std::array::from_fn(|p| (p0 + p) * panel_len + t * w.cin * LANES),
            };
            // The clipped shapes of 3- and 5-tap kernels; any other falls back to all rows
            // (the padding is zero, so that is only slower).
            unsafe {
                match w.padding_rows(col, r0, R) {
                    (f, b) if f + b >= R => {}
                    (1, 0) => accumulate::<R, P, S, FORM, 1, 0>(&mut acc, w, &tap),
                    (2, 0) => accumulate::<R, P, S, FORM, 2, 0>(&mut acc, w, &tap),
                    (0, 1) => accumulate::<R, P, S, FORM, 0, 1>(&mut acc, w, &tap),
                    (0, 2) => accumulate::<R, P, S, FORM, 0, 2>(&mut acc, w, &tap),
                    _ => accumulate::<R, P, S, FORM, 0, 0>(&mut acc, w, &tap),
                }
            }
        }
        for (r, row) in acc.iter().enumerate() {
            let t = w.out_first + (r0 + r) * w.out_step;
            for (p, halves) in row.iter().enumerate() {
                let c = (p0 + p) * LANES;
                for (h, v) in halves.iter().enumerate() {
                    unsafe {
                        let bias = _mm256_load_ps(w.bias.as_ptr().add(c + 8 * h));
                        let out = io.out.add(t * io.out_stride + c + 8 * h);
                        let y = match w.wq.as_ref().filter(|_| FORM == INT8) {
                            Some(q) => {
                                let scale = _mm256_load_ps(q.scale.as_ptr().add(c + 8 * h));
                                _mm256_fmadd_ps(*v, scale, bias)
                            }
                            None => _mm256_add_ps(*v, bias),
                        };
                        _mm256_storeu_ps(out, y);
                    }
                }
            }
        }
    }

    /// Where one tap of a block reads: its first input value and the offset of each panel's
    /// weights.
    struct Tap<const P: usize> {
        x: *const f32,
        lp: usize,
        w: [usize; P],
    }

    /// One tap's products over all input channels into rows FRONT..R − BACK.
    #[inline(always)]
    unsafe fn accumulate<
        const R: usize,
        const P: usize,
        const S: usize,
        const FORM: u8,
        const FRONT: usize,
        const BACK: usize,
    >(
        acc: &mut [[[__m256; 2]; P]; R],
        w: &ConvWeights,
        tap: &Tap<P>,
    ) {
        let (mut x, mut wp) = (tap.x, tap.w);
        for _ in 0..w.cin {
            unsafe {
                let mut wv = [[_mm256_setzero_ps(); 2]; P];
                for p in 0..P {
                    wv[p] = load16::<FORM>(w, wp[p]);
                    wp[p] += LANES;
                }
                for (r, row) in acc.iter_mut().enumerate().take(R - BACK).skip(FRONT) {
                    let xb = _mm256_broadcast_ss(&*x.add(r * S));
                    for p in 0..P {
                        row[p][0] = _mm256_fmadd_ps(xb, wv[p][0], row[p][0]);
                        row[p][1] = _mm256_fmadd_ps(xb, wv[p][1], row[p][1]);
                    }
                }
                x = x.add(tap.lp);
            }
        }
    }

    /// Block shapes (rows, panels), largest first.
    const SHAPES: [(usize, usize); 4] = [(6, 1), (4, 1), (2, 2), (1, 2)];

    /// # Safety
    /// As [`ConvWeights::run`], on a CPU with AVX2 and FMA (with `w.wb` for BF16, `w.wq` for
    /// INT8).
    pub(super) unsafe fn run<const FORM: u8>(
        w: &ConvWeights,
        io: &ConvIo,
        panels: std::ops::Range<usize>,
    ) {
        debug_assert!(w.in_step <= 2);
        let stride2 = w.in_step == 2;
        let mut r0 = 0;
        while r0 < w.rows {
            let left = w.rows - r0;
            let (r, pw) = SHAPES
                .into_iter()
                .find(|&(r, _)| r <= left)
                .unwrap_or((1, 1));
            let mut p0 = panels.start;
            while p0 < panels.end {
                let p = if panels.end - p0 >= pw { pw } else { 1 };
                unsafe {
                    match (r, p, stride2) {
                        (6, 1, false) => micro::<6, 1, 1, FORM>(w, io, r0, p0),
                        (4, 1, false) => micro::<4, 1, 1, FORM>(w, io, r0, p0),
                        (2, 2, false) => micro::<2, 2, 1, FORM>(w, io, r0, p0),
                        (2, 1, false) => micro::<2, 1, 1, FORM>(w, io, r0, p0),
                        (1, 2, false) => micro::<1, 2, 1, FORM>(w, io, r0, p0),
                        (1, 1, false) => micro::<1, 1, 1, FORM>(w, io, r0, p0),
                        (6, 1, true) => micro::<6, 1, 2, FORM>(w, io, r0, p0),
                        (4, 1, true) => micro::<4, 1, 2, FORM>(w, io, r0, p0),
                        (2, 2, true) => micro::<2, 2, 2, FORM>(w, io, r0, p0),
                        (2, 1, true) => micro::<2, 1, 2, FORM>(w, io, r0, p0),
                        (1, 2, true) => micro::<1, 2, 2, FORM>(w, io, r0, p0),
                        (1, 1, true) => micro::<1, 1, 2, FORM>(w, io, r0, p0),
                        _ => unreachable!("block shapes come from SHAPES"),
                    }
                }
                p0 += p;
            }
            r0 += r;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::native::aligned::AlignedVec;

    /// A layer's weight by (output channel, input channel, tap).
    type Weight<'a> = dyn Fn(usize, usize, usize) -> f32 + 'a;

    /// Deterministic values in ±1.
    fn pseudo(seed: usize, n: usize) -> Vec<f32> {
        (0..n)
            .map(|i| (((i * 7919 + seed * 104_729) % 2003) as f32 / 1001.5) - 1.0)
            .collect()
    }

    /// One layer's output by the given ISA (and bf16 flag) on a padded random input.
    fn run(w: &ConvWeights, cin: usize, lp: usize, form: Form, isa: Isa) -> Vec<f32> {
        let bf16 = form == Form::Bf16;
        // Zero padding outside the layer's data columns, as the U-Net's buffers have.
        let x: Vec<f32> = pseudo(1, cin * lp)
            .into_iter()
            .enumerate()
            .map(|(i, v)| {
                if w.data_cols.contains(&(i % lp)) {
                    v
                } else {
                    0.0
                }
            })
            .collect();
        let pairs: Vec<u32> = (0..cin.div_ceil(2) * lp)
            .map(|k| {
                let (i, j) = (k / lp, k % lp);
                let lo = to_bf16(x[2 * i * lp + j]) as u32;
                let hi = if 2 * i + 1 < cin {
                    to_bf16(x[(2 * i + 1) * lp + j]) as u32
                } else {
                    0
                };
                lo | hi << 16
            })
            .collect();
        let rows_out = w.out_first + w.rows * w.out_step;
        let stride = w.panels * LANES;
        let mut out = AlignedVec::zeroed(rows_out * stride);
        let io = ConvIo {
            src: x.as_ptr(),
            src_bf: if bf16 {
                pairs.as_ptr()
            } else {
                std::ptr::null()
            },
            src_lp: lp,
            out: out.as_mut_ptr(),
            out_stride: stride,
        };
        // SAFETY: the buffers above cover every column and row the geometry addresses.
        unsafe { w.run(&io, 0..w.panels, form, isa) };
        out.as_slice().to_vec()
    }

    #[test]
    fn vector_kernels_match_the_portable_loops() {
        let detected = Isa::detect();
        if !detected.vector() {
            println!("SKIPPED: no AVX-512 or AVX2 on this CPU");
            return;
        }
        // Each vector ISA this CPU has, on its own.
        let avx2_only = Isa {
            avx2_fma: detected.avx2_fma,
            ..Isa::portable()
        };
        for (cout, cin, rows, in_step, taps) in [
            (16, 3, 1, 1, 1),
            (40, 10, 16, 1, 5),
            (64, 33, 8, 2, 3),
            (96, 64, 4, 1, 5),
            (130, 7, 13, 1, 2),
            (32, 18, 3, 2, 3),
        ] {
            let pad: usize = 2;
            let lp = (rows * in_step + 2 * pad + 4).next_multiple_of(16);
            // Centred taps, as the U-Net's layers read them.
            let cols: Vec<usize> = (0..taps).map(|t| pad + t - taps / 2).collect();
            let wv = pseudo(2, cout * cin * taps);
            let bias = pseudo(3, cout);
            // Rows whose taps read padding are skipped (at both ends for these geometries).
            let pack = |bf16: bool, weight: &Weight| {
                ConvWeights::pack(
                    cout,
                    cin,
                    cols.clone(),
                    in_step,
                    rows,
                    (0, 1),
                    &bias,
                    bf16,
                    weight,
                )
                .with_data_columns(pad, rows * in_step)
            };
            let original = |co: usize, ci: usize, t: usize| wv[(co * cin + ci) * taps + t];
            let w = pack(true, &original);
            for (isa, form) in [
                (detected, Form::F32),
                (detected, Form::Bf16),
                (avx2_only, Form::F32),
            ] {
                if (form == Form::Bf16 && !isa.avx512_bf16) || !isa.vector() {
                    continue;
                }
                let fast = run(&w, cin, lp, form, isa);
                let slow = run(&w, cin, lp, form, Isa::portable());
                let worst = fast
                    .iter()
                    .zip(&slow)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0f32, f32::max);
                let tol = 1e-5 * (cin * taps) as f32;
                assert!(
                    worst <= tol,
                    "{cout}x{cin} rows {rows} step {in_step} {form:?}: {worst}"
                );
            }
            if !detected.avx2_fma {
                continue;
            }
            // Widened bf16 and int8 weights against the f32 loops on the weights those forms
            // represent: equal up to summation order, so the lane layouts are checked exactly.
            let mut int8 = pack(false, &original);
            int8.add_int8();
            let int8_values = int8.int8_values().expect("int8 form");
            let mut bf16 = pack(false, &original);
            bf16.add_widened_bf16();
            let per_panel = taps * cin * LANES;
            let as_int8 = |co: usize, ci: usize, t: usize| {
                int8_values[(co / LANES) * per_panel + (t * cin + ci) * LANES + co % LANES]
            };
            let as_bf16 = |co: usize, ci: usize, t: usize| from_bf16(to_bf16(original(co, ci, t)));
            let cases: [(Form, &ConvWeights, &Weight); 2] =
                [(Form::Bf16, &bf16, &as_bf16), (Form::Int8, &int8, &as_int8)];
            for (form, reduced, represented) in cases {
                let fast = run(reduced, cin, lp, form, avx2_only);
                let slow = run(
                    &pack(false, represented),
                    cin,
                    lp,
                    Form::F32,
                    Isa::portable(),
                );
                let unrounded = run(reduced, cin, lp, Form::F32, Isa::portable());
                let worst = fast
                    .iter()
                    .zip(&slow)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0f32, f32::max);
                assert_ne!(fast, unrounded, "{form:?}: the reduced weights were used");
                assert!(
                    worst <= 1e-5 * (cin * taps) as f32,
                    "{cout}x{cin} {form:?}: {worst}"
                );
            }
        }
    }
}
