//! Hostile manifests and stores: each case gives a one-line typed error, never a panic, and is
//! refused before anything is allocated from the size it declares (a test that allocated
//! 2^40 floats would fail by running out of memory, not pass).
use std::path::{Path, PathBuf};

use avp_models::checkpoint::{self, Manifest, MANIFEST_FILE};
use avp_models::config::{FusionKind, PolicyConfig, MAX_PARAMETERS};
use avp_models::dataset::{
    DatasetError, Episode, EpisodeMeta, ReplayBuffer, ReplayBufferWriter, Step, MAX_METADATA_BYTES,
};
use avp_models::normaliser::LimitsNormaliser;
use avp_models::policy::Policy;
use avp_models::policy_net::{parameter_count, PolicyNet};
use avp_models::{CheckpointError, ModelError};
use serde_json::{json, Value};
use tch::{nn, Device};

fn one_line(e: &impl std::fmt::Display) -> String {
    let s = e.to_string();
    assert!(!s.contains('\n'), "not one line: {s:?}");
    s
}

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

fn edit_json(file: &Path, f: impl Fn(&mut Value)) {
    let mut v: Value = serde_json::from_str(&std::fs::read_to_string(file).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(file, v.to_string()).unwrap();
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

const N: usize = 4;

fn store(dir: &Path) -> PathBuf {
    let path = dir.join("good.zarr");
    let mut w = ReplayBufferWriter::create(&path, N).unwrap();
    let mut ep = Episode::new(N);
    for _ in 0..5 {
        ep.push(&Step {
            point_cloud: &[0.5; N * 3],
            state: &[0.1; 10],
            action: &[0.2; 10],
            audio_mel: &[7; 640],
            onset: &[0; 10],
            onset_strength: &[0.0; 10],
        })
        .unwrap();
    }
    let meta = EpisodeMeta {
        task: "pour".into(),
        container: "cup_i".into(),
        seed: 1,
        outcome: 0.0,
    };
    w.append_episode(&ep, &meta).unwrap();
    w.finish().unwrap()
}

fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_tree(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}

#[test]
fn hostile_stores_are_one_line_errors() {
    let dir = tempfile::tempdir().unwrap();
    let good = store(dir.path());
    assert_eq!(ReplayBuffer::open(&good).unwrap().n_episodes(), 1);
    let huge = 1u64 << 40;
    type Edit = Box<dyn Fn(&mut Value)>;
    let cases: Vec<(&str, &str, Edit)> = vec![
        (
            "zero-dimensional state",
            "data/state",
            Box::new(|a| {
                (a["shape"], a["chunks"]) = (json!([]), json!([]));
            }),
        ),
        (
            "zero-dimensional episode_ends",
            "meta/episode_ends",
            Box::new(|a| {
                (a["shape"], a["chunks"]) = (json!([]), json!([]));
            }),
        ),
        (
            "zero-dimensional episode_seed",
            "meta/episode_seed",
            Box::new(|a| {
                (a["shape"], a["chunks"]) = (json!([]), json!([]));
            }),
        ),
        (
            "zero-dimensional point_cloud",
            "data/point_cloud",
            Box::new(|a| {
                (a["shape"], a["chunks"]) = (json!([]), json!([]));
            }),
        ),
        (
            "mel rows 32 wide",
            "data/audio_mel",
            Box::new(|a| {
                (a["shape"], a["chunks"]) = (json!([5, 10, 32]), json!([16, 10, 32]));
            }),
        ),
        (
            "state rank 1",
            "data/state",
            Box::new(|a| {
                (a["shape"], a["chunks"]) = (json!([50]), json!([64]));
            }),
        ),
        (
            "state of 9",
            "data/state",
            Box::new(|a| {
                (a["shape"], a["chunks"]) = (json!([5, 9]), json!([16, 9]));
            }),
        ),
        (
            "state float64",
            "data/state",
            Box::new(|a| a["dtype"] = json!("<f8")),
        ),
        (
            "episode_ends float32",
            "meta/episode_ends",
            Box::new(|a| a["dtype"] = json!("<f4")),
        ),
        (
            "state rows huge",
            "data/state",
            Box::new(move |a| a["shape"] = json!([huge, 10])),
        ),
        (
            "episode_ends huge",
            "meta/episode_ends",
            Box::new(move |a| a["shape"] = json!([huge])),
        ),
        (
            "chunks huge",
            "data/state",
            Box::new(move |a| a["chunks"] = json!([huge, 10])),
        ),
        (
            "points huge",
            "data/point_cloud",
            Box::new(move |a| {
                (a["shape"], a["chunks"]) = (json!([5, huge, 3]), json!([1, 1, 3]));
            }),
        ),
        (
            "points of 4 values",
            "data/point_cloud",
            Box::new(|a| {
                (a["shape"], a["chunks"]) = (json!([5, 4, 4]), json!([16, 4, 4]));
            }),
        ),
    ];
    for (what, array, edit) in cases {
        let case = dir.path().join(what.replace(' ', "_"));
        copy_tree(&good, &case);
        edit_json(&case.join(array).join(".zarray"), edit);
        let err = ReplayBuffer::open(&case)
            .err()
            .unwrap_or_else(|| panic!("{what}: opened"));
        assert!(matches!(err, DatasetError::Layout { .. }), "{what}: {err}");
        assert!(err.is_bad_input(), "{what}");
        println!("{what}: {}", one_line(&err));
        // The writer refuses it the same way when resuming.
        let partial = PathBuf::from(format!("{}.zarr.partial", case.display()));
        std::fs::rename(&case, &partial).unwrap();
        let resumed = ReplayBufferWriter::resume(format!("{}.zarr", case.display()));
        assert!(
            matches!(resumed, Err(DatasetError::Layout { .. })),
            "{what}: resume gave {:?}",
            resumed.err()
        );
    }
    // A metadata file too large to be one is not read.
    let case = dir.path().join("big_zarray");
    copy_tree(&good, &case);
    let file = std::fs::File::create(case.join("data/state/.zarray")).unwrap();
    file.set_len(MAX_METADATA_BYTES + 1).unwrap();
    let err = ReplayBuffer::open(&case).err().unwrap();
    assert!(matches!(err, DatasetError::Layout { .. }), "{err}");
    one_line(&err);
}
