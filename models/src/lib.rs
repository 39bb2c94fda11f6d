//! avp policy networks in tch: the hierarchical audio-visual-proprioceptive fusion diffusion
//! policy of the paper (Sections III–IV), its baselines and ablations, training, checkpoints and
//! fast inference; plus the replay-buffer datasets they train from.
//!
//! - [`dataset`]: Zarr v2 replay buffers (reader and crash-safe writer).
//! - [`policy`]: the inference API ([`policy::Policy::load`], [`policy::Policy::act`]).
//! - [`train`]: `avp train` (policy training, audio-encoder pre-training).
//! - [`bench`]: `avp bench policy`.
//! - [`cuda`]: whether `--device cuda` can run here, and why not.
pub mod attention;
pub mod audio_encoder;
pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod cuda;
pub mod dataset;
pub mod ddim;
pub mod durable;
pub mod ema;
pub mod error;
pub mod fast_unet;
pub mod fusion;
pub mod layers;
pub mod native;
pub mod normaliser;
pub mod point_encoder;
pub mod policy;
pub mod policy_net;
pub mod rng;
pub mod state_encoder;
pub mod train;
pub mod unet;

pub use config::{FusionKind, PolicyConfig, SpectralPooling};
pub use error::{CheckpointError, ModelError, ObservationError};
pub use fast_unet::{Engine, Precision};
pub use policy::{ActionChunk, Observation, Policy};

/// Set the inference and training thread count (the host calls this once at start-up):
/// libtorch's intra-op threads, which the native engine ([`native`]) also reads as its own
/// thread count per chunk.
pub fn set_num_threads(n: usize) {
    tch::set_num_threads(n.max(1) as i32);
}
