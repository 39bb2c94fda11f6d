//! `avp-hil bench`: speed measurements as commands (not timed tests).
//! - `fps`: a full-resolution (1280×720) simulated D455 frame of the pouring scene, cropped to a
//!   large box (about 220 000 points), sampled to 1024 points with the host's exact FPS.
//! - `collect`: a collection into a temporary store, timed end to end.
//! - `realtime`: the real-time loop's promised figures, from three `avp run` episodes on the
//!   bench ([`crate::loops::realtime`]; the `avp` binary next to this one): setpoint rate and jitter,
//!   a click's latency to the host and to the first setpoint, and the hold after killing the
//!   MCU and the NUC. Fails (exit 1) when a figure misses its promise; the tests
//!   (`hil/tests/realtime.rs`) keep only generous bounds, as a loaded machine needs.

use std::time::Instant;

use avp_host::point_cloud::{
    deproject_crop, farthest_point_indices, farthest_point_indices_reference, WorkspaceBox,
};
use nalgebra::Isometry3;

use crate::actors::actor::ScriptedActor;
use crate::data::collect::{self, CollectArgs};
use crate::error::HilError;
use crate::sim::camera::{Camera, Shape};
use crate::sim::container::ContainerId;
use crate::sim::pouring::{pose_for_lip, Pouring};
use crate::sim::rng::SimRng;
use crate::sim::robot::Robot;
use crate::sim::task::{Task, TaskKind};

/// Arguments of `avp-hil bench`.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {
    /// What to measure: fps, collect or realtime.
    pub what: String,
    /// fps: points to sample.
    #[arg(long, default_value_t = 1024)]
    pub k: usize,
    /// fps: repetitions (the median is reported).
    #[arg(long, default_value_t = 15)]
    pub repeat: usize,
    /// fps: also run the textbook algorithm once and check the indices are identical.
    #[arg(long)]
    pub check: bool,
    /// collect: task.
    #[arg(long, default_value = "pour")]
    pub task: TaskKind,
    /// collect: episodes.
    #[arg(long, default_value_t = 100)]
    pub episodes: usize,
    /// collect: worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
}

/// Runs the benchmark; returns the report line.
pub fn run(args: &BenchArgs) -> Result<String, HilError> {
    match args.what.as_str() {
        "fps" => fps(args),
        "collect" => collect_bench(args),
        "realtime" => realtime_bench(),
        other => Err(HilError::BadInput(format!(
            "unknown benchmark `{other}` (expected fps, collect or realtime)"
        ))),
    }
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(f64::total_cmp);
    xs[xs.len() / 2]
}

/// The full-resolution depth frame of a pouring scene and the crop it is measured with.
pub fn full_frame_cloud() -> (avp_host::point_cloud::Cloud, f64) {
    let ws = WorkspaceBox {
        min: [0.10, -0.30, -0.01],
        max: [0.90, 0.32, 0.45],
    };
    let mut cam = Camera::with_downscale(ws, SimRng::new(5), 1);
    let task = Pouring::new(ContainerId::I, 5);
    let robot = Robot::new(
        pose_for_lip(nalgebra::Vector3::new(0.55, 0.0, 0.16), 0.9),
        SimRng::new(6),
    );
    let mut shapes: Vec<Shape> = Vec::new();
    task.scene(&robot, &mut shapes);
    let depth = cam.render(&shapes);
    let intr = cam.roi_intrinsics();
    let iso: Isometry3<f32> = cam.extrinsics().cast();
    let t = Instant::now();
    let cloud = deproject_crop(&depth, &intr, &iso, &ws).unwrap_or_default();
    (cloud, t.elapsed().as_secs_f64())
}

fn fps(args: &BenchArgs) -> Result<String, HilError> {
    if args.k == 0 || args.repeat == 0 {
        return Err(HilError::BadInput(
            "--k and --repeat must be at least 1".into(),
        ));
    }
    let (cloud, deproject_s) = full_frame_cloud();
    let mut times = Vec::with_capacity(args.repeat);
    let mut idx = Vec::new();
    for _ in 0..args.repeat {
        let t = Instant::now();
        idx = farthest_point_indices(&cloud, args.k);
        times.push(t.elapsed().as_secs_f64());
    }
    let mut line = format!(
        "fps: {} points → {} in {:.2} ms median ({:.2} min, {:.2} max) over {} runs, one thread; deprojection + crop of the 1280×720 frame {:.2} ms",
        cloud.len(),
        args.k,
        median(times.clone()) * 1e3,
        times.iter().cloned().fold(f64::INFINITY, f64::min) * 1e3,
        times.iter().cloned().fold(0.0, f64::max) * 1e3,
        args.repeat,
        deproject_s * 1e3
    );
    if args.check {
        let t = Instant::now();
        let want = farthest_point_indices_reference(&cloud, args.k);
        let ref_s = t.elapsed().as_secs_f64();
        if want != idx {
            return Err(HilError::Runtime(
                "fast FPS differs from the textbook algorithm".into(),
            ));
        }
        line.push_str(&format!(
            "; identical to the textbook algorithm ({:.0} ms)",
            ref_s * 1e3
        ));
    }
    Ok(line)
}

