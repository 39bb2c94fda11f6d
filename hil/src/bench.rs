//! `avp-hil bench`: speed measurements as commands (not timed tests).
//! - `fps`: a full-resolution (1280×720) simulated D455 frame of the pouring scene, cropped to a
//!   large box (about 220 000 points), sampled to 1024 points with the host's exact FPS.
//! - `collect`: a collection into a temporary store, timed end to end.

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
    /// What to measure: fps or collect.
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
        other => Err(HilError::BadInput(format!(
            "unknown benchmark `{other}` (expected fps or collect)"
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
        noise: 0.0,
    };
    let summary = collect::run(&cargs);
    let _ = std::fs::remove_dir_all(&out);
    let _ = std::fs::remove_dir_all(collect::partial_path(&out));
    Ok(format!("bench collect: {}", summary?))
}
