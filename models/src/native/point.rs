//! DP3's point encoder ([`crate::point_encoder::PointEncoder`]) without libtorch: the per-point
//! MLP 3→64→128→256 (Linear, LayerNorm, ReLU) on blocks of [`BLOCK`] points through the
//! convolution kernel (a Linear is a 1-tap convolution over points), max-pooled per observation
//! step, then Linear → LayerNorm to D.
//!
//! It is the only encoder op big enough for libtorch to open an OpenMP parallel region (~84 M
//! multiply-adds per chunk), and OpenMP's workers then spin for milliseconds against the native
//! U-Net's threads on a 2-core machine; here the blocks are shared among the chunk's threads
//! with no barrier (each keeps its own running maxima), and a block's activations stay in L1/L2.
//! A short last block is filled with copies of a point of its own step, which leaves the maximum
//! unchanged, so the result is the reference's up to summation order.
use std::sync::Mutex;

use tch::Tensor;

use super::aligned::AlignedVec;
use super::epilogue::{layer_norm_relu, RowsOut};
use super::kernels::{ConvIo, ConvWeights, Form, Isa, LANES};
use super::linear::{LayerNorm, Projection};
use super::team::{run_team, share, SpinBarrier};
use super::weights::values;
use crate::error::ModelError;
use crate::point_encoder::PointEncoder;

/// Points per block.
pub const BLOCK: usize = 64;

#[derive(Debug)]
struct Layer {
    conv: ConvWeights,
    norm: LayerNorm,
}

/// One thread's block buffers: the input block and two hidden layers (channel-major, BLOCK
/// columns), the time-major kernel output, and its running maxima per observation step.
struct Scratch {
    f: AlignedVec<f32>,
}

/// The point encoder packed for native inference.
pub struct NativePointEncoder {
    layers: Vec<Layer>,
    widths: Vec<usize>,
    proj: Projection,
    isa: Isa,
    scratch: Mutex<Vec<Scratch>>,
}

impl std::fmt::Debug for NativePointEncoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NativePointEncoder")
            .field("widths", &self.widths)
            .field("d", &self.proj.out_dim())
            .finish()
    }
}

/// Thread-shared raw pointers into the per-thread scratch and the inputs.
#[derive(Clone, Copy)]
struct Shared {
    scratch: *mut Scratch,
}

impl Shared {
    fn slot(&self, tid: usize) -> *mut Scratch {
        self.scratch.wrapping_add(tid)
    }
}

// SAFETY: thread t only touches `scratch[t]`.
unsafe impl Send for Shared {}
// SAFETY: as above.
unsafe impl Sync for Shared {}

impl NativePointEncoder {
    pub fn new(enc: &PointEncoder) -> Result<Self, ModelError> {
        let mut layers = Vec::new();
        let mut widths = vec![];
        for (lin, ln) in enc.lin.iter().zip(&enc.ln) {
            let size = lin.ws.size();
            let (cout, cin) = (size[0] as usize, size[1] as usize);
            if widths.is_empty() {
                widths.push(cin);
            }
            widths.push(cout);
            let w = values(&lin.ws)?;
            let bias = super::weights::bias_values(lin.bs.as_ref(), cout)?;
            let conv = ConvWeights::pack(
                cout,
                cin,
                vec![0],
                1,
                BLOCK,
                (0, 1),
                &bias,
                false,
                |co, ci, _| w[co * cin + ci],
            );
            layers.push(Layer {
                conv,
                norm: LayerNorm::new(ln)?,
            });
        }
        Ok(Self {
            layers,
            widths,
            proj: Projection::new(&enc.proj, &enc.proj_norm)?,
            isa: Isa::detect(),
            scratch: Mutex::new(Vec::new()),
        })
    }

    /// Row stride of the kernel output: the widest layer, in whole panels.
    fn raw_stride(&self) -> usize {
        self.widths
            .iter()
            .max()
            .copied()
            .unwrap_or(0)
            .next_multiple_of(LANES)
    }

    /// Offsets in a thread's scratch: input, the hidden layers, the kernel output, the maxima.
    fn scratch_layout(&self, steps: usize) -> (Vec<usize>, usize, usize, usize) {
        let mut offs = Vec::new();
        let mut len = 0;
        for &w in &self.widths[..self.widths.len() - 1] {
            offs.push(len);
            len += w * BLOCK;
        }
        let raw_stride = self.raw_stride();
        let raw = len;
        len += BLOCK * raw_stride;
        let maxima = len;
        len += steps * self.last_width();
        (offs, raw, maxima, len.max(1) + raw_stride)
    }

