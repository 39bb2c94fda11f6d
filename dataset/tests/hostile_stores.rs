//! Hostile stores: each damaged `.zarray` gives a one-line [`DatasetError::Layout`], never a
//! panic, from the reader and from a resuming writer alike, and is refused before anything is
//! allocated from the size it declares (a test that allocated 2^40 floats would fail by running
//! out of memory, not pass).
use std::path::{Path, PathBuf};

use avp_dataset::{
    DatasetError, Episode, EpisodeMeta, ReplayBuffer, ReplayBufferWriter, Step, MAX_METADATA_BYTES,
};
use avp_testkit::{edit_json, one_line};
use serde_json::{json, Value};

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
        avp_testkit::copy_tree(&good, &case);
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
    avp_testkit::copy_tree(&good, &case);
    let file = std::fs::File::create(case.join("data/state/.zarray")).unwrap();
    file.set_len(MAX_METADATA_BYTES + 1).unwrap();
    let err = ReplayBuffer::open(&case).err().unwrap();
    assert!(matches!(err, DatasetError::Layout { .. }), "{err}");
    one_line(&err);
}
