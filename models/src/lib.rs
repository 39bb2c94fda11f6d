//! avp-models: the diffusion policy, its training, checkpoints and inference engines. The
//! replay buffers it trains from are `avp_dataset`'s.
//!
//! The policy is the paper's hierarchical audio-visual-proprioceptive fusion (Sections III–IV),
//! with its baselines and ablations, in tch; [`native`] runs its inference on the CPU without
//! libtorch's operator overhead, [`fast_unet`] fast on libtorch (CUDA included), and [`engine`]
//! chooses between them and the precision (`models/NOTES.md`: why each engine and precision
//! exists).
//!
//! - [`policy`]: the inference API ([`policy::Policy::load`], [`policy::Policy::act`]).
//! - [`train`]: `avp train` (policy training, audio-encoder pre-training).
//! - [`window`]: the N_o-step observation window, cut the same way in training, evaluation and
//!   the host runtime.
//! - [`bench`]: `avp bench policy`.
//! - [`cuda`]: whether `--device cuda` can run here, and why not.
//! - [`rng`]: SplitMix64, the one seeded generator of the workspace (defined in
//!   `avp_protocol::rng`, re-exported here).
//! - [`fixtures`]: untrained tiny checkpoints for tests and smoke runs.
pub mod attention;
pub mod audio_encoder;
pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod cuda;
pub mod ddim;
pub mod ema;
pub mod engine;
pub mod error;
pub mod fast_unet;
pub mod fixtures;
pub mod fusion;
pub mod layers;
pub mod multi_tensor;
pub mod native;
pub mod normaliser;
pub mod point_encoder;
pub mod policy;
pub mod policy_net;
pub use avp_protocol::rng;
pub mod state_encoder;
pub mod train;
pub mod unet;
pub mod window;

pub use config::{FusionKind, PolicyConfig, SpectralPooling};
pub use engine::{Engine, Precision};
pub use error::{CheckpointError, ModelError, ObservationError};
pub use policy::{ActionChunk, Observation, Policy};

/// Set the inference and training thread count (the host calls this once at start-up):
/// libtorch's intra-op threads, which the native engine ([`native`]) also reads as its own
/// thread count per chunk.
pub fn set_num_threads(n: usize) {
    tch::set_num_threads(n.max(1) as i32);
}

/// Keep freed memory in the process for the next allocation instead of handing it back to the
/// kernel. glibc's malloc maps blocks of 32 MB and more (some activations) afresh on each
/// allocation, and returns the top of its heap when the tail is free: a training step frees and
/// re-allocates the same few hundred MB of activations and gradients, so every step page-faulted
/// them in again, zero-filled by the kernel: a third of a `cpu` step's CPU time (models/NOTES.md,
/// "Training step"). Process-wide; the training entry points call it.
pub fn reuse_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; glibc serialises it with allocations.
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0);
        libc::mallopt(libc::M_TRIM_THRESHOLD, libc::c_int::MAX);
    }
}
