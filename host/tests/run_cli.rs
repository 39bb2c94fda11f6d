//! The `avp run` / `avp record` command lines: bad configurations exit 2 with one line naming
//! the key; a short run against the bench exits 0, writes its log, and `--plot` draws it.

mod run_common;

use std::path::Path;
use std::process::{Command, Output};

fn avp(args: &[&str], config: Option<&Path>) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_avp"));
    cmd.args(args);
    if let Some(c) = config {
        cmd.arg("--config").arg(c);
    }
    cmd.output().unwrap()
}

fn one_line_exit_2(out: &Output, needle: &str) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "stderr: {err}");
    assert_eq!(err.trim_end().lines().count(), 1, "one line: {err:?}");
    assert!(err.starts_with("avp: "), "{err}");
    assert!(err.contains(needle), "{needle:?} not in {err:?}");
}

#[test]
fn bad_configurations_exit_2_with_one_line_naming_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let cases = [
        (
            "[robot]\nnuc = \"127.0.0.1:1\"\nspeed = 3\n",
            "run",
            "robot.speed: unknown key",
        ),
        (
            "[control]\nstream_rate_hz = \"fast\"\n",
            "run",
            "control.stream_rate_hz: must be a finite number",
        ),
        (
            "[control]\nstream_rate_hz = 100\n",
            "run",
            "control.stream_rate_hz: must be within",
        ),
        (
            "[audio]\nsource = \"radio\"\n",
            "run",
            "audio.source: unknown audio source",
        ),
        (
            "[point_cloud]\nsource = \"replay\"\n",
            "run",
            "point_cloud.replay: missing",
        ),
        (
            "[point_cloud]\nsource = \"sim\"\n",
            "run",
            "policy: missing",
        ),
        (
            "[policy]\ncheckpoint = \"nowhere\"\n[point_cloud]\nsource = \"sim\"\n",
            "run",
            "policy.checkpoint: no checkpoint",
        ),
        (
            "[policy]\ncheckpoint = \"nowhere\"\n",
            "run",
            "point_cloud.source: \"realsense\" needs avp built with `--features realsense`",
        ),
        (
            "[robot.limits]\ntranslation = [2.0, 1.0, 1.0]\n",
            "run",
            "robot.limits.translation:",
        ),
        (
            "[robot]\nworkspace_min = [0.5, 0, 0]\nworkspace_max = [0.4, 1, 1]\n",
            "run",
            "robot.workspace_max:",
        ),
        (
            "[point_cloud.extrinsics]\nrotation_xyzw = [1, 1, 0, 0]\n",
            "run",
            "point_cloud.extrinsics.rotation_xyzw:",
        ),
        ("[control\n", "run", "not valid TOML at line 1"),
        (
            "[point_cloud]\nsource = \"sim\"\n",
            "record",
            "record: missing",
        ),
        (
            "[point_cloud]\nsource = \"sim\"\n[record]\nstore = \"s.zarr\"\n",
            "record",
            "robot.key_file: missing (required)",
        ),
        (
            "[point_cloud]\nsource = \"sim\"\n[record]\nstore = \"s.zarr\"\n[robot]\nkey_file = \"loose.key\"\n",
            "record",
            "is accessible by group or others (mode 0644); chmod 600",
        ),
        (
            "[point_cloud]\nsource = \"sim\"\n[record]\nstore = \"s.zarr\"\n[robot]\nkey_file = \"short.key\"\n",
            "record",
            "the key must be 64 hexadecimal digits",
        ),
    ];
    {
        use std::os::unix::fs::PermissionsExt;
        let write = |name: &str, text: &str, mode: u32| {
            let p = dir.path().join(name);
            std::fs::write(&p, text).unwrap();
            std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).unwrap();
        };
        write("loose.key", run_common::TEST_KEY_HEX, 0o644);
        write("short.key", "abcd", 0o600);
    }
    for (i, (text, command, needle)) in cases.iter().enumerate() {
        let path = dir.path().join(format!("bad{i}.toml"));
        std::fs::write(&path, text).unwrap();
        let out = avp(&[command], Some(&path));
        one_line_exit_2(&out, needle);
    }
    one_line_exit_2(
        &avp(&["run"], Some(&dir.path().join("absent.toml"))),
        "cannot read",
    );
    one_line_exit_2(
        &avp(
            &["run", "--duration=-1"],
            Some(&dir.path().join("bad0.toml")),
        ),
        "--duration",
    );
    assert_eq!(
        avp(&["run"], None).status.code(),
        Some(2),
        "--config is required"
    );
}

#[test]
fn a_short_run_exits_0_and_its_log_can_be_drawn() {
    run_common::init();
    let dir = tempfile::tempdir().unwrap();
    let policy = run_common::tiny_policy(dir.path());
    let bench = run_common::bench();
    let nuc = run_common::nuc();
    let clouds = run_common::CloudServer::start(32);
    let log = dir.path().join("logs/run.jsonl");
    let store = dir.path().join("logs/run.zarr");
    let cfg = run_common::config(
        dir.path(),
        Some(&policy),
        bench.path(),
        &run_common::sim_cloud(clouds.addr),
        nuc.local_addr(),
        &format!(
            "[log]\nfile = {:?}\nstore = {:?}\nframes = true\n",
            log.display().to_string(),
            store.display().to_string()
        ),
    );
    let out = avp(&["run", "--duration", "2", "--quiet"], Some(&cfg));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{err}");
    assert!(
        err.contains("chunks accepted") && err.contains("stopped by the operator"),
        "{err}"
    );
    let text = std::fs::read_to_string(&log).unwrap();
    let kinds: Vec<String> = text
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["type"]
                .as_str()
                .unwrap()
                .to_owned()
        })
        .collect();
    for kind in ["start", "chunk", "setpoint", "status", "end", "frame"] {
        assert!(kinds.iter().any(|k| k == kind), "no {kind} record");
    }
    // Every wire frame, as received: 100 a second, in order, 64 codes each.
    let contents = avp_host::run::log::read(&log).unwrap();
    let records = contents.records;
    // Every line the writer wrote is a record this build knows, whole.
    assert_eq!((records.len(), contents.cut_off), (kinds.len(), None));
    assert!(!records.contains(&avp_host::run::log::Record::Other));
    let frames: Vec<_> = records
        .iter()
        .filter_map(|r| match r {
            avp_host::run::log::Record::Frame(f) => Some(f),
            _ => None,
        })
        .collect();
    assert_eq!(frames.len(), kinds.iter().filter(|k| *k == "frame").count());
    assert!(frames.len() >= 150, "{} frames in 2 s", frames.len());
    assert!(frames.iter().all(|f| f.mel.len() == avp_edge::N_MELS));
    assert!(frames
        .windows(2)
        .all(|w| w[1].seq > w[0].seq && w[1].t >= w[0].t));
    // The run as a replay buffer: what `avp-hil render` draws.
    let buf = avp_dataset::ReplayBuffer::open(&store).unwrap();
    assert_eq!(buf.n_episodes(), 1);
    assert!(buf.n_steps() >= 10, "{} steps", buf.n_steps());
    let fig = dir.path().join("fig");
    let plot = avp(
        &[
            "run",
            "--plot",
            log.to_str().unwrap(),
            "--out",
            fig.to_str().unwrap(),
        ],
        None,
    );
    assert_eq!(
        plot.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&plot.stderr)
    );
    let svg = std::fs::read_to_string(fig.join("run.svg")).unwrap();
    assert!(svg.contains("mel band (centre Hz)"), "the frames drawn");
    assert!(svg.contains("time (s)") && svg.contains("tilt from vertical (deg)"));
}
