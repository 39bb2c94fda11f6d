//! `collect` writes a store that our loader and Python's zarr read back, never leaves a store
//! that looks complete when interrupted, and resumes.

use std::path::PathBuf;
use std::process::Command;

use avp_dataset::ReplayBuffer;
use avp_hil::actors::actor::ScriptedActor;
use avp_hil::data::collect::{self, partial_path, CollectArgs};
use avp_hil::sim::container::ContainerId;
use avp_hil::sim::task::TaskKind;

const POINTS: usize = 128;

fn args(task: TaskKind, out: PathBuf, episodes: usize) -> CollectArgs {
    CollectArgs {
        task,
        container: ContainerId::Ii,
        episodes,
        seed: 3,
        out,
        overwrite: false,
        resume: false,
        controller: ScriptedActor::Expert,
        points: POINTS,
        threads: Some(2),
        dagger: None,
        noise: 0.0,
    }
}

#[test]
fn collected_store_reads_back() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("pour.zarr");
    let summary = collect::run(&args(TaskKind::Pour, out.clone(), 2)).unwrap();
    assert_eq!(summary.newly_collected, 2);
    assert!(!partial_path(&out).exists());
    let buf = ReplayBuffer::open(&out).unwrap();
    assert_eq!(buf.n_episodes(), 2);
    assert_eq!(buf.n_points(), POINTS);
    let r = buf.episode_range(1).unwrap();
    let ep = buf.read_rows(r.clone()).unwrap();
    let t = r.len();
    assert!(t > 50, "episode of {t} steps");
    assert_eq!(ep.point_cloud.len(), t * POINTS * 3);
    assert_eq!(ep.state.len(), t * 10);
    assert_eq!(ep.action.len(), t * 10);
    assert_eq!(ep.audio_mel.len(), t * 10 * 64);
    assert_eq!(ep.onset.len(), t * 10);
    assert_eq!(ep.onset_strength.len(), t * 10);
    // The hand closes on the source cup throughout; audio frames are not silence.
    assert!(ep.state.chunks(10).all(|s| s[9] > 0.9));
    assert!(ep.audio_mel.iter().any(|&q| q > 40));
    let meta = buf.episode_meta(1).unwrap();
    assert_eq!(meta.task, "pour");
    assert_eq!(meta.container, "cup_ii");
    assert_eq!(meta.seed, avp_hil::loops::parallel::episode_seed(3, 1));
    assert!(
        meta.outcome > 0.0 && meta.outcome < 0.1,
        "air column {} m",
        meta.outcome
    );
    assert!(collect::sidecar_path(&out, 1).is_file());
    // The sidecar reads back as the simulator's record of that episode.
    let side = collect::read_sidecar(&out, 1).unwrap().unwrap();
    assert_eq!((side.index, side.seed), (1, meta.seed));
    assert_eq!(
        (side.task.as_str(), side.container.as_str()),
        ("pour", "cup_ii")
    );
    assert_eq!(side.metric, meta.outcome);
    assert_eq!(side.trace_name, collect::TraceName::AirColumnM);
    assert_eq!(side.trace.len(), t);
    assert!(matches!(side.outcome, collect::SidecarOutcome::Pour { .. }));
    python_reads(&out, 2, t);
}

fn python_reads(path: &std::path::Path, episodes: usize, last_len: usize) {
    let Some(python) = avp_testkit::python_with_zarr("the Python zarr check") else {
        return;
    };
    let script = r#"
import sys, zarr, numpy as np
root = zarr.open(sys.argv[1], mode="r")
ends = np.asarray(root["meta/episode_ends"][:])
assert ends.dtype == np.int64 and len(ends) == int(sys.argv[2]), ends
T = int(ends[-1])
pc = root["data/point_cloud"]
assert pc.shape == (T, int(sys.argv[4]), 3) and pc.dtype == np.float32, (pc.shape, pc.dtype)
assert root["data/state"].shape == (T, 10) and root["data/action"].shape == (T, 10)
mel = root["data/audio_mel"]
assert mel.shape == (T, 10, 64) and mel.dtype == np.uint8
assert root["data/onset"].shape == (T, 10) and root["data/onset_strength"].dtype == np.float32
assert int(ends[-1] - ends[-2]) == int(sys.argv[3])
x = np.asarray(pc[ends[-2]:ends[-1]])
assert np.isfinite(x).all() and x[..., 2].max() < 0.5
print("ok", T)
"#;
    let out = Command::new(&python)
        .arg("-c")
        .arg(script)
        .arg(path)
        .arg(episodes.to_string())
        .arg(last_len.to_string())
        .arg(POINTS.to_string())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "python zarr failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn interrupted_collection_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("cab.zarr");
    // An interrupted run: one episode in PATH.partial and no store at PATH.
    let mut w = avp_dataset::ReplayBufferWriter::create(&out, POINTS).unwrap();
    let first = avp_hil::loops::episode::run_episode(
        avp_hil::sim::world::EpisodeSpec {
            task: TaskKind::Cabinet,
            container: ContainerId::I,
            seed: avp_hil::loops::parallel::episode_seed(3, 0),
        },
        ScriptedActor::Expert,
        POINTS,
        true,
    );
    let ep = collect::to_dataset_episode(&first, POINTS).unwrap();
    let meta = avp_dataset::EpisodeMeta {
        task: "cabinet".into(),
        container: "cabinet".into(),
        seed: first.spec.seed,
        outcome: first.verdict.metric(),
    };
    w.append_episode(&ep, &meta).unwrap();
    drop(w);
    assert!(!out.exists() && partial_path(&out).exists());
    // Without --resume it refuses; with it, it completes.
    let err = collect::run(&args(TaskKind::Cabinet, out.clone(), 2)).unwrap_err();
    assert_eq!(err.exit_code(), 2);
    let summary = collect::run(&CollectArgs {
        resume: true,
        ..args(TaskKind::Cabinet, out.clone(), 2)
    })
    .unwrap();
    assert_eq!(summary.newly_collected, 1);
    let buf = ReplayBuffer::open(&out).unwrap();
    assert_eq!(buf.n_episodes(), 2);
    assert_eq!(buf.episode_meta(0).unwrap().outcome, first.verdict.metric());
}
