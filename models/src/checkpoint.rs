//! Checkpoints: a folder with `weights.safetensors` (the EMA weights the policy runs with) and
//! `manifest.json` (configuration, fusion, normaliser statistics, dataset fingerprint, code
//! version, the weights' sha256). Training checkpoints add `train_state.safetensors` (raw weights,
//! AdamW moments) so that a run resumes exactly.
//!
//! Loading checks, in order: the manifest parses and is ours (format, version, a valid
//! configuration) → the weights file's sha256 matches (a corrupt or truncated file is caught
//! before libtorch reads it) → every tensor the network needs is there with its exact shape and
//! nothing else is. Each failure is a [`CheckpointError`]. The manifest is input: it is refused
//! above [`MAX_MANIFEST_BYTES`], and its configuration must pass [`PolicyConfig::validate`]
//! (bounded sizes, at most [`crate::config::MAX_PARAMETERS`] parameters) before any tensor is
//! allocated from it.
//!
//! Saving is crash-safe: a checkpoint is written and fsynced under `DIR.tmp`, then swapped in
//! for `DIR` in one atomic step, so `DIR` always holds a complete checkpoint (the old one until
//! the new one is complete); pruning renames a folder away before deleting it.
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use tch::{nn::VarStore, Device, Tensor};

use crate::config::{FusionKind, PolicyConfig};
use crate::error::CheckpointError;
use crate::normaliser::LimitsNormaliser;
use avp_dataset::durable;

pub const FORMAT: &str = "avp-policy";
/// Bumped whenever the network layout or the meaning of a manifest field changes.
pub const FORMAT_VERSION: u32 = 1;
pub const MANIFEST_FILE: &str = "manifest.json";
pub const WEIGHTS_FILE: &str = "weights.safetensors";
pub const TRAIN_STATE_FILE: &str = "train_state.safetensors";

/// What a checkpoint says about itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub format_version: u32,
    /// `avp-models` version that wrote it.
    pub code_version: String,
    pub config: PolicyConfig,
    pub fusion: FusionKind,
    pub action_normaliser: LimitsNormaliser,
    pub state_normaliser: LimitsNormaliser,
    pub dataset_fingerprint: String,
    pub dataset_path: String,
    /// Optimisation steps done.
    pub step: u64,
    pub parameters: i64,
    /// sha256 (hex) of `weights.safetensors`.
    pub weights_sha256: String,
    /// The pre-trained audio encoder this run started from, if any.
    #[serde(default)]
    pub audio_pretrained: Option<String>,
    /// The policy folder this run was fine-tuned from, if any.
    #[serde(default)]
    pub init_from: Option<String>,
}

impl Manifest {
    /// A manifest for `config`/`fusion` with the given statistics; the sha256 is filled in on save.
    pub fn new(
        config: &PolicyConfig,
        fusion: FusionKind,
        action: LimitsNormaliser,
        state: LimitsNormaliser,
    ) -> Self {
        Self {
            format: FORMAT.into(),
            format_version: FORMAT_VERSION,
            code_version: env!("CARGO_PKG_VERSION").into(),
            config: config.clone(),
            fusion,
            action_normaliser: action,
            state_normaliser: state,
            dataset_fingerprint: String::new(),
            dataset_path: String::new(),
            step: 0,
            parameters: 0,
            weights_sha256: String::new(),
            audio_pretrained: None,
            init_from: None,
        }
    }
}