    fn last_width(&self) -> usize {
        self.widths.last().copied().unwrap_or(0)
    }

    /// `points` (S, N, 3) → (S, D), on `threads` threads.
    pub fn forward(&self, points: &Tensor, threads: usize) -> Result<Tensor, ModelError> {
        let size = points.size();
        let (steps, n) = match size.as_slice() {
            &[s, n, 3] if s > 0 && n > 0 => (s as usize, n as usize),
            _ => {
                return Err(ModelError::BadConfig(format!(
                    "native point encoder: points of shape {size:?}, expected (S, N, 3)"
                )))
            }
        };
        let pts = values(points)?;
        let pooled = self.pool(&pts, steps, n, threads.max(1));
        let out: Vec<f32> = pooled
            .chunks(self.last_width())
            .flat_map(|p| self.proj.forward(p))
            .collect();
        Ok(Tensor::from_slice(&out)
            .view([steps as i64, self.proj.out_dim() as i64])
            .to_device(points.device()))
    }

    /// Max-pooled per-point features (S × 256).
    fn pool(&self, pts: &[f32], steps: usize, n: usize, threads: usize) -> Vec<f32> {
        let (_, _, maxima, len) = self.scratch_layout(steps);
        let mut guard = self.scratch.lock().unwrap_or_else(|e| e.into_inner());
        if guard.len() < threads || guard.first().is_some_and(|s| s.f.len() < len) {
            *guard = (0..threads)
                .map(|_| Scratch {
                    f: AlignedVec::zeroed(len),
                })
                .collect();
        }
        let c = self.last_width();
        for s in guard.iter_mut() {
            s.f.as_mut_slice()[maxima..maxima + steps * c].fill(f32::NEG_INFINITY);
        }
        let shared = Shared {
            scratch: guard.as_mut_ptr(),
        };
        let blocks = n.div_ceil(BLOCK);
        let barrier = SpinBarrier::new(threads);
        run_team(threads, &barrier, |tid| {
            // SAFETY: thread `tid` owns `scratch[tid]`; there are `threads` of them.
            let scratch = unsafe { &mut *shared.slot(tid) };
            for unit in share(steps * blocks, threads, tid) {
                let (step, block) = (unit / blocks, unit % blocks);
                let step_pts = &pts[step * n * 3..(step + 1) * n * 3];
                self.block(scratch, step_pts, block * BLOCK, step, steps);
            }
        });
        let mut pooled = vec![f32::NEG_INFINITY; steps * c];
        for s in guard.iter().take(threads) {
            for (p, m) in pooled
                .iter_mut()
                .zip(&s.f.as_slice()[maxima..maxima + steps * c])
            {
                *p = p.max(*m);
            }
        }
        pooled
    }

    /// One block of points from `first` through the MLP into the maxima of `step`.
    fn block(&self, scratch: &mut Scratch, pts: &[f32], first: usize, step: usize, steps: usize) {
        let (offs, raw, maxima, _) = self.scratch_layout(steps);
        let raw_stride = self.raw_stride();
        let n = pts.len() / 3;
        let f = scratch.f.as_mut_slice();
        for j in 0..BLOCK {
            // Past the end: repeat this step's first point of the block (max unchanged).
            let p = if first + j < n { first + j } else { first };
            for c in 0..3 {
                f[offs[0] + c * BLOCK + j] = pts[p * 3 + c];
            }
        }
        let base = scratch.f.as_mut_ptr();
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            // SAFETY: the scratch layout holds every buffer addressed here.
            unsafe {
                let io = ConvIo {
                    src: base.add(offs[i]),
                    src_bf: std::ptr::null(),
                    src_lp: BLOCK,
                    out: base.add(raw),
                    out_stride: raw_stride,
                };
                layer
                    .conv
                    .run(&io, 0..layer.conv.panels, Form::F32, self.isa);
                let out = if i == last {
                    RowsOut::Max {
                        ptr: base.add(maxima + step * self.last_width()),
                    }
                } else {
                    RowsOut::ChannelMajor {
                        ptr: base.add(offs[i + 1]),
                        lp: BLOCK,
                    }
                };
                layer_norm_relu(
                    base.add(raw),
                    raw_stride,
                    BLOCK,
                    layer.norm.params(),
                    out,
                    self.isa,
                );
            }
        }
    }
}
