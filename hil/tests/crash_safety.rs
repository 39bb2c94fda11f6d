//! `avp-hil collect` SIGKILLed at random moments (seeded), many times: after every kill the
//! interrupted store opens, every episode it had published reads back unchanged, and
//! `--resume` finally gives a store equal, array for array and sidecar for sidecar, to an
//! uninterrupted run of the same seeds. `AVP_KILL_POINTS=200` makes it a soak.
//!
//! Half the kills come at a random time, half at a random moment while the writer has a file
//! staged (seen by polling its `.avp-tmp/`), so that kills land inside appends, not only
//! between them (the simulation takes most of the time).

mod kill_common;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use kill_common::{Landings, SplitMix64};

const EPISODES: usize = 4;

/// `avp-hil collect` of `episodes` small cabinet episodes into `out`.
fn collect_command(out: &Path, episodes: usize) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_avp-hil"));
    cmd.args([
        "collect",
        "--task",
        "cabinet",
        "--seed",
        "5",
        "--threads",
        "1",
    ])
    .args([
        "--points",
        "64",
        "--episodes",
        &episodes.to_string(),
        "--out",
    ])
    .arg(out);
    cmd
}

fn collect(out: &Path, resume: bool) -> Child {
    let mut cmd = collect_command(out, EPISODES);
    cmd.stdout(Stdio::null()).stderr(Stdio::piped());
    if resume {
        cmd.arg("--resume");
    }
    cmd.spawn().unwrap()
}