fn io_err(path: &Path, e: impl std::fmt::Display) -> CheckpointError {
    CheckpointError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// sha256 (hex) of a file.
pub fn sha256_file(path: &Path) -> Result<String, CheckpointError> {
    let bytes = std::fs::read(path).map_err(|e| io_err(path, e))?;
    Ok(Sha256::digest(&bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect())
}

/// Write every variable of `vs` (moved to the CPU) as safetensors.
pub fn write_weights(vs: &VarStore, path: &Path) -> Result<(), CheckpointError> {
    let named: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .map(|(n, t)| (n, t.to_device(Device::Cpu)))
        .collect();
    Tensor::write_safetensors(&named, path).map_err(|e| io_err(path, e))
}

/// Write `tensors` as safetensors (training state).
pub fn write_tensors(tensors: &[(String, Tensor)], path: &Path) -> Result<(), CheckpointError> {
    let named: Vec<(String, Tensor)> = tensors
        .iter()
        .map(|(n, t)| (n.clone(), t.to_device(Device::Cpu)))
        .collect();
    Tensor::write_safetensors(&named, path).map_err(|e| io_err(path, e))
}

/// Save a checkpoint folder atomically: written under `DIR.tmp` and fsynced, then swapped in
/// for `dir` in one step ([`durable::replace_dir`]), so `dir` is always a complete checkpoint,
/// the old one until the new one is. `extra` files (name, tensors) are written beside the
/// weights.
pub fn save(
    dir: &Path,
    manifest: &Manifest,
    weights: &VarStore,
    extra: &[(&str, Vec<(String, Tensor)>)],
) -> Result<Manifest, CheckpointError> {
    let tmp = durable::with_suffix(dir, ".tmp");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| io_err(&tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| io_err(&tmp, e))?;
    let weights_path = tmp.join(WEIGHTS_FILE);
    write_weights(weights, &weights_path)?;
    for (name, tensors) in extra {
        write_tensors(tensors, &tmp.join(name))?;
    }
    let mut manifest = manifest.clone();
    manifest.weights_sha256 = sha256_file(&weights_path)?;
    let text = serde_json::to_string_pretty(&manifest).map_err(|e| io_err(&tmp, e))?;
    std::fs::write(tmp.join(MANIFEST_FILE), text).map_err(|e| io_err(&tmp, e))?;
    // libtorch does not fsync: the whole tree is made durable before it is published.
    durable::sync_tree(&tmp).map_err(|e| io_err(&tmp, e))?;
    durable::replace_dir(&tmp, dir).map_err(|e| io_err(dir, e))?;
    Ok(manifest)
}

/// A manifest is a few kilobytes: a larger file is refused before it is read.
pub const MAX_MANIFEST_BYTES: u64 = 1 << 20;

/// Read and check a manifest (format, version, configuration).
pub fn read_manifest(dir: &Path) -> Result<Manifest, CheckpointError> {
    let path = dir.join(MANIFEST_FILE);
    if !path.is_file() {
        return Err(CheckpointError::NotFound(dir.to_path_buf()));
    }
    let size = std::fs::metadata(&path)
        .map_err(|e| io_err(&path, e))?
        .len();
    if size > MAX_MANIFEST_BYTES {
        return Err(CheckpointError::BadManifest {
            path,
            message: format!("{size} bytes, at most {MAX_MANIFEST_BYTES} accepted"),
        });
    }
    let text = std::fs::read_to_string(&path).map_err(|e| io_err(&path, e))?;
    let manifest: Manifest =
        serde_json::from_str(&text).map_err(|e| CheckpointError::BadManifest {
            path: path.clone(),
            message: e.to_string(),
        })?;
    let mismatch = |message: String| {
        Err(CheckpointError::Mismatch {
            path: path.clone(),
            message,
        })
    };
    if manifest.format != FORMAT {
        return mismatch(format!("format `{}`, expected `{FORMAT}`", manifest.format));
    }
    if manifest.format_version != FORMAT_VERSION {
        return mismatch(format!(
            "format version {}, this code reads {FORMAT_VERSION}",
            manifest.format_version
        ));
    }
    if let Err(e) = manifest.config.validate() {
        return mismatch(e.to_string());
    }
    let normalisers = [
        (
            "action",
            &manifest.action_normaliser,
            manifest.config.action_dim,
        ),
        (
            "state",
            &manifest.state_normaliser,
            manifest.config.state_dim,
        ),
    ];
    for (what, n, want) in normalisers {
        if n.min.len() != want || n.max.len() != want {
            return mismatch(format!(
                "{what} normaliser has {} / {} dimensions, configuration says {want}",
                n.min.len(),
                n.max.len()
            ));
        }
        if n.min.iter().chain(&n.max).any(|v| !v.is_finite()) {
            return mismatch(format!("{what} normaliser has a non-finite limit"));
        }
    }
    Ok(manifest)
}

/// Read a safetensors file after checking its sha256 against `expected` (when given).
pub fn read_tensors(
    path: &Path,
    expected_sha256: Option<&str>,
) -> Result<HashMap<String, Tensor>, CheckpointError> {
    if !path.is_file() {
        return Err(CheckpointError::NotFound(path.to_path_buf()));
    }
    if let Some(expected) = expected_sha256 {
        let got = sha256_file(path)?;
        if got != expected {
            return Err(CheckpointError::Corrupt {
                path: path.to_path_buf(),
                message: format!("sha256 {got}, manifest says {expected}"),
            });
        }
    }
    let tensors = Tensor::read_safetensors(path).map_err(|e| CheckpointError::Corrupt {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    Ok(tensors.into_iter().collect())
}

/// Copy `tensors` into `vs`, requiring the exact same names and shapes (libtorch's `copy_` would
/// broadcast a wrong shape silently).
pub fn load_into(
    vs: &VarStore,
    tensors: &HashMap<String, Tensor>,
    path: &Path,
) -> Result<(), CheckpointError> {
    let vars = vs.variables();
    let mismatch = |message: String| CheckpointError::Mismatch {
        path: path.to_path_buf(),
        message,
    };
    if let Some(extra) = tensors.keys().find(|k| !vars.contains_key(*k)) {
        return Err(mismatch(format!("unexpected tensor `{extra}`")));
    }
    tch::no_grad(|| {
        for (name, mut var) in vars {
            let src = tensors
                .get(&name)
                .ok_or_else(|| mismatch(format!("tensor `{name}` missing")))?;
            if src.size() != var.size() {
                return Err(mismatch(format!(
                    "tensor `{name}` has shape {:?}, network needs {:?}",
                    src.size(),
                    var.size()
                )));
            }
            var.f_copy_(src).map_err(|e| mismatch(e.to_string()))?;
        }
        Ok(())
    })
}

/// Where training keeps its periodic checkpoints, and which is newest.
pub fn checkpoints_dir(out: &Path) -> PathBuf {
    out.join("checkpoints")
}

/// The step of a periodic checkpoint folder named `step_N` (None for anything else, such as
/// the `step_N.tmp` of a save in progress).
fn step_of(name: &str) -> Option<u64> {
    name.strip_prefix("step_")?.parse().ok()
}

/// The periodic checkpoints under `out`, oldest first.
fn periodic_checkpoints(out: &Path) -> Vec<(u64, PathBuf)> {
    let Ok(entries) = std::fs::read_dir(checkpoints_dir(out)) else {
        return Vec::new();
    };
    let mut steps: Vec<(u64, PathBuf)> = entries
        .flatten()
        .filter_map(|e| Some((step_of(&e.file_name().to_string_lossy())?, e.path())))
        .collect();
    steps.sort();
    steps
}

/// The newest periodic checkpoint under `out` (by step number in the folder name).
pub fn latest_checkpoint(out: &Path) -> Option<PathBuf> {
    periodic_checkpoints(out)
        .into_iter()
        .rev()
        .map(|(_, p)| p)
        .find(|p| p.join(MANIFEST_FILE).is_file())
}

/// Keep only the newest `keep` periodic checkpoints, and drop what killed saves left (their
/// `.tmp`, `.old` and `.trash` folders). A deletion cut short never leaves a damaged
/// checkpoint under a `step_N` name ([`durable::remove_dir`]).
pub fn prune(out: &Path, keep: usize) {
    let all = periodic_checkpoints(out);
    let excess = all.len().saturating_sub(keep);
    for (_, p) in all.into_iter().take(excess) {
        let _ = durable::remove_dir(&p);
    }
    let Ok(entries) = std::fs::read_dir(checkpoints_dir(out)) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        if name.starts_with("step_") && [".tmp", ".old", ".trash"].iter().any(|s| name.ends_with(s))
        {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
}
