//! `avp record` and `avp train` SIGKILLed at random moments (seeded), many times.
//!
//! Recording: after every kill the interrupted store opens, holds at least every episode the
//! recording reported saved, and every episode published before reads back unchanged; the next
//! session resumes it, and the finished store keeps them all (live sensors give no second
//! run to compare with, so each episode is compared with itself as first published).
//!
//! Training: after every kill the newest checkpoint loads (manifest, weights checked by
//! sha256, optimiser state), and `--resume` ends with the weights of an uninterrupted run.
//!
//! `AVP_KILL_POINTS=200` makes both a soak.

#[path = "../../hil/tests/kill_common/mod.rs"]
mod kill_common;
mod run_common;

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use avp_dataset::{Episode, EpisodeMeta, ReplayBufferWriter, Step};
use avp_models::checkpoint::{self, TRAIN_STATE_FILE, WEIGHTS_FILE};
use avp_models::policy::Policy;
use avp_models::PolicyConfig;
use kill_common::{Landings, Snapshot, SplitMix64};
use run_common::record::{rig, Recording};

/// The highest "episode N saved" among `lines`.
fn reported_saved(lines: &[String]) -> usize {
    lines
        .iter()
        .filter_map(|l| {
            let rest = &l[l.find("episode ")? + 8..];
            let (n, tail) = rest.split_once(' ')?;
            tail.starts_with("saved").then(|| n.parse().ok())?
        })
        .max()
        .unwrap_or(0)
}

/// Each episode is a demonstration: the action is the next measured pose.
fn assert_demonstrations(snapshot: &Snapshot) {
    for (i, (ep, meta)) in snapshot.iter().enumerate() {
        let t = ep.len();
        assert!(t >= 1, "episode {i} is empty");
        assert_eq!(&ep.action[..10 * (t - 1)], &ep.state[10..], "episode {i}");
        assert_eq!(meta.as_ref().map(|m| m.task.as_str()), Some("pour"));
    }
}