/// Kill `child` after `after`, or earlier once a staged file has been seen `staged` times
/// (None: by time only). False if it ended by itself first.
fn kill_later(child: &mut Child, store: &Path, after: Duration, staged: Option<u32>) -> bool {
    let tmp = kill_common::partial(store).join(".avp-tmp");
    let deadline = Instant::now() + after;
    let mut seen = 0;
    while Instant::now() < deadline {
        if child.try_wait().unwrap().is_some() {
            return false;
        }
        if let Some(n) = staged {
            if std::fs::read_dir(&tmp).is_ok_and(|mut d| d.next().is_some()) {
                seen += 1;
                if seen >= n {
                    break;
                }
            }
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    kill_common::kill(child)
}

fn finish(mut child: Child) {
    let code = kill_common::wait(&mut child, Duration::from_secs(120));
    let mut err = String::new();
    if let Some(mut e) = child.stderr.take() {
        let _ = std::io::Read::read_to_string(&mut e, &mut err);
    }
    assert_eq!(code, Some(0), "collect failed: {err}");
}

fn sidecars(store: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(store.join("hil"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    files
        .into_iter()
        .map(|f| (f.file_name().unwrap().into(), std::fs::read(&f).unwrap()))
        .collect()
}

#[test]
fn killed_collections_resume_to_the_uninterrupted_store() {
    let dir = tempfile::tempdir().unwrap();
    let reference = dir.path().join("reference.zarr");
    let started = Instant::now();
    finish(collect(&reference, false));
    let run_time = started.elapsed();
    let expected = kill_common::snapshot(&reference);
    assert_eq!(expected.len(), EPISODES);

    let mut rng = SplitMix64::new(20);
    let mut landings = Landings::default();
    let (mut resumes, mut rounds) = (0, 0);
    let target = kill_common::kill_points(50);
    while landings.kills < target {
        rounds += 1;
        let out = dir.path().join(format!("run{rounds}.zarr"));
        let mut published = Vec::new();
        loop {
            let resume = kill_common::partial(&out).exists();
            resumes += usize::from(resume);
            let mut child = collect(&out, resume);
            let after = run_time.mul_f64(rng.uniform() * 0.8);
            let staged = (rng.uniform() < 0.5).then(|| 1 + rng.below(8) as u32);
            if landings.kills >= target || !kill_later(&mut child, &out, after, staged) {
                finish(child);
                break;
            }
            landings.record(&out);
            let p = kill_common::partial(&out);
            if out.exists() {
                // Killed after the final rename.
                assert!(!p.exists(), "both the store and its partial exist");
                break;
            }
            if !p.exists() {
                continue;
            }
            let now = kill_common::snapshot(&p);
            if landings.kills % 10 == 0 && !now.is_empty() {
                kill_common::assert_dp_layout(&p, false);
            }
            kill_common::assert_keeps(&published, &now, "after a kill");
            kill_common::assert_keeps(&now, &expected, "against the uninterrupted run");
            published = now;
        }
        let got = kill_common::snapshot(&out);
        assert_eq!(got.len(), EPISODES, "round {rounds}");
        kill_common::assert_keeps(&expected, &got, "the resumed store");
        assert_eq!(sidecars(&out), sidecars(&reference), "round {rounds}");
    }
    kill_common::assert_dp_layout(&dir.path().join(format!("run{rounds}.zarr")), true);
    println!(
        "collect: {} kills ({} inside an append, {} with a file staged), {resumes} resumes, {rounds} stores, 0 failures",
        landings.kills, landings.mid_append, landings.mid_file
    );
}

/// Wait until `path` exists, at most `limit`.
fn wait_for_file(path: &Path, child: &mut Child, limit: Duration) {
    let deadline = Instant::now() + limit;
    while !path.exists() {
        assert!(
            Instant::now() < deadline,
            "{} never appeared",
            path.display()
        );
        assert!(child.try_wait().unwrap().is_none(), "it ended first");
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn hil(args: &[&str], paths: &[(&str, &Path)]) -> std::process::Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_avp-hil"));
    cmd.args(args);
    for (flag, path) in paths {
        if !flag.is_empty() {
            cmd.arg(flag);
        }
        cmd.arg(path);
    }
    cmd.output().unwrap()
}

/// Hostile stores and manifests stop the bench's commands (`collect --resume`, `render`,
/// `eval`) with one line and exit code 2, never a panic.
#[test]
fn hostile_inputs_stop_the_bench_with_one_line() {
    use serde_json::json;
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("c.zarr");
    let mut child = collect(&out, false);
    // Interrupted once it has begun: a partial store to resume.
    let ends = kill_common::partial(&out).join("meta/episode_ends/.zarray");
    wait_for_file(&ends, &mut child, Duration::from_secs(60));
    kill_common::kill(&mut child);
    let p = kill_common::partial(&out);
    kill_common::edit_zarray(&p, "meta/episode_ends", "shape", json!([]));
    let resumed = collect(&out, true).wait_with_output().unwrap();
    let err = kill_common::assert_bad_input(&resumed, "zero-dimensional episode_ends");
    assert!(err.contains("episode_ends"), "{err}");

    // `render` of a finished store whose arrays were edited.
    let good = dir.path().join("good.zarr");
    assert!(collect_command(&good, 1).output().unwrap().status.success());
    let fig = dir.path().join("fig");
    let drawn = hil(&["render"], &[("", &good), ("--out", &fig)]);
    assert!(
        drawn.status.success(),
        "{}",
        String::from_utf8_lossy(&drawn.stderr)
    );
    let huge = 1u64 << 40;
    let cases = [
        ("zero-dimensional state", "data/state", json!([]), "state"),
        (
            "mel rows 32 wide",
            "data/audio_mel",
            json!([1, 10, 32]),
            "audio_mel",
        ),
        ("state rows huge", "data/state", json!([huge, 10]), "state"),
        (
            "points huge",
            "data/point_cloud",
            json!([1, huge, 3]),
            "point_cloud",
        ),
        (
            "episode_ends huge",
            "meta/episode_ends",
            json!([huge]),
            "episode_ends",
        ),
    ];
    for (what, array, shape, needle) in cases {
        let case = dir.path().join(format!("{}.zarr", what.replace(' ', "_")));
        avp_testkit::copy_tree(&good, &case);
        kill_common::edit_zarray(&case, array, "shape", shape);
        let rendered = hil(&["render"], &[("", &case), ("--out", &fig)]);
        let err = kill_common::assert_bad_input(&rendered, what);
        assert!(err.contains(needle), "{what}: {err}");
    }

    // `eval` of checkpoints whose manifest or weights were edited.
    let policy = dir.path().join("policy");
    let norm = avp_models::normaliser::LimitsNormaliser {
        min: vec![-1.0; 10],
        max: vec![1.0; 10],
    };
    avp_models::fixtures::random_tiny_checkpoint(
        &policy,
        avp_models::FusionKind::Hierarchical,
        norm,
        1,
    )
    .unwrap();
    type Edit = Box<dyn Fn(&Path)>;
    let manifest_edit = |f: fn(&mut serde_json::Value)| -> Edit {
        Box::new(move |ckpt: &Path| {
            let file = ckpt.join(avp_models::checkpoint::MANIFEST_FILE);
            let mut m: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
            f(&mut m);
            std::fs::write(&file, m.to_string()).unwrap();
        })
    };
    let cases: Vec<(&str, Edit, &str)> = vec![
        (
            "heads = 0",
            manifest_edit(|m| m["config"]["heads"] = json!(0)),
            "heads",
        ),
        (
            "groups = 0",
            manifest_edit(|m| m["config"]["groups"] = json!(0)),
            "groups",
        ),
        (
            "65 U-Net levels",
            manifest_edit(|m| m["config"]["down_dims"] = json!(vec![32; 65])),
            "down_dims",
        ),
        (
            "d huge",
            manifest_edit(|m| m["config"]["d"] = json!(1u64 << 40)),
            "d = ",
        ),
        (
            "truncated weights",
            Box::new(|ckpt: &Path| {
                let w = ckpt.join(avp_models::checkpoint::WEIGHTS_FILE);
                let len = std::fs::metadata(&w).unwrap().len();
                std::fs::OpenOptions::new()
                    .write(true)
                    .open(&w)
                    .unwrap()
                    .set_len(len / 2)
                    .unwrap();
            }),
            "sha256",
        ),
        (
            "not a manifest",
            Box::new(|ckpt: &Path| {
                std::fs::write(ckpt.join(avp_models::checkpoint::MANIFEST_FILE), "{").unwrap();
            }),
            "manifest",
        ),
    ];
    for (what, edit, needle) in cases {
        let case = dir.path().join(what.replace([' ', '='], "_"));
        avp_testkit::copy_tree(&policy, &case);
        edit(&case);
        let eval = hil(
            &["eval", "--episodes", "1"],
            &[("--policy", &case), ("--out", &dir.path().join("eval"))],
        );
        let err = kill_common::assert_bad_input(&eval, what);
        assert!(err.contains(needle), "{what}: {err}");
    }
}