fn collect_bench(args: &BenchArgs) -> Result<String, HilError> {
    let out = std::env::temp_dir().join(format!("avp-hil-bench-{}.zarr", std::process::id()));
    let cargs = CollectArgs {
        task: args.task,
        container: ContainerId::I,
        episodes: args.episodes,
        seed: 1,
        out: out.clone(),
        overwrite: true,
        resume: false,
        controller: ScriptedActor::Expert,
        points: 1024,
        threads: args.threads,
        dagger: None,
        noise: 0.0,
    };
    let summary = collect::run(&cargs);
    let _ = std::fs::remove_dir_all(&out);
    let _ = std::fs::remove_dir_all(collect::partial_path(&out));
    Ok(format!("bench collect: {}", summary?))
}

/// The real-time loop's promises: setpoints at 1 kHz (above 800 Hz over an episode, jitter
/// p50 under 1 ms), a click heard by the host within 100 ms and reflected in a setpoint within
/// 300 ms, and a hold within one watchdog period (+ 25 ms) of a part's death.
const MIN_SETPOINT_HZ: f64 = 800.0;
const MAX_JITTER_P50_MS: f64 = 1.0;
const MAX_CLICK_TO_HOST_MS: f64 = 100.0;
const MAX_CLICK_TO_SETPOINT_MS: f64 = 300.0;
const HOLD_SLACK_S: f64 = 0.025;

fn realtime_bench() -> Result<String, HilError> {
    use crate::loops::realtime::{self, Kill, RealtimeOptions};
    use crate::sim::world::{EpisodeSpec, World};
    use avp_host::safety::WatchdogConfig;

    let dir = tempfile::tempdir().map_err(|e| HilError::io(std::env::temp_dir(), e))?;
    let spec = EpisodeSpec {
        task: TaskKind::Pour,
        container: ContainerId::Ii,
        seed: 5,
    };
    let start = World::new(spec, 32).robot_pose();
    let policy = realtime::random_policy(dir.path(), &start, 3)?;
    let episode = |name: &str, max_s: f64, kill: Option<Kill>| {
        let opts = RealtimeOptions {
            watchdog_kill: kill,
            max_s: Some(max_s),
            click_at_s: Some(max_s * 0.4),
            ..RealtimeOptions::new(dir.path().join(name))
        };
        realtime::run_episode(spec, &policy, &opts)
    };
    let mut missed = Vec::new();
    let mut check = |ok: bool, what: String| {
        if !ok {
            missed.push(what);
        }
    };
    let ep = episode("run", 6.0, None)?;
    let (p50, p99) = ep.jitter_ms;
    check(
        ep.setpoint_rate_hz > MIN_SETPOINT_HZ,
        format!(
            "setpoint rate {:.0} Hz (> {MIN_SETPOINT_HZ})",
            ep.setpoint_rate_hz
        ),
    );
    check(
        p50 < MAX_JITTER_P50_MS,
        format!("jitter p50 {p50:.2} ms (< {MAX_JITTER_P50_MS})"),
    );
    let click = ep
        .click_latency_ms
        .ok_or_else(|| HilError::Runtime("the click was not heard".into()))?;
    check(
        click.to_host_ms < MAX_CLICK_TO_HOST_MS,
        format!(
            "click to host {:.0} ms (< {MAX_CLICK_TO_HOST_MS})",
            click.to_host_ms
        ),
    );
    check(
        click.to_setpoint_ms < MAX_CLICK_TO_SETPOINT_MS,
        format!(
            "click to setpoint {:.0} ms (< {MAX_CLICK_TO_SETPOINT_MS})",
            click.to_setpoint_ms
        ),
    );
    let watchdog = WatchdogConfig::default();
    let mut holds = Vec::new();
    for (name, kill, period) in [
        ("mcu", Kill::Mcu { at_s: 3.0 }, watchdog.audio.0),
        ("nuc", Kill::Nuc { at_s: 3.0 }, watchdog.robot_state.0),
    ] {
        let killed = episode(name, 5.0, Some(kill))?;
        let (after, _) = killed.hold.ok_or_else(|| {
            HilError::Runtime(format!(
                "no hold after killing the {name}: {}",
                killed.summary
            ))
        })?;
        check(
            after <= period + HOLD_SLACK_S,
            format!(
                "{name} killed: hold after {:.0} ms (<= {:.0})",
                after * 1e3,
                (period + HOLD_SLACK_S) * 1e3
            ),
        );
        holds.push(format!(
            "{name} {:.0} ms (watchdog {:.0})",
            after * 1e3,
            period * 1e3
        ));
    }
    let line = format!(
        "realtime: setpoints {:.0} Hz, jitter p50/p99 {p50:.2} / {p99:.2} ms; click to host {:.0} ms, to setpoint {:.0} ms; killed → hold: {}",
        ep.setpoint_rate_hz,
        click.to_host_ms,
        click.to_setpoint_ms,
        holds.join(", ")
    );
    if missed.is_empty() {
        Ok(line)
    } else {
        Err(HilError::Runtime(format!(
            "{line}; promises missed: {}",
            missed.join("; ")
        )))
    }
}
