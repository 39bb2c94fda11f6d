//! Test and smoke-run support: untrained tiny checkpoints whose actions land where a test needs
//! them. One home for the bench's tests and the host's `avp run` tests, which share no other
//! crate that could hold it.

use std::path::Path;

use crate::checkpoint::{self, Manifest};
use crate::normaliser::LimitsNormaliser;
use crate::policy_net::PolicyNet;
use crate::window::StateInput;
use crate::{CheckpointError, FusionKind, PolicyConfig};

/// A `PolicyConfig::tiny` checkpoint with weights drawn from `seed` and `norm` as both
/// normalisers, so `norm` alone decides where its actions land.
pub fn random_tiny_checkpoint(
    dir: &Path,
    fusion: FusionKind,
    norm: LimitsNormaliser,
    seed: i64,
) -> Result<PolicyConfig, CheckpointError> {
    random_tiny_checkpoint_with(dir, StateInput::Measured, fusion, norm, seed)
}

/// [`random_tiny_checkpoint`] for a policy whose state input is `input` (a commanded pose
/// shares the action's limits).
pub fn random_tiny_checkpoint_with(
    dir: &Path,
    input: StateInput,
    fusion: FusionKind,
    norm: LimitsNormaliser,
    seed: i64,
) -> Result<PolicyConfig, CheckpointError> {
    let cfg = PolicyConfig::tiny().with_state_input(input);
    tch::manual_seed(seed);
    let vs = tch::nn::VarStore::new(tch::Device::Cpu);
    let _net = PolicyNet::new(&vs.root(), &cfg, fusion);
    let repeat = |v: &[f64]| v.iter().cycle().take(input.width()).copied().collect();
    let state_norm = LimitsNormaliser {
        min: repeat(&norm.min),
        max: repeat(&norm.max),
    };
    let manifest = Manifest::new(&cfg, fusion, norm, state_norm);
    checkpoint::save(dir, &manifest, &vs, &[])?;
    Ok(cfg)
}

/// A hierarchical [`random_tiny_checkpoint`] whose actions (10-D: position, two rotation
/// columns, closure) stay within 5 cm of `centre`'s position at its rotation, with any closure.
pub fn random_tiny_near(
    dir: &Path,
    centre: &[f32; 10],
    seed: i64,
) -> Result<PolicyConfig, CheckpointError> {
    let mut centre = centre.map(f64::from);
    centre[9] = 0.5;
    let half = [0.05, 0.05, 0.05, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3, 0.5];
    let norm = LimitsNormaliser {
        min: centre.iter().zip(half).map(|(c, h)| c - h).collect(),
        max: centre.iter().zip(half).map(|(c, h)| c + h).collect(),
    };
    random_tiny_checkpoint(dir, FusionKind::Hierarchical, norm, seed)
}
