//! Latency compensation with a real (tiny) policy: executed action k is meant for
//! `t_obs + k · 100 ms`; a slow inference drops the actions whose time has passed, keeps the
//! others' times, and is logged as late. Once in virtual time (deterministic), once in the
//! real-time runner with a policy that sleeps.

mod run_common;

use std::time::Duration;

use avp_host::edge_link::{FrameRecord, TimedFrame};
use avp_host::motion::{Pose, Seconds};
use avp_host::run::inference::ActionSource;
use avp_host::run::log::Record;
use avp_host::run::{
    controller_config, Controller, RunConfig, RunOptions, Sample, TimedCloud, TimedState,
};
use avp_models::policy::{ActionChunk, Observation, ObservationShape, Policy};
use avp_protocol::nuc_link::{ErrorFlags, RobotMode};
use nalgebra::{UnitQuaternion, Vector3};

/// The measured state at `pose`, its closure read as open (as before closure was part of it).
fn state(t: Seconds, pose: Pose) -> TimedState {
    TimedState {
        t,
        pose: Pose {
            closure: 0.0,
            ..pose
        },
        errors: ErrorFlags::NONE,
        mode: RobotMode::Tracking,
    }
}

/// A simulated world at 1 kHz: audio every 10 ms, a cloud every 33 ms, and a perfect robot
/// whose measured pose is the last setpoint. Each inference answers `latency` after it was
/// asked. Returns the controller after `seconds`.
fn simulate(policy: &mut Policy, latency: Seconds, seconds: f64) -> Controller {
    let config = RunConfig::default();
    let shape = policy.observation_shape();
    let cfg = controller_config(&config, &shape, policy.config().n_action_exec);
    let start_pose = Pose::new(
        Vector3::from(run_common::START),
        UnitQuaternion::identity(),
        0.0,
    );
    let mut ctrl = Controller::new(cfg, Seconds(0.0), &state(Seconds(0.0), start_pose)).unwrap();
    let mut pending: Option<(Seconds, u64, Result<ActionChunk, String>)> = None;
    let mut pose = start_pose;
    for ms in 0..(seconds * 1000.0) as u64 {
        let t = Seconds(ms as f64 * 1e-3);
        if ms % 10 == 0 {
            ctrl.observe(Sample::Audio(TimedFrame {
                t_host_us: ms * 1000,
                t_rx_us: ms * 1000,
                frame: FrameRecord {
                    seq: (ms / 10) as u32,
                    t_edge_us: ms * 1000,
                    mel_q: [72; 64],
                    mel_db: [-60.0; 64],
                    onset_strength: 0.0,
                    onset_us: None,
                    dsp_epoch: 0,
                },
            }));
        }
        if ms % 33 == 0 {
            ctrl.observe(Sample::Cloud(TimedCloud {
                t,
                points: vec![[0.5, 0.0, 0.05]; shape.n_points],
            }));
        }
        ctrl.observe(Sample::Robot(state(t, pose)));
        if let Some(req) = ctrl.plan(t) {
            let chunk = ActionSource::act(policy, &req.observation, req.seed);
            pending = Some((t + latency, req.id, chunk));
        }
        if pending
            .as_ref()
            .is_some_and(|(at, _, _)| at.0 <= t.0 + 1e-9)
        {
            let (_, id, chunk) = pending.take().unwrap();
            ctrl.deliver(t, id, chunk.as_ref().map_err(|e| e.clone()));
        }
        pose = ctrl.step(t).pose;
    }
    ctrl
}

fn tiny() -> (tempfile::TempDir, Policy) {
    run_common::init();
    let dir = tempfile::tempdir().unwrap();
    let path = run_common::tiny_policy(dir.path());
    let policy = Policy::load(&path, tch_cpu()).unwrap();
    (dir, policy)
}

fn tch_cpu() -> tch::Device {
    tch::Device::Cpu
}

