//! The dual-path audio encoder f_a (paper Section IV-A) over a window of log-Mel frames.
//!
//! Input: (B, T, M) mel values in dB, already normalised by [`normalise_db`]. The temporal branch
//! convolves across frames with the mel bands as channels (transients, onsets); the spectral
//! branch convolves across mel bins with the frames as channels (resonances). The temporal
//! branch is pooled by mean and by max over time (max keeps sparse events that a mean would
//! wash out). The spectral branch is pooled the same way over the mel axis, or — with
//! [`SpectralPooling::Positional`] — keeps every mel position, so *where* a resonance sits (its
//! pitch) reaches the projection and not only that one exists. Both are concatenated and
//! projected to D with a LayerNorm.
use tch::{nn, nn::Module, Tensor};

use crate::config::{PolicyConfig, SpectralPooling};
use crate::layers;

/// The dB floor of the wire format (`avp_protocol::quant::FLOOR_DB`): code 0.
pub const DB_FLOOR: f64 = avp_protocol::quant::FLOOR_DB as f64;
/// dB per quantisation step of the wire format (`avp_protocol::quant::STEP_DB`).
pub const DB_STEP: f64 = avp_protocol::quant::STEP_DB as f64;

/// Quantised wire value → dB (what the host receives; [`crate::policy::Observation`] takes dB).
pub use avp_protocol::quant::dequantise as dequantise_db;

/// dB → the encoder's input scale: a fixed affine map that sends [−96, 0] dB to [−1, 1]
/// (fixed, not learnt from data, so no statistics are needed for audio).
pub fn normalise_db(db: &Tensor) -> Tensor {
    (db - DB_FLOOR / 2.0) / (-DB_FLOOR / 2.0)
}

#[derive(Debug)]
pub struct AudioEncoder {
    pub(crate) t1: nn::Conv1D,
    pub(crate) t2: nn::Conv1D,
    pub(crate) f1: nn::Conv1D,
    pub(crate) f2: nn::Conv1D,
    pub(crate) proj: nn::Linear,
    pub(crate) norm: nn::LayerNorm,
    pub(crate) spectral: SpectralPooling,
}

/// Output length of the branches' strided convolutions (k 5, stride 2, padding 2), twice.
pub fn branch_len(len: usize) -> usize {
    len.div_ceil(2).div_ceil(2)
}

fn strided(p: nn::Path, input: usize, output: usize) -> nn::Conv1D {
    layers::conv1d(p, input as i64, output as i64, 5, 2, 2)
}

impl AudioEncoder {
    /// The encoder of `cfg` (T frames × M mels → D).
    pub fn new(p: &nn::Path, cfg: &PolicyConfig) -> Self {
        let (frames, mels, channels, d) = (cfg.audio_frames, cfg.n_mels, cfg.audio_channels, cfg.d);
        let spectral_width = match cfg.audio_spectral {
            SpectralPooling::MeanMax => 2 * channels,
            SpectralPooling::Positional => channels * branch_len(mels),
        };
        Self {
            t1: strided(p / "t1", mels, channels),
            t2: strided(p / "t2", channels, channels),
            f1: strided(p / "f1", frames, channels),
            f2: strided(p / "f2", channels, channels),
            proj: layers::linear(p / "proj", (2 * channels + spectral_width) as i64, d as i64),
            norm: nn::layer_norm(p / "norm", vec![d as i64], Default::default()),
            spectral: cfg.audio_spectral,
        }
    }
}

impl Module for AudioEncoder {
    /// (B, T, M) normalised mel → (B, D).
    fn forward(&self, mel: &Tensor) -> Tensor {
        let t = self
            .t2
            .forward(&self.t1.forward(&mel.transpose(1, 2)).relu())
            .relu();
        let f = self.f2.forward(&self.f1.forward(mel).relu()).relu();
        let mut parts = vec![t.mean_dim(-1, false, None), t.amax(-1, false)];
        match self.spectral {
            SpectralPooling::MeanMax => {
                parts.extend([f.mean_dim(-1, false, None), f.amax(-1, false)]);
            }
            // (B, C, L) → (B, C·L), channel-major.
            SpectralPooling::Positional => parts.push(f.flatten(1, -1)),
        }
        let pooled = Tensor::cat(&parts, -1);
        self.norm.forward(&self.proj.forward(&pooled))
    }
}
