//! The dual-path audio encoder ([`crate::audio_encoder::AudioEncoder`]) without libtorch: each
//! branch's two strided convolutions (k5, stride 2, padding 2) through the convolution kernel,
//! ReLU, mean and max over the convolved axis (or, for a positional spectral branch, every
//! position), then Linear → LayerNorm to D.
//!
//! In libtorch these ~14 small ops cost far more in operator calls than their ~6 M multiply-adds;
//! here the four (observation step × branch) units are shared among the chunk's threads.
use std::sync::Mutex;

use tch::Tensor;

use super::kernels::{ConvIo, ConvWeights, Form, Isa, LANES};
use super::linear::Projection;
use super::team::{run_team, share, SpinBarrier};
use super::weights::{bias_values, values};
use crate::audio_encoder::AudioEncoder;
use crate::config::SpectralPooling;
use crate::error::ModelError;

/// Zero columns on each side of a convolution's input (the layers' padding).
const PAD: usize = 2;
const TAPS: usize = 5;

/// Output length of Conv1d(k 5, stride 2, padding 2).
fn strided_len(len: usize) -> usize {
    len.div_ceil(2)
}

/// One strided convolution over an input of `len` columns.
#[derive(Debug)]
struct Strided {
    conv: ConvWeights,
    cin: usize,
    len: usize,
}

impl Strided {
    fn new(conv: &tch::nn::Conv1D, len: usize) -> Result<Self, ModelError> {
        let size = conv.ws.size();
        let (cout, cin) = (size[0] as usize, size[1] as usize);
        let w = values(&conv.ws)?;
        let packed = ConvWeights::pack(
            cout,
            cin,
            (0..TAPS).collect(),
            2,
            strided_len(len),
            (0, 1),
            &bias_values(conv.bs.as_ref(), cout)?,
            false,
            |co, ci, t| w[(co * cin + ci) * TAPS + t],
        )
        .with_data_columns(PAD, len);
        Ok(Self {
            conv: packed,
            cin,
            len,
        })
    }

    /// Padded columns per input channel: every column a tap reads.
    fn lp(&self) -> usize {
        self.len + 2 * PAD
    }

    fn rows(&self) -> usize {
        strided_len(self.len)
    }

    fn stride(&self) -> usize {
        self.conv.panels * LANES
    }

    /// `input` channel-major with padding (`cin` × `lp`) → time-major output (rows × stride),
    /// bias included.
    fn run(&self, input: &[f32], isa: Isa) -> Vec<f32> {
        assert_eq!(input.len(), self.cin * self.lp());
        let mut out = vec![0f32; self.rows() * self.stride()];
        let io = ConvIo {
            src: input.as_ptr(),
            src_bf: std::ptr::null(),
            src_lp: self.lp(),
            out: out.as_mut_ptr(),
            out_stride: self.stride(),
        };
        let panels = 0..self.conv.panels;
        // SAFETY: `input` holds `cin` channels of `lp` columns, which cover every column the
        // taps read for `rows` output rows; `out` holds rows × stride values.
        unsafe { self.conv.run(&io, panels, Form::F32, isa) };
        out
    }
}

/// One branch: two strided convolutions, each followed by ReLU, then its summary.
#[derive(Debug)]
struct Branch {
    first: Strided,
    second: Strided,
    channels: usize,
    pooling: SpectralPooling,
}