#[test]
fn virtual_time_a_slow_inference_drops_its_stale_actions() {
    let (_dir, mut policy) = tiny();
    let n_a = policy.config().n_action_exec as u64;
    // Fast: only the action meant for the observation time itself has passed on arrival.
    let mut fast = simulate(&mut policy, Seconds(0.02), 2.0);
    let s = *fast.stats();
    assert!(s.chunks_accepted >= 15, "{s:?}");
    assert_eq!(s.late_chunks, 0);
    assert_eq!(s.stale_actions, s.chunks_accepted);
    assert_eq!(s.skipped_ticks, 0);
    let _ = fast.drain_events();
    // Slow (250 ms > the 100 ms budget): actions at +0, +100 and +200 ms have passed.
    let mut slow = simulate(&mut policy, Seconds(0.25), 2.0);
    let s = *slow.stats();
    assert!(s.chunks_accepted >= 5, "{s:?}");
    assert_eq!(s.late_chunks, s.chunks_accepted + s.chunks_rejected);
    assert_eq!(s.stale_actions, 3 * s.chunks_accepted);
    assert!(s.skipped_ticks >= s.chunks_accepted, "{s:?}");
    for e in slow.drain_events() {
        if let avp_host::run::Event::Chunk(o) = e {
            // The request goes out at the first step after the previous answer, a few ms after
            // its observation time (within one audio frame), so latency is 250 ms + that.
            assert!(
                o.late && (0.25 - 1e-9..0.26).contains(&o.latency.0),
                "{:?}",
                o.latency
            );
            let report = o.result.unwrap();
            assert_eq!(report.dropped_stale, 3);
            assert_eq!(report.executed, (n_a - 3) as usize);
            for (k, a) in o.actions.actions.iter().enumerate() {
                assert!(
                    (a.t.0 - (o.t_obs.0 + 0.1 * k as f64)).abs() < 1e-9,
                    "never re-timed"
                );
            }
        }
    }
}

#[test]
fn virtual_time_is_deterministic() {
    let (_dir, mut policy) = tiny();
    let a = simulate(&mut policy, Seconds(0.05), 1.0);
    let b = simulate(&mut policy, Seconds(0.05), 1.0);
    assert_eq!(a.last_setpoint(), b.last_setpoint());
    assert_eq!(a.stats(), b.stats());
}

/// The tiny policy, 200 ms slow.
struct Slow(Policy);

impl ActionSource for Slow {
    fn shape(&self) -> ObservationShape {
        self.0.observation_shape()
    }
    fn executed_actions(&self) -> usize {
        self.0.config().n_action_exec
    }
    fn act(&mut self, obs: &Observation, seed: u64) -> Result<ActionChunk, String> {
        std::thread::sleep(Duration::from_millis(200));
        ActionSource::act(&mut self.0, obs, seed)
    }
}

#[test]
fn real_time_a_slow_inference_is_logged_late() {
    run_common::init();
    let dir = tempfile::tempdir().unwrap();
    let path = run_common::tiny_policy(dir.path());
    let bench = run_common::bench();
    let nuc = run_common::nuc();
    let clouds = run_common::CloudServer::start(32);
    let log = dir.path().join("run.jsonl");
    let cfg = run_common::config(
        dir.path(),
        Some(&path),
        bench.path(),
        &run_common::sim_cloud(clouds.addr),
        nuc.local_addr(),
        &format!(
            "[log]\nfile = {:?}\nstatus = false\n",
            log.display().to_string()
        ),
    );
    let config = RunConfig::load(&cfg).unwrap();
    let factory: avp_host::run::runner::PolicyFactory = Box::new(move || {
        avp_models::set_num_threads(1);
        let p = Policy::load(&path, tch::Device::Cpu).map_err(|e| e.to_string())?;
        Ok(Box::new(Slow(p)) as Box<dyn ActionSource>)
    });
    let options = RunOptions {
        duration: Some(Duration::from_secs(60)),
        quiet: true,
    };
    let handle = avp_host::run::start(config, factory, options).unwrap();
    // Three late chunks, however long a loaded machine takes to bring the sensors up.
    assert!(
        avp_testkit::wait_until(Duration::from_secs(30), || handle
            .status()
            .stats
            .late_chunks
            >= 3),
        "{:?}",
        handle.status().stats
    );
    handle
        .stop_handle()
        .request(avp_host::safety::StopCause::Operator);
    let report = handle.join().unwrap();
    let s = report.stats;
    assert!(s.late_chunks >= 3, "{s:?}");
    assert!(s.stale_actions >= 2 * s.chunks_accepted, "{s:?}");
    assert!(s.max_latency.0 >= 0.2);
    let records = avp_host::run::log::read(&log).unwrap().records;
    let chunks: Vec<&Record> = records
        .iter()
        .filter(|r| matches!(r, Record::Chunk { .. }))
        .collect();
    assert!(chunks.len() >= 3);
    for c in &chunks {
        let Record::Chunk {
            late,
            latency_s,
            accepted,
            dropped_stale,
            ..
        } = c
        else {
            unreachable!()
        };
        assert!(*late, "{c:?}");
        assert!(*latency_s >= 0.2);
        if *accepted {
            assert!(*dropped_stale >= 2, "{c:?}");
        }
    }
    assert!(records.iter().any(|r| matches!(r, Record::End { .. })));
}
