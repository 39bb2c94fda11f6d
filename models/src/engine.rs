//! Which code computes an action chunk, and in which numbers: [`Precision`] (reference, f32,
//! bf16, int8) and [`Engine`] (libtorch's [`crate::fast_unet::FastUnet`] or the native
//! [`crate::native::NativeUnet`]), with the defaults each device gets. Both engines read these;
//! `models/NOTES.md` says why each engine and precision exists.
use serde::{Deserialize, Serialize};
use tch::Device;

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
    /// [`crate::fast_unet::FastUnet`]: libtorch operators on precomputed FiLM and pre-packed
    /// GEMM weights (any device: the CUDA path, and the CPU fallback where the native kernels
    /// do not apply).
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

/// DDIM steps at the end of the schedule that every reduced precision runs in f32: the last
/// step's clean-sample prediction *is* the chunk.
pub const TAIL_STEPS_F32: usize = 1;
