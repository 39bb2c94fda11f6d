//! Hostile manifests: each case gives a one-line typed error, never a panic, and is refused
//! before anything is allocated from the size it declares (a test that allocated 2^40 floats
//! would fail by running out of memory, not pass). Hostile stores: avp-dataset's
//! `tests/hostile_stores.rs`.
use std::path::{Path, PathBuf};

use avp_models::checkpoint::{self, Manifest, MANIFEST_FILE};
use avp_models::config::{FusionKind, PolicyConfig, MAX_PARAMETERS};
use avp_models::normaliser::LimitsNormaliser;
use avp_models::policy::Policy;
use avp_models::policy_net::{parameter_count, PolicyNet};
use avp_models::{CheckpointError, ModelError};
use avp_testkit::{edit_json, one_line};
use serde_json::{json, Value};
use tch::{nn, Device};

fn tiny_checkpoint(dir: &Path) -> PathBuf {
    tch::set_num_threads(1);
    let cfg = PolicyConfig::tiny();
    let vs = nn::VarStore::new(Device::Cpu);
    let _net = PolicyNet::new(&vs.root(), &cfg, FusionKind::Hierarchical);
    let norm = LimitsNormaliser {
        min: vec![-1.0; 10],
        max: vec![1.0; 10],
    };
    let manifest = Manifest::new(&cfg, FusionKind::Hierarchical, norm.clone(), norm);
    let path = dir.join("policy");
    checkpoint::save(&path, &manifest, &vs, &[]).unwrap();
    path
}

#[test]
fn hostile_manifests_are_one_line_errors() {
    let dir = tempfile::tempdir().unwrap();
    let good = tiny_checkpoint(dir.path());
    assert!(Policy::load(&good, Device::Cpu).is_ok());
    let huge = 1u64 << 40;
    type Edit = Box<dyn Fn(&mut Value)>;
    let cases: Vec<(&str, Edit)> = vec![
        ("heads = 0", Box::new(|m| m["config"]["heads"] = json!(0))),
        ("groups = 0", Box::new(|m| m["config"]["groups"] = json!(0))),
        ("d huge", Box::new(move |m| m["config"]["d"] = json!(huge))),
        (
            "n_points huge",
            Box::new(move |m| m["config"]["n_points"] = json!(huge)),
        ),
        (
            "audio_frames huge",
            Box::new(move |m| m["config"]["audio_frames"] = json!(huge)),
        ),
        (
            "horizon huge",
            Box::new(move |m| m["config"]["horizon"] = json!(huge)),
        ),
        (
            "train_steps huge",
            Box::new(move |m| m["config"]["train_steps"] = json!(huge)),
        ),
        (
            "a channel width huge",
            Box::new(move |m| m["config"]["down_dims"] = json!([32, huge])),
        ),
        (
            "65 U-Net levels",
            Box::new(|m| m["config"]["down_dims"] = json!(vec![32; 65])),
        ),
        (
            "9 U-Net levels",
            Box::new(|m| m["config"]["down_dims"] = json!(vec![32; 9])),
        ),
        (
            "no U-Net level",
            Box::new(|m| m["config"]["down_dims"] = json!([])),
        ),
        // Each within its own bound, together over the parameter bound.
        (
            "too many parameters",
            Box::new(|m| m["config"]["down_dims"] = json!([4096, 4096, 4096])),
        ),
        ("kernel = 0", Box::new(|m| m["config"]["kernel"] = json!(0))),
        (
            "inference_steps = 0",
            Box::new(|m| m["config"]["inference_steps"] = json!(0)),
        ),
        (
            "n_action_exec = 0",
            Box::new(|m| m["config"]["n_action_exec"] = json!(0)),
        ),
        (
            "state_dim = 0",
            Box::new(|m| m["config"]["state_dim"] = json!(0)),
        ),
        // Within the bound, but no state the host can build.
        (
            "state_dim = 13",
            Box::new(|m| m["config"]["state_dim"] = json!(13)),
        ),
        (
            "short normaliser",
            Box::new(|m| m["action_normaliser"]["max"] = json!(vec![1.0; 3])),
        ),
    ];
    for (what, edit) in cases {
        let case = dir.path().join(what.replace(' ', "_"));
        std::fs::create_dir_all(&case).unwrap();
        for f in [MANIFEST_FILE, checkpoint::WEIGHTS_FILE] {
            std::fs::copy(good.join(f), case.join(f)).unwrap();
        }
        edit_json(&case.join(MANIFEST_FILE), edit);
        let err = Policy::load(&case, Device::Cpu)
            .err()
            .unwrap_or_else(|| panic!("{what}: loaded"));
        assert!(
            matches!(
                err,
                ModelError::Checkpoint(CheckpointError::Mismatch { .. })
            ),
            "{what}: {err}"
        );
        assert!(err.is_bad_input(), "{what}");
        println!("{what}: {}", one_line(&err));
    }
    // A manifest too large to be one is not read.
    let big = dir.path().join("big");
    std::fs::create_dir_all(&big).unwrap();
    let file = std::fs::File::create(big.join(MANIFEST_FILE)).unwrap();
    file.set_len(checkpoint::MAX_MANIFEST_BYTES + 1).unwrap();
    let err = checkpoint::read_manifest(&big).unwrap_err();
    assert!(matches!(err, CheckpointError::BadManifest { .. }), "{err}");
    one_line(&err);
}

/// The parameter bound holds for the networks, so the validated configurations are bounded.
#[test]
fn the_parameter_bound_holds_for_every_fusion() {
    tch::set_num_threads(1);
    let mut configs = vec![
        PolicyConfig::tiny(),
        PolicyConfig::small(),
        PolicyConfig::cpu(),
    ];
    let mut odd = PolicyConfig::tiny();
    (odd.d, odd.heads, odd.n_obs, odd.kernel) = (24, 3, 3, 3);
    (odd.down_dims, odd.groups, odd.action_dim) = (vec![16, 40, 8, 24], 8, 12);
    (
        odd.audio_frames,
        odd.n_mels,
        odd.audio_channels,
        odd.step_embed,
    ) = (12, 6, 20, 6);
    configs.push(odd);
    for cfg in configs {
        cfg.validate().unwrap();
        for fusion in FusionKind::ALL {
            let vs = nn::VarStore::new(Device::Cpu);
            let _net = PolicyNet::new(&vs.root(), &cfg, fusion);
            let n = parameter_count(&vs) as u128;
            assert!(
                cfg.parameter_bound() >= n,
                "{}/{fusion}: {n} parameters",
                cfg.name
            );
        }
    }
    assert!(PolicyConfig::dp3().parameter_bound() <= MAX_PARAMETERS as u128);
}

/// Only the state widths the host can build validate: 13 values per step mean nothing.
#[test]
fn a_state_width_the_host_cannot_build_is_refused() {
    for input in avp_models::window::StateInput::ALL {
        PolicyConfig::tiny()
            .with_state_input(input)
            .validate()
            .unwrap();
    }
    let odd = PolicyConfig {
        state_dim: 13,
        ..PolicyConfig::tiny()
    };
    let err = odd.validate().unwrap_err();
    assert!(
        err.is_bad_input() && err.to_string().contains("state_dim 13"),
        "{err}"
    );
}
