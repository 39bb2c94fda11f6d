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

fn collect(out: &Path, resume: bool) -> Child {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_avp-hil"));
    cmd.args(["collect", "--task", "cabinet", "--seed", "5", "--threads", "1"])
        .args(["--points", "64", "--episodes", &EPISODES.to_string(), "--out"])
        .arg(out)
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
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

/// Hostile stores and manifests stop the bench's commands with one line and exit code 2.
#[test]
fn hostile_inputs_stop_the_bench_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("c.zarr");
    let mut child = collect(&out, false);
    // Interrupted once it has begun: a partial store to resume.
    while !kill_common::partial(&out).join("meta/episode_ends/.zarray").exists() {
        std::thread::sleep(Duration::from_millis(5));
    }
    kill_common::kill(&mut child);
    let p = kill_common::partial(&out);
    kill_common::edit_zarray(&p, "meta/episode_ends", "shape", serde_json::json!([]));
    let resumed = collect(&out, true).wait_with_output().unwrap();
    let err = kill_common::assert_bad_input(&resumed, "zero-dimensional episode_ends");
    assert!(err.contains("episode_ends"), "{err}");

    let policy = dir.path().join("policy");
    let norm = avp_models::normaliser::LimitsNormaliser {
        min: vec![-1.0; 10],
        max: vec![1.0; 10],
    };
    avp_hil::policy_eval::fixtures::random_tiny_checkpoint(
        &policy,
        avp_models::FusionKind::Hierarchical,
        norm,
        1,
    )
    .unwrap();
    let manifest = policy.join(avp_models::checkpoint::MANIFEST_FILE);
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&manifest).unwrap()).unwrap();
    m["config"]["heads"] = serde_json::json!(0);
    std::fs::write(&manifest, m.to_string()).unwrap();
    let eval = Command::new(env!("CARGO_BIN_EXE_avp-hil"))
        .args(["eval", "--episodes", "1", "--policy"])
        .arg(&policy)
        .output()
        .unwrap();
    let err = kill_common::assert_bad_input(&eval, "heads = 0");
    assert!(err.contains("heads"), "{err}");
}
