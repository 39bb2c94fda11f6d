//! Replay buffers: write → read back, crash-safety and resume, and that Python's zarr reads them.
use avp_dataset::{DatasetError, Episode, EpisodeMeta, ReplayBuffer, ReplayBufferWriter, Step};
use std::path::{Path, PathBuf};
use std::process::Command;

const N: usize = 8;

/// A deterministic episode of `len` steps whose values encode (episode, step, index).
fn episode(tag: u32, len: usize) -> Episode {
    let mut ep = Episode::new(N);
    for t in 0..len {
        let base = (tag * 1000 + t as u32) as f32;
        let cloud: Vec<f32> = (0..N * 3).map(|i| base + i as f32 * 1e-3).collect();
        let state: Vec<f32> = (0..10).map(|i| base + i as f32 * 0.1).collect();
        let action: Vec<f32> = state.iter().map(|v| -v).collect();
        let mel: Vec<u8> = (0..640)
            .map(|i| ((i + t + tag as usize) % 251) as u8)
            .collect();
        let onset: Vec<u8> = (0..10).map(|i| u8::from((i + t) % 4 == 0)).collect();
        let strength: Vec<f32> = (0..10).map(|i| i as f32 * 0.5 + t as f32).collect();
        ep.push(&Step {
            point_cloud: &cloud,
            state: &state,
            action: &action,
            audio_mel: &mel,
            onset: &onset,
            onset_strength: &strength,
        })
        .unwrap();
    }
    ep
}

fn meta(i: u64) -> EpisodeMeta {
    EpisodeMeta {
        task: if i.is_multiple_of(2) {
            "pour".into()
        } else {
            "cabinet".into()
        },
        container: format!("cup_{i}"),
        seed: 100 + i,
        outcome: 0.01 * i as f64,
    }
}

fn write_store(path: &Path, lens: &[usize]) -> Vec<Episode> {
    let mut w = ReplayBufferWriter::create(path, N).unwrap();
    let eps: Vec<Episode> = lens
        .iter()
        .enumerate()
        .map(|(i, &l)| episode(i as u32, l))
        .collect();
    for (i, ep) in eps.iter().enumerate() {
        w.append_episode(ep, &meta(i as u64)).unwrap();
    }
    assert!(!path.exists(), "store must not appear before finish");
    w.finish().unwrap();
    eps
}

#[test]
fn written_store_reads_back_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("buf.zarr");
    // 1100 steps of state cross its 1024-row chunk; clouds cross many chunks.
    let eps = write_store(&path, &[3, 1100, 5]);
    let buf = ReplayBuffer::open(&path).unwrap();
    assert_eq!(buf.n_episodes(), 3);
    assert_eq!(buf.n_steps(), 1108);
    assert_eq!(buf.n_points(), N);
    assert_eq!(buf.episode_ends(), &[3, 1103, 1108]);
    assert_eq!(buf.episode_range(1), Some(3..1103));
    assert_eq!(buf.episode_range(3), None);
    for (i, ep) in eps.iter().enumerate() {
        assert_eq!(&buf.read_episode(i).unwrap(), ep, "episode {i}");
        assert_eq!(buf.episode_meta(i), Some(&meta(i as u64)));
    }
    let fp = buf.fingerprint();
    assert_eq!(fp.len(), 32);
    assert_eq!(fp, ReplayBuffer::open(&path).unwrap().fingerprint());
}

#[test]
fn bad_steps_and_paths_are_typed_errors() {
    let mut ep = Episode::new(N);
    let short = vec![0.0f32; 9];
    let err = ep
        .push(&Step {
            point_cloud: &[0.0; N * 3],
            state: &short,
            action: &[0.0; 10],
            audio_mel: &[0; 640],
            onset: &[0; 10],
            onset_strength: &[0.0; 10],
        })
        .unwrap_err();
    assert!(
        matches!(err, DatasetError::BadLength { name: "state", .. }),
        "{err}"
    );
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.zarr");
    assert!(matches!(
        ReplayBuffer::open(&path),
        Err(DatasetError::NotFound(_))
    ));
    let mut w = ReplayBufferWriter::create(&path, N).unwrap();
    assert!(matches!(
        w.append_episode(&Episode::new(N), &meta(0)),
        Err(DatasetError::EmptyEpisode)
    ));
    let mut nan = episode(0, 2);
    nan.state[3] = f32::NAN;
    assert!(matches!(
        w.append_episode(&nan, &meta(0)),
        Err(DatasetError::NonFinite("state"))
    ));
    assert!(matches!(
        ReplayBufferWriter::create(&path, N),
        Err(DatasetError::Exists(_))
    ));
}