/// Wait up to `limit` (or until a staged file has been seen `staged` times), then SIGKILL.
fn kill_recording(rec: &mut Recording, store: &Path, limit: Duration, staged: Option<u32>) {
    let tmp = kill_common::partial(store).join(".avp-tmp");
    let deadline = Instant::now() + limit;
    let mut seen = 0;
    while Instant::now() < deadline {
        let staging = std::fs::read_dir(&tmp).is_ok_and(|mut d| d.next().is_some());
        seen += u32::from(staging);
        if staged.is_some_and(|n| seen >= n) {
            break;
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    rec.signal(libc::SIGKILL);
}

#[test]
fn killed_recordings_keep_every_saved_episode() {
    run_common::init();
    let rig = rig();
    let mut rng = SplitMix64::new(11);
    let mut landings = Landings::default();
    let mut published: Snapshot = Vec::new();
    let target = kill_common::kill_points(50);
    let mut resumes = 0;
    while landings.kills < target {
        resumes += usize::from(kill_common::partial(&rig.store).exists());
        let mut rec = Recording::start(&rig.config, &[]);
        // Enter every 0.3 to 0.6 s: short episodes, so kills find appends to interrupt.
        let presses = rng.below(3);
        for _ in 0..presses {
            std::thread::sleep(Duration::from_millis(300 + rng.below(300) as u64));
            rec.key("");
        }
        let limit = Duration::from_millis(rng.below(400) as u64);
        let staged = (rng.uniform() < 0.5).then(|| 1 + rng.below(4) as u32);
        kill_recording(&mut rec, &rig.store, limit, staged);
        let (code, lines) = rec.exit_and_lines();
        assert_eq!(code, -1, "it was killed");
        landings.record(&rig.store);
        let saved = reported_saved(&lines);
        let p = kill_common::partial(&rig.store);
        assert!(!rig.store.exists(), "a store appeared unfinished");
        if !p.exists() {
            assert_eq!(saved, 0, "episodes reported saved and no store");
            continue;
        }
        let now = kill_common::snapshot(&p);
        if landings.kills % 10 == 0 && !now.is_empty() {
            kill_common::assert_dp_layout(&p, false);
        }
        assert!(now.len() >= saved, "{saved} saved, {} there", now.len());
        kill_common::assert_keeps(&published, &now, "after a kill");
        assert_demonstrations(&now);
        published = now;
    }
    // A last session resumes it and finishes.
    let rec = Recording::start(&rig.config, &["--duration", "1.0"]);
    rec.wait_for(" holds ");
    assert_eq!(rec.exit_code(), 0);
    let done = kill_common::snapshot(&rig.store);
    kill_common::assert_keeps(&published, &done, "the finished store");
    assert_demonstrations(&done);
    kill_common::assert_dp_layout(&rig.store, true);
    println!(
        "record: {} kills ({} inside an append, {} with a file staged), {} resumes, {} episodes kept, 0 failures",
        landings.kills, landings.mid_append, landings.mid_file, resumes + 1, done.len()
    );
}

/// A small store for the tiny configuration.
fn train_store(path: &Path) {
    let cfg = PolicyConfig::tiny();
    let mut w = ReplayBufferWriter::create(path, cfg.n_points).unwrap();
    for (e, len) in [12usize, 10].into_iter().enumerate() {
        let mut ep = Episode::new(cfg.n_points);
        for t in 0..len {
            let x = (e * 100 + t) as f32 * 0.01;
            let cloud: Vec<f32> = (0..cfg.n_points * 3).map(|i| x + i as f32 * 1e-3).collect();
            let state: Vec<f32> = (0..10).map(|i| x + i as f32 * 0.1).collect();
            let mel: Vec<u8> = (0..640).map(|i| ((i + t) % 200) as u8).collect();
            ep.push(&Step {
                point_cloud: &cloud,
                state: &state,
                action: &state,
                audio_mel: &mel,
                onset: &[0; 10],
                onset_strength: &[0.0; 10],
            })
            .unwrap();
        }
        let meta = EpisodeMeta {
            task: "pour".into(),
            container: "cup_i".into(),
            seed: e as u64,
            outcome: 0.0,
        };
        w.append_episode(&ep, &meta).unwrap();
    }
    w.finish().unwrap();
}

const TRAIN_STEPS: u64 = 24;

fn train(data: &Path, out: &Path) -> Child {
    Command::new(env!("CARGO_BIN_EXE_avp"))
        .args([
            "train", "--config", "tiny", "--fusion", "pc_state", "--quiet",
        ])
        .args([
            "--steps",
            &TRAIN_STEPS.to_string(),
            "--checkpoint-every",
            "1",
        ])
        .args([
            "--batch-size",
            "4",
            "--warmup-steps",
            "0",
            "--threads",
            "1",
            "--resume",
        ])
        .arg("--data")
        .arg(data)
        .arg("--out")
        .arg(out)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn finish(mut child: Child) {
    let code = kill_common::wait(&mut child, Duration::from_secs(120));
    let mut err = String::new();
    if let Some(mut e) = child.stderr.take() {
        let _ = std::io::Read::read_to_string(&mut e, &mut err);
    }
    assert_eq!(code, Some(0), "avp train failed: {err}");
}

/// A save in progress: a `.tmp` folder beside the checkpoints (or the policy).
fn saving(out: &Path) -> bool {
    let dirs = [checkpoint::checkpoints_dir(out), out.to_path_buf()];
    dirs.iter().any(|d| {
        std::fs::read_dir(d).is_ok_and(|entries| {
            entries
                .flatten()
                .any(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
        })
    })
}

/// The newest checkpoint (if any) loads completely; returns its step.
fn assert_newest_loads(out: &Path) -> Option<u64> {
    let dir = checkpoint::latest_checkpoint(out)?;
    let m = checkpoint::read_manifest(&dir)
        .unwrap_or_else(|e| panic!("{}: manifest: {e}", dir.display()));
    checkpoint::read_tensors(&dir.join(WEIGHTS_FILE), Some(&m.weights_sha256))
        .unwrap_or_else(|e| panic!("{}: weights: {e}", dir.display()));
    checkpoint::read_tensors(&dir.join(TRAIN_STATE_FILE), None)
        .unwrap_or_else(|e| panic!("{}: train state: {e}", dir.display()));
    Policy::load(&dir, tch::Device::Cpu).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    Some(m.step)
}

fn weights(dir: &Path) -> Vec<(String, Vec<f32>)> {
    let mut t: Vec<(String, Vec<f32>)> = checkpoint::read_tensors(&dir.join(WEIGHTS_FILE), None)
        .unwrap()
        .into_iter()
        .map(|(n, t)| (n, Vec::<f32>::try_from(t.flatten(0, -1)).unwrap()))
        .collect();
    t.sort_by(|a, b| a.0.cmp(&b.0));
    t
}

#[test]
fn killed_training_resumes_from_its_newest_checkpoint() {
    run_common::init();
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data.zarr");
    train_store(&data);
    let reference = dir.path().join("reference");
    let started = Instant::now();
    finish(train(&data, &reference));
    let run_time = started.elapsed();
    let mut rng = SplitMix64::new(7);
    let target = kill_common::kill_points(50);
    let (mut kills, mut during_save, mut resumes, mut rounds) = (0, 0, 0, 0);
    while kills < target {
        rounds += 1;
        let out = dir.path().join(format!("run{rounds}"));
        let mut last_step = None;
        loop {
            resumes += usize::from(checkpoint::latest_checkpoint(&out).is_some());
            let mut child = train(&data, &out);
            let deadline = Instant::now() + run_time.mul_f64(rng.uniform());
            let wanted = (rng.uniform() < 0.5).then(|| 1 + rng.below(20));
            let mut seen = 0;
            while Instant::now() < deadline && child.try_wait().unwrap().is_none() {
                seen += usize::from(saving(&out));
                if wanted.is_some_and(|n| seen >= n) {
                    break;
                }
                std::thread::sleep(Duration::from_micros(300));
            }
            if kills >= target || !kill_common::kill(&mut child) {
                finish(child);
                break;
            }
            kills += 1;
            during_save += usize::from(saving(&out));
            let step = assert_newest_loads(&out);
            assert!(
                step >= last_step,
                "checkpoint went back from {last_step:?} to {step:?}"
            );
            last_step = step;
            if out.join("policy").exists() {
                Policy::load(out.join("policy"), tch::Device::Cpu).unwrap();
            }
        }
        assert_eq!(
            weights(&out.join("policy")),
            weights(&reference.join("policy")),
            "round {rounds}: resumed weights differ from the uninterrupted run"
        );
    }
    println!(
        "train: {kills} kills ({during_save} during a save), {resumes} resumes, {rounds} runs, 0 failures"
    );
}

/// (what, how the manifest is edited, a word the error must name).
type ManifestCase = (&'static str, fn(&mut serde_json::Value), &'static str);
/// (what, how the checkpoint folder is edited, a word the error must name).
type CheckpointCase = (&'static str, fn(&Path), &'static str);

fn edit_manifest(ckpt: &Path, f: impl Fn(&mut serde_json::Value)) {
    let file = ckpt.join(checkpoint::MANIFEST_FILE);
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
    f(&mut m);
    std::fs::write(&file, m.to_string()).unwrap();
}

/// Stores with hostile shapes, and a hostile checkpoint to resume from, stop `avp train` with
/// one line and exit code 2, never a panic.
#[test]
fn hostile_stores_and_checkpoints_stop_avp_train_with_one_line() {
    use serde_json::json;
    run_common::init();
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data.zarr");
    train_store(&data);
    let huge = 1u64 << 40;
    let cases = [
        (
            "mel rows 32 wide",
            "data/audio_mel",
            json!([22, 10, 32]),
            "audio_mel",
        ),
        ("zero-dimensional state", "data/state", json!([]), "state"),
        ("state rows huge", "data/state", json!([huge, 10]), "state"),
        (
            "episode_ends huge",
            "meta/episode_ends",
            json!([huge]),
            "episode_ends",
        ),
        (
            "zero-dimensional episode_ends",
            "meta/episode_ends",
            json!([]),
            "episode_ends",
        ),
    ];
    for (i, (what, array, shape, needle)) in cases.into_iter().enumerate() {
        let case = dir.path().join(format!("case{i}.zarr"));
        avp_testkit::copy_tree(&data, &case);
        kill_common::edit_zarray(&case, array, "shape", shape);
        let out = train(&case, &dir.path().join(format!("out{i}")))
            .wait_with_output()
            .unwrap();
        let err = kill_common::assert_bad_input(&out, what);
        assert!(err.contains(needle), "{what}: {err}");
    }
    // `--resume` from a checkpoint whose manifest was edited.
    let policy = run_common::tiny_policy(dir.path());
    let edits: [ManifestCase; 3] = [
        ("heads = 0", |m| m["config"]["heads"] = json!(0), "heads"),
        ("groups = 0", |m| m["config"]["groups"] = json!(0), "groups"),
        (
            "65 U-Net levels",
            |m| m["config"]["down_dims"] = json!(vec![32; 65]),
            "down_dims",
        ),
    ];
    for (i, (what, edit, needle)) in edits.into_iter().enumerate() {
        let out = dir.path().join(format!("resume{i}"));
        let ckpt = checkpoint::checkpoints_dir(&out).join("step_5");
        avp_testkit::copy_tree(&policy, &ckpt);
        edit_manifest(&ckpt, edit);
        let trained = train(&data, &out).wait_with_output().unwrap();
        let err = kill_common::assert_bad_input(&trained, what);
        assert!(err.contains(needle), "{what}: {err}");
    }
}

fn avp_run(config: &Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_avp"))
        .args(["run", "--duration", "1", "--quiet", "--config"])
        .arg(config)
        .stdin(Stdio::null())
        .output()
        .unwrap()
}

/// A hostile checkpoint or point-cloud store named in the run file stops `avp run` with one
/// line and exit code 2 before the robot is commanded.
#[test]
fn hostile_checkpoints_and_stores_stop_avp_run_with_one_line() {
    use serde_json::json;
    run_common::init();
    let dir = tempfile::tempdir().unwrap();
    let policy = run_common::tiny_policy(dir.path());
    let nuc: std::net::SocketAddr = "127.0.0.1:9".parse().unwrap();
    let no_tty = dir.path().join("no-tty");
    let sim = run_common::sim_cloud("127.0.0.1:9".parse().unwrap());
    let edits: [CheckpointCase; 4] = [
        (
            "heads = 0",
            |c| edit_manifest(c, |m| m["config"]["heads"] = json!(0)),
            "heads",
        ),
        (
            "groups = 0",
            |c| edit_manifest(c, |m| m["config"]["groups"] = json!(0)),
            "groups",
        ),
        (
            "n_points huge",
            |c| edit_manifest(c, |m| m["config"]["n_points"] = json!(1u64 << 40)),
            "n_points",
        ),
        (
            "truncated weights",
            |c| {
                let w = c.join(WEIGHTS_FILE);
                let len = std::fs::metadata(&w).unwrap().len();
                let f = std::fs::OpenOptions::new().write(true).open(&w).unwrap();
                f.set_len(len / 2).unwrap();
            },
            "sha256",
        ),
    ];
    for (i, (what, edit, needle)) in edits.into_iter().enumerate() {
        let case = dir.path().join(format!("case{i}"));
        let ckpt = case.join("policy");
        avp_testkit::copy_tree(&policy, &ckpt);
        edit(&ckpt);
        let cfg = run_common::config(&case, Some(&ckpt), &no_tty, &sim, nuc, "");
        let err = kill_common::assert_bad_input(&avp_run(&cfg), what);
        assert!(err.contains(needle), "{what}: {err}");
    }
    // Point clouds replayed from a store whose cloud array was edited (the sensors and the
    // NUC are opened before the clouds).
    let bench = run_common::bench();
    let emulated = run_common::nuc();
    let clouds = dir.path().join("clouds.zarr");
    run_common::cloud_store(&clouds, 32, 20);
    let cases = [
        ("zero-dimensional point_cloud", json!([])),
        ("points huge", json!([20, 1u64 << 40, 3])),
    ];
    for (i, (what, shape)) in cases.into_iter().enumerate() {
        let case = dir.path().join(format!("store{i}"));
        let store = case.join("clouds.zarr");
        avp_testkit::copy_tree(&clouds, &store);
        kill_common::edit_zarray(&store, "data/point_cloud", "shape", shape);
        let cloud = format!(
            "source = \"replay\"\nn_points = 32\n[point_cloud.replay]\nstore = {:?}\n",
            store.display().to_string()
        );
        let addr = emulated.local_addr();
        let cfg = run_common::config(&case, Some(&policy), bench.path(), &cloud, addr, "");
        let err = kill_common::assert_bad_input(&avp_run(&cfg), what);
        assert!(err.contains("point_cloud"), "{what}: {err}");
    }
}
