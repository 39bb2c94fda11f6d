//! Policy configurations: the two reference ones of ARCHITECTURE.md (`cpu`, `dp3`) and tiny ones
//! for tests. Every dimension the networks use lives here, so a checkpoint's manifest can record
//! them and a loader can rebuild exactly the same network.
use serde::{Deserialize, Serialize};

use crate::error::ModelError;

/// How the three modality embeddings are fused into the U-Net's global condition.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FusionKind {
    /// DP3: point ‖ state, no audio.
    PcState,
    /// audio ‖ point ‖ state.
    Concat,
    /// ManiWAV: audio and point tokens through a Transformer encoder, then ‖ state and an MLP.
    Maniwav,
    /// The paper's B-BFM followed by IMM with the audio highway.
    Hierarchical,
    /// Ablation: B-BFM alone.
    BbfmOnly,
    /// Ablation: IMM alone, on the raw encoder outputs.
    ImmOnly,
}

impl FusionKind {
    pub const ALL: [FusionKind; 6] = [
        FusionKind::PcState,
        FusionKind::Concat,
        FusionKind::Maniwav,
        FusionKind::Hierarchical,
        FusionKind::BbfmOnly,
        FusionKind::ImmOnly,
    ];

    /// The name users type (`--fusion NAME`).
    pub fn name(self) -> &'static str {
        match self {
            FusionKind::PcState => "pc_state",
            FusionKind::Concat => "concat",
            FusionKind::Maniwav => "maniwav",
            FusionKind::Hierarchical => "hierarchical",
            FusionKind::BbfmOnly => "bbfm_only",
            FusionKind::ImmOnly => "imm_only",
        }
    }

    pub fn uses_audio(self) -> bool {
        self != FusionKind::PcState
    }

    /// Width of the fused embedding per observation step, in units of D.
    pub fn width_in_d(self) -> usize {
        if self == FusionKind::PcState {
            2
        } else {
            3
        }
    }
}

impl std::str::FromStr for FusionKind {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        FusionKind::ALL
            .into_iter()
            .find(|f| f.name() == s)
            .ok_or_else(|| ModelError::UnknownName {
                what: "fusion",
                name: s.to_string(),
                known: FusionKind::ALL.map(|f| f.name()).join(", "),
            })
    }
}

impl std::fmt::Display for FusionKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// How the audio encoder's spectral branch summarises its convolved mel axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SpectralPooling {
    /// Mean and max over the mel axis: which spectral patterns occur, not where (the first
    /// design, kept for the `cpu`/`dp3` benchmark networks and older checkpoints).
    #[default]
    MeanMax,
    /// Every position of the convolved mel axis kept (flattened): where the resonance sits,
    /// i.e. its pitch, reaches the projection.
    Positional,
}

impl std::str::FromStr for SpectralPooling {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "mean_max" => Ok(SpectralPooling::MeanMax),
            "positional" => Ok(SpectralPooling::Positional),
            _ => Err(ModelError::UnknownName {
                what: "spectral pooling",
                name: s.to_string(),
                known: "mean_max, positional".into(),
            }),
        }
    }
}

/// Every dimension of a policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyConfig {
    /// Configuration name (`cpu`, `dp3`, or a test name).
    pub name: String,
    /// Per-modality feature width D.
    pub d: usize,
    /// Observation steps N_o.
    pub n_obs: usize,
    /// Action chunk length H.
    pub horizon: usize,
    /// Actions executed per chunk N_a.
    pub n_action_exec: usize,
    pub action_dim: usize,
    pub state_dim: usize,
    /// Points per cloud N.
    pub n_points: usize,
    /// Audio window T in 10 ms frames.
    pub audio_frames: usize,
    /// Mel bands M.
    pub n_mels: usize,
    /// Channels of each audio-encoder branch.
    pub audio_channels: usize,
    /// The spectral branch's summary (absent in older manifests: mean-max).
    #[serde(default)]
    pub audio_spectral: SpectralPooling,
    /// Attention heads (B-BFM, IMM, ManiWAV).
    pub heads: usize,
    /// U-Net kernel size.
    pub kernel: usize,
    /// GroupNorm groups.
    pub groups: usize,
    /// Diffusion-step embedding width.
    pub step_embed: usize,
    /// U-Net channel widths per level.
    pub down_dims: Vec<usize>,
    /// DDIM training steps.
    pub train_steps: usize,
    /// DDIM inference steps.
    pub inference_steps: usize,
}