#[test]
fn interrupted_write_is_not_a_store_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("r.zarr");
    let mut w = ReplayBufferWriter::create(&path, N).unwrap();
    w.append_episode(&episode(0, 4), &meta(0)).unwrap();
    drop(w); // the process "dies" before finish
    assert!(matches!(
        ReplayBuffer::open(&path),
        Err(DatasetError::NotFound(_))
    ));

    // Simulate a crash in the middle of the second append: data rows written, no episode end.
    let partial = PathBuf::from(format!("{}.partial", path.display()));
    {
        let mut w = ReplayBufferWriter::resume(&path).unwrap();
        assert_eq!(w.n_episodes(), 1);
        w.append_episode(&episode(1, 6), &meta(1)).unwrap();
    }
    let ends_meta = partial.join("meta/episode_ends/.zarray");
    let mut md: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&ends_meta).unwrap()).unwrap();
    assert_eq!(md["shape"], serde_json::json!([2]));
    md["shape"] = serde_json::json!([1]);
    std::fs::write(&ends_meta, md.to_string()).unwrap();

    let mut w = ReplayBufferWriter::resume(&path).unwrap();
    assert_eq!(
        w.n_episodes(),
        1,
        "the half-written episode must be dropped"
    );
    w.append_episode(&episode(2, 3), &meta(2)).unwrap();
    w.finish().unwrap();
    let buf = ReplayBuffer::open(&path).unwrap();
    assert_eq!(buf.episode_ends(), &[4, 7]);
    assert_eq!(buf.read_episode(1).unwrap(), episode(2, 3));
    assert_eq!(buf.episode_meta(1), Some(&meta(2)));
}

#[test]
fn store_opens_in_python_zarr() {
    let Some(python) = avp_testkit::python_with_zarr("store_opens_in_python_zarr") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("py.zarr");
    let eps = write_store(&path, &[3, 40]);
    let script = r#"
import sys, json, zarr, numpy as np
root = zarr.open(sys.argv[1], mode="r")
d, m = root["data"], root["meta"]
out = {
  "ends": [int(x) for x in m["episode_ends"][:]],
  "seed": [int(x) for x in m["episode_seed"][:]],
  "outcome": [float(x) for x in m["episode_outcome"][:]],
  "task": list(m.attrs["episode_task"]), "container": list(m.attrs["episode_container"]),
  "shapes": {k: list(d[k].shape) for k in ["point_cloud","state","action","audio_mel","onset","onset_strength"]},
  "dtypes": {k: str(d[k].dtype) for k in ["point_cloud","state","action","audio_mel","onset","onset_strength"]},
  "state_sum": float(np.asarray(d["state"][:], dtype=np.float64).sum()),
  "cloud_last": float(d["point_cloud"][-1, -1, -1]),
  "mel_sum": int(np.asarray(d["audio_mel"][:], dtype=np.int64).sum()),
  "n_points": int(root.attrs["n_points"]),
}
print(json.dumps(out))
"#;
    let out = Command::new(&python)
        .arg("-c")
        .arg(script)
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "python failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["ends"], serde_json::json!([3, 43]));
    assert_eq!(v["seed"], serde_json::json!([100, 101]));
    assert_eq!(v["task"], serde_json::json!(["pour", "cabinet"]));
    assert_eq!(v["container"], serde_json::json!(["cup_0", "cup_1"]));
    assert_eq!(v["shapes"]["point_cloud"], serde_json::json!([43, N, 3]));
    assert_eq!(v["shapes"]["audio_mel"], serde_json::json!([43, 10, 64]));
    assert_eq!(v["dtypes"]["audio_mel"], "uint8");
    assert_eq!(v["dtypes"]["state"], "float32");
    assert_eq!(v["n_points"], N);
    let state_sum: f64 = eps
        .iter()
        .flat_map(|e| e.state.iter())
        .map(|&x| x as f64)
        .sum();
    assert!((v["state_sum"].as_f64().unwrap() - state_sum).abs() < 1e-3 * state_sum.abs());
    assert_eq!(
        v["cloud_last"].as_f64().unwrap() as f32,
        *eps[1].point_cloud.last().unwrap()
    );
    let mel_sum: u64 = eps
        .iter()
        .flat_map(|e| e.audio_mel.iter())
        .map(|&x| x as u64)
        .sum();
    assert_eq!(v["mel_sum"].as_u64().unwrap(), mel_sum);
    assert!((v["outcome"][1].as_f64().unwrap() - 0.01).abs() < 1e-12);
    println!("python zarr read the store ({})", python.display());
}
