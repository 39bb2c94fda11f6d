//! The native CPU inference engine ([`crate::engine::Engine::Native`]): the policy's inference
//! without libtorch's operator overhead, on hand-written kernels over weights packed once.
//!
//! - [`unet`]: the conditional U-Net over the DDIM schedule ([`NativeUnet`]), in f32, bf16 or
//!   int8 ([`crate::engine::Precision`]); where almost all of a chunk's time goes.
//! - [`point`], [`audio`], [`fusion`]: the point and audio encoders and the fusion
//!   ([`NativePointEncoder`], [`NativeAudioEncoder`], [`NativeFusion`]), where libtorch spent its
//!   time in operator calls.
//! - [`kernels`] (register-blocked convolutions), [`epilogue`] (fused GroupNorm → Mish → FiLM),
//!   [`linear`] (dense layers on a few rows), [`team`] and [`pool`] (the threads of a chunk and
//!   their barrier), [`aligned`] (vector-aligned buffers), [`weights`] (reading trained tensors).
mod aligned;
mod audio;
mod epilogue;
mod fusion;
mod kernels;
mod linear;
mod point;
mod pool;
mod team;
mod unet;
mod weights;

pub use audio::NativeAudioEncoder;
pub use fusion::NativeFusion;
pub use point::NativePointEncoder;
pub use unet::{Bf16Rule, NativeUnet};
