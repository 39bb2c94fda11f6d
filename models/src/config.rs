//! Policy configurations: the two reference ones (`cpu`, `dp3`: the root ARCHITECTURE.md,
//! "Contracts"), the compact `small` and the `tiny` one for tests. Every dimension the networks use lives here, so a checkpoint's manifest can record
//! them and a loader can rebuild exactly the same network.
use serde::{Deserialize, Serialize};

use crate::error::ModelError;
use crate::window::StateInput;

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
            action_dim: avp_protocol::layout::STATE_DIM,
            state_dim: avp_protocol::layout::STATE_DIM,
            n_points: 1024,
            audio_frames: 100,
            n_mels: avp_protocol::N_MELS,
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
            action_dim: avp_protocol::layout::STATE_DIM,
            state_dim: avp_protocol::layout::STATE_DIM,
            n_points: 32,
            audio_frames: 20,
            n_mels: avp_protocol::N_MELS,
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

    /// The constraints the networks rely on, and bounds on every size: a manifest's
    /// configuration is input, checked with this before any tensor is allocated from it. A
    /// valid configuration's network has at most [`MAX_PARAMETERS`] parameters
    /// ([`parameter_bound`](Self::parameter_bound)).
    pub fn validate(&self) -> Result<(), ModelError> {
        let bad = |why: String| Err(ModelError::BadConfig(why));
        for (name, value, lo, hi) in self.bounded_fields() {
            if !(lo..=hi).contains(&value) {
                return bad(format!("{name} = {value} must be between {lo} and {hi}"));
            }
        }
        // The host builds each step's state from its width: no other width has a meaning.
        self.state_input()?;
        if !(1..=MAX_LEVELS).contains(&self.down_dims.len()) {
            return bad(format!(
                "down_dims has {} levels, expected 1 to {MAX_LEVELS}",
                self.down_dims.len()
            ));
        }
        if !self.d.is_multiple_of(self.heads) {
            return bad(format!(
                "d = {} must be a multiple of heads = {}",
                self.d, self.heads
            ));
        }
        if self
            .down_dims
            .iter()
            .any(|&c| !(1..=MAX_WIDTH).contains(&c) || !c.is_multiple_of(self.groups))
        {
            return bad(format!(
                "down_dims {:?} must be multiples of groups = {} up to {MAX_WIDTH}",
                self.down_dims, self.groups
            ));
        }
        let factor = 1usize << (self.down_dims.len() - 1);
        if !self.horizon.is_multiple_of(factor) {
            return bad(format!(
                "horizon {} must be a multiple of {factor} for {} U-Net levels",
                self.horizon,
                self.down_dims.len()
            ));
        }
        if self.kernel.is_multiple_of(2) || !self.step_embed.is_multiple_of(2) {
            return bad("kernel must be odd and step_embed even".into());
        }
        if !self.train_steps.is_multiple_of(self.inference_steps) {
            return bad(format!(
                "train_steps {} must be a multiple of inference_steps {}",
                self.train_steps, self.inference_steps
            ));
        }
        if self.n_action_exec > self.horizon {
            return bad(format!(
                "n_action_exec {} must be at most horizon {}",
                self.n_action_exec, self.horizon
            ));
        }
        let params = self.parameter_bound();
        if params > MAX_PARAMETERS as u128 {
            return bad(format!(
                "the network would have up to {params} parameters, at most {MAX_PARAMETERS} accepted"
            ));
        }
        Ok(())
    }

    /// What the state input holds: 10 values per step are the measured pose, 20 the measured
    /// and the commanded pose, 11 the measured pose and the push offset ([`StateInput`]).
    pub fn state_input(&self) -> Result<StateInput, ModelError> {
        StateInput::of_width(self.state_dim).ok_or_else(|| {
            ModelError::BadConfig(format!(
                "state_dim {} is not the measured pose ({}), measured and commanded ({}) or \
                 measured and push offset ({})",
                self.state_dim,
                StateInput::Measured.width(),
                StateInput::MeasuredAndCommanded.width(),
                StateInput::MeasuredAndPushOffset.width()
            ))
        })
    }

    /// This configuration with another state input.
    pub fn with_state_input(self, input: StateInput) -> Self {
        Self {
            state_dim: input.width(),
            ..self
        }
    }

    /// (name, value, least, most) of every scalar size.
    fn bounded_fields(&self) -> [(&'static str, usize, usize, usize); 16] {
        [
            ("d", self.d, 1, MAX_WIDTH),
            ("n_obs", self.n_obs, 1, MAX_OBS),
            ("horizon", self.horizon, 1, MAX_HORIZON),
            ("n_action_exec", self.n_action_exec, 1, MAX_HORIZON),
            ("action_dim", self.action_dim, 1, MAX_VECTOR),
            ("state_dim", self.state_dim, 1, MAX_VECTOR),
            ("n_points", self.n_points, 1, avp_dataset::MAX_POINTS),
            ("audio_frames", self.audio_frames, 4, MAX_AUDIO_FRAMES),
            ("n_mels", self.n_mels, 4, MAX_MELS),
            ("audio_channels", self.audio_channels, 1, MAX_WIDTH),
            ("heads", self.heads, 1, MAX_HEADS),
            ("kernel", self.kernel, 1, MAX_KERNEL),
            ("groups", self.groups, 1, MAX_WIDTH),
            ("step_embed", self.step_embed, 4, MAX_WIDTH),
            ("train_steps", self.train_steps, 1, MAX_TRAIN_STEPS),
            ("inference_steps", self.inference_steps, 1, MAX_TRAIN_STEPS),
        ]
    }

    /// An upper bound on the parameter count of the network of any fusion, counted from the
    /// layer shapes (U-Net, encoders, fusion modules; a test checks it against the networks).
    /// Exact integers: a hostile configuration cannot overflow it.
    pub fn parameter_bound(&self) -> u128 {
        let n = |v: usize| v as u128;
        let (d, c, s, k) = (
            n(self.d),
            n(self.audio_channels),
            n(self.step_embed),
            n(self.kernel),
        );
        let levels = n(self.down_dims.len());
        let w = n(self
            .down_dims
            .iter()
            .copied()
            .max()
            .unwrap_or(0)
            .max(self.action_dim));
        let cond = s + n(self.n_obs) * 3 * d;
        // Residual blocks take at most 2W channels to W: two convolutions, FiLM, residual.
        let res_block = (3 * k + 2) * w * w + 2 * cond * w + 8 * w;
        let unet = 4 * levels * res_block
            + levels * (7 * w * w + 2 * w)
            + 8 * s * s
            + 5 * s
            + (k + 1) * w * w
            + 4 * w;
        let audio = 5 * c * n(self.n_mels + self.audio_frames) + 10 * c * c + 4 * c * d + 4 * c;
        let point = 42_496 + 259 * d;
        let state = n(self.state_dim) * d + d * d + 2 * d;
        let fusion = 30 * d * d + 40 * d + 3 * n(self.n_obs) * d;
        unet + audio + point + state + fusion + 3 * d
    }
}

/// Bounds of [`PolicyConfig::validate`]: widths (D, audio channels, step embedding, U-Net
/// channels, GroupNorm groups).
pub const MAX_WIDTH: usize = 4096;
/// U-Net levels.
pub const MAX_LEVELS: usize = 8;
/// Attention heads.
pub const MAX_HEADS: usize = 64;
/// Observation steps.
pub const MAX_OBS: usize = 64;
/// Action chunk length.
pub const MAX_HORIZON: usize = 1024;
/// State and action widths.
pub const MAX_VECTOR: usize = 64;
/// Audio window, frames.
pub const MAX_AUDIO_FRAMES: usize = 4096;
/// Mel bands.
pub const MAX_MELS: usize = 256;
/// U-Net kernel size.
pub const MAX_KERNEL: usize = 31;
/// DDIM training (and inference) steps.
pub const MAX_TRAIN_STEPS: usize = 100_000;
/// Parameters of a network (4 GiB of f32 weights; `dp3` has 259 M).
pub const MAX_PARAMETERS: u64 = 1 << 30;