impl Branch {
    /// `input` (cin × len, channel-major, unpadded) → [mean ‖ max] over the convolved axis, or
    /// every (channel, position), channel-major as libtorch's flatten of (C, L).
    fn forward(&self, input: impl Fn(usize, usize) -> f32, isa: Isa) -> Vec<f32> {
        let padded = |s: &Strided, value: &dyn Fn(usize, usize) -> f32| {
            let lp = s.lp();
            let mut x = vec![0f32; s.cin * lp];
            for c in 0..s.cin {
                for j in 0..s.len {
                    x[c * lp + PAD + j] = value(c, j);
                }
            }
            x
        };
        let hidden = self.first.run(&padded(&self.first, &input), isa);
        let stride = self.first.stride();
        let relu_at = |c: usize, r: usize| hidden[r * stride + c].max(0.0);
        let out = self.second.run(&padded(&self.second, &relu_at), isa);
        let (rows, stride) = (self.second.rows(), self.second.stride());
        if self.pooling == SpectralPooling::Positional {
            return (0..self.channels)
                .flat_map(|c| (0..rows).map(move |r| (c, r)))
                .map(|(c, r)| out[r * stride + c].max(0.0))
                .collect();
        }
        // Zero is a valid start for the maxima too: ReLU outputs are ≥ 0.
        let mut pooled = vec![0f32; 2 * self.channels];
        let (mean, max) = pooled.split_at_mut(self.channels);
        for r in 0..rows {
            for c in 0..self.channels {
                let v = out[r * stride + c].max(0.0);
                mean[c] += v;
                max[c] = max[c].max(v);
            }
        }
        mean.iter_mut().for_each(|m| *m /= rows as f32);
        pooled
    }
}

/// The audio encoder packed for native inference.
pub struct NativeAudioEncoder {
    temporal: Branch,
    spectral: Branch,
    proj: Projection,
    frames: usize,
    mels: usize,
    isa: Isa,
}

impl std::fmt::Debug for NativeAudioEncoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NativeAudioEncoder")
            .field("frames", &self.frames)
            .field("mels", &self.mels)
            .field("d", &self.proj.out_dim())
            .finish()
    }
}

impl NativeAudioEncoder {
    pub fn new(enc: &AudioEncoder) -> Result<Self, ModelError> {
        let size = |c: &tch::nn::Conv1D| {
            let s = c.ws.size();
            (s[0] as usize, s[1] as usize)
        };
        let (channels, mels) = size(&enc.t1);
        let (_, frames) = size(&enc.f1);
        let branch = |a: &tch::nn::Conv1D, b: &tch::nn::Conv1D, len: usize, pooling| {
            Ok::<_, ModelError>(Branch {
                first: Strided::new(a, len)?,
                second: Strided::new(b, strided_len(len))?,
                channels,
                pooling,
            })
        };
        Ok(Self {
            temporal: branch(&enc.t1, &enc.t2, frames, SpectralPooling::MeanMax)?,
            spectral: branch(&enc.f1, &enc.f2, mels, enc.spectral)?,
            proj: Projection::new(&enc.proj, &enc.norm)?,
            frames,
            mels,
            isa: Isa::detect(),
        })
    }

    /// Normalised mel windows (S, T, M) → (S, D), on `threads` threads.
    pub fn forward(&self, mel: &Tensor, threads: usize) -> Result<Tensor, ModelError> {
        let size = mel.size();
        let steps = match size.as_slice() {
            &[s, t, m] if s > 0 && t as usize == self.frames && m as usize == self.mels => {
                s as usize
            }
            _ => {
                return Err(ModelError::BadConfig(format!(
                    "native audio encoder: mel of shape {size:?}, expected (S, {}, {})",
                    self.frames, self.mels
                )))
            }
        };
        let device = mel.device();
        let mel = values(mel)?;
        let (t, m) = (self.frames, self.mels);
        // Unit 2s + b: observation step s, branch b (temporal, then spectral).
        let pooled = Mutex::new(vec![Vec::new(); 2 * steps]);
        let barrier = SpinBarrier::new(threads.max(1));
        run_team(threads, &barrier, |tid| {
            for unit in share(2 * steps, threads.max(1), tid) {
                let window = &mel[unit / 2 * t * m..(unit / 2 + 1) * t * m];
                let p = if unit % 2 == 0 {
                    // Mel bands as channels, frames along the axis.
                    self.temporal.forward(|c, j| window[j * m + c], self.isa)
                } else {
                    self.spectral.forward(|c, j| window[c * m + j], self.isa)
                };
                pooled.lock().unwrap_or_else(|e| e.into_inner())[unit] = p;
            }
        });
        let pooled = pooled.into_inner().unwrap_or_else(|e| e.into_inner());
        let out: Vec<f32> = pooled
            .chunks(2)
            .flat_map(|branches| self.proj.forward(&branches.concat()))
            .collect();
        Ok(Tensor::from_slice(&out)
            .view([steps as i64, self.proj.out_dim() as i64])
            .to_device(device))
    }
}