impl PolicyConfig {
    fn reference(name: &str, down_dims: Vec<usize>) -> Self {
        Self {
            name: name.to_string(),
            d: 64,
            n_obs: 2,
            horizon: 16,
            n_action_exec: 8,
            action_dim: 10,
            state_dim: 10,
            n_points: 1024,
            audio_frames: 100,
            n_mels: 64,
            audio_channels: 64,
            audio_spectral: SpectralPooling::MeanMax,
            heads: 4,
            kernel: 5,
            groups: 8,
            step_embed: 128,
            down_dims,
            train_steps: 100,
            inference_steps: 10,
        }
    }

    /// The `cpu` reference configuration (about 14 M parameters).
    pub fn cpu() -> Self {
        Self::reference("cpu", vec![128, 256, 384])
    }

    /// The `dp3` reference configuration (about 259 M parameters).
    pub fn dp3() -> Self {
        Self::reference("dp3", vec![512, 1024, 2048])
    }

    /// A compact configuration for CPU training in minutes and a committable checkpoint (< 1 M
    /// parameters, under 2 MiB as f16): the reference audio and action shapes (T = 100 × 64
    /// mels, N_o = 2, H = 16, N_a = 8, 10-D state and action) with N = 256 points (the point
    /// encoder dominates CPU training time at 1024), D = 32, 32-channel audio branches whose
    /// spectral one keeps the mel position (the resonance's pitch is what pouring is judged
    /// by), a 32-wide step embedding and a two-level U-Net [48, 96].
    pub fn small() -> Self {
        Self {
            name: "small".into(),
            d: 32,
            audio_channels: 32,
            audio_spectral: SpectralPooling::Positional,
            step_embed: 32,
            n_points: 256,
            ..Self::reference("small", vec![48, 96])
        }
    }

    /// A tiny configuration for tests: same structure, small widths, few points, short horizon.
    pub fn tiny() -> Self {
        Self {
            name: "tiny".into(),
            d: 16,
            n_obs: 2,
            horizon: 8,
            n_action_exec: 4,
            action_dim: 10,
            state_dim: 10,
            n_points: 32,
            audio_frames: 20,
            n_mels: 64,
            audio_channels: 8,
            audio_spectral: SpectralPooling::Positional,
            heads: 4,
            kernel: 5,
            groups: 8,
            step_embed: 32,
            down_dims: vec![32, 64],
            train_steps: 100,
            inference_steps: 10,
        }
    }

    /// `cpu`, `dp3`, `small` or `tiny`.
    pub fn by_name(name: &str) -> Result<Self, ModelError> {
        match name {
            "cpu" => Ok(Self::cpu()),
            "dp3" => Ok(Self::dp3()),
            "small" => Ok(Self::small()),
            "tiny" => Ok(Self::tiny()),
            other => Err(ModelError::UnknownName {
                what: "config",
                name: other.to_string(),
                known: "cpu, dp3, small, tiny".into(),
            }),
        }
    }

    /// Width of the flattened fused embedding (the U-Net's global condition).
    pub fn fused_dim(&self, fusion: FusionKind) -> usize {
        self.n_obs * fusion.width_in_d() * self.d
    }

    /// The constraints the networks rely on; a manifest's configuration is checked with this.
    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |why: String| Err(ModelError::BadConfig(why));
        if self.d == 0 || !self.d.is_multiple_of(self.heads.max(1)) {
            return bad(format!(
                "d = {} must be a positive multiple of heads = {}",
                self.d, self.heads
            ));
        }
        if self.down_dims.is_empty()
            || self
                .down_dims
                .iter()
                .any(|&c| c == 0 || !c.is_multiple_of(self.groups.max(1)))
        {
            return bad(format!(
                "down_dims {:?} must be non-empty multiples of groups = {}",
                self.down_dims, self.groups
            ));
        }
        let factor = 1usize << (self.down_dims.len() - 1);
        if self.horizon == 0 || !self.horizon.is_multiple_of(factor) {
            return bad(format!(
                "horizon {} must be a multiple of {factor} for {} U-Net levels",
                self.horizon,
                self.down_dims.len()
            ));
        }
        if self.kernel.is_multiple_of(2)
            || self.step_embed < 4
            || !self.step_embed.is_multiple_of(2)
        {
            return bad("kernel must be odd and step_embed even (≥ 4)".into());
        }
        if self.inference_steps == 0 || !self.train_steps.is_multiple_of(self.inference_steps) {
            return bad(format!(
                "train_steps {} must be a multiple of inference_steps {}",
                self.train_steps, self.inference_steps
            ));
        }
        if self.n_obs == 0
            || self.n_points == 0
            || self.audio_frames < 4
            || self.n_mels < 4
            || self.n_action_exec > self.horizon
        {
            return bad(
                "n_obs, n_points must be positive, audio window ≥ 4×4, n_action_exec ≤ horizon"
                    .into(),
            );
        }
        Ok(())
    }
}
