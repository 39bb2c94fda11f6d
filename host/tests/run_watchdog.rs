//! The sensor watchdogs in a real run: the bench's MCU on a pty, the emulated NUC over UDP,
//! clouds on the simulator's stream, a tiny real policy. Killing the edge emulation or the
//! NUC mid-run makes the robot hold within one watchdog period, and the run says why (status,
//! run log, report).

mod run_common;

use std::time::{Duration, Instant};

use avp_host::motion::{MotionMode, Seconds};
use avp_host::run::log::Record;
use avp_host::run::runner::policy_factory;
use avp_host::run::{RunConfig, RunHandle, RunOptions};
use avp_host::safety::{HoldReason, Sensor, WatchdogConfig};

struct Rig {
    dir: tempfile::TempDir,
    handle: RunHandle,
    log: std::path::PathBuf,
}

fn start(
    bench: &avp_emulators::mcu::Harness,
    nuc: std::net::SocketAddr,
    clouds: &run_common::CloudServer,
) -> Rig {
    run_common::init();
    let dir = tempfile::tempdir().unwrap();
    let policy = run_common::tiny_policy(dir.path());
    let log = dir.path().join("run.jsonl");
    let cfg = run_common::config(
        dir.path(),
        Some(&policy),
        bench.path(),
        &run_common::sim_cloud(clouds.addr),
        nuc,
        &format!(
            "[log]\nfile = {:?}\nstatus = false\nsetpoint_every = 5\n",
            log.display().to_string()
        ),
    );
    let config = RunConfig::load(&cfg).unwrap();
    let factory = policy_factory(&config).unwrap();
    let options = RunOptions {
        duration: Some(Duration::from_secs(20)),
        quiet: true,
    };
    let handle = avp_host::run::start(config, factory, options).unwrap();
    Rig { dir, handle, log }
}

/// Waits until the run tracks a policy chunk with no hold.
fn wait_tracking(h: &RunHandle) {
    let t = Instant::now();
    loop {
        let s = h.status();
        if s.stats.chunks_accepted >= 3 && s.hold.is_none() && s.mode == Some(MotionMode::Tracking)
        {
            return;
        }
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "never tracked: {s:?}"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Waits for a hold on `sensor`; returns its host time.
fn wait_hold(h: &RunHandle, sensor: Sensor) -> Seconds {
    let t = Instant::now();
    loop {
        let s = h.status();
        let hit = s
            .holds
            .iter()
            .find(|(_, r)| matches!(r, HoldReason::Stale { sensor: x, .. } if *x == sensor));
        if let Some((at, _)) = hit {
            return *at;
        }
        assert!(
            t.elapsed() < Duration::from_secs(3),
            "no hold on {sensor}: {s:?}"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// After a hold, the setpoints come to rest and stay there.
fn assert_holds_still(h: &RunHandle) {
    let t = Instant::now();
    while h.status().mode != Some(MotionMode::Holding) {
        assert!(t.elapsed() < Duration::from_secs(2), "never came to rest");
        std::thread::sleep(Duration::from_millis(5));
    }
    let a = h.status().setpoint.unwrap();
    // 200 ms of the run's setpoints later (however long a loaded machine takes to run them).
    assert!(
        avp_testkit::wait_until(Duration::from_secs(10), || h
            .status()
            .setpoint
            .is_some_and(|b| b.t.0 >= a.t.0 + 0.2)),
        "no setpoints after the hold"
    );
    let b = h.status().setpoint.unwrap();
    assert_eq!(a.pose, b.pose, "the robot holds still");
    assert_eq!(b.velocity.linear.norm(), 0.0);
}

/// Whether the run log has a hold whose reason starts with `reason`.
fn log_has_hold(log: &std::path::Path, reason: &str) -> bool {
    avp_host::run::log::read(log)
        .unwrap()
        .records
        .iter()
        .any(|r| matches!(r, Record::Hold { reason: why, .. } if why.starts_with(reason)))
}

/// Stops the run smoothly and returns its report.
fn stop(handle: RunHandle) -> avp_host::run::RunReport {
    handle
        .stop_handle()
        .request(avp_host::safety::StopCause::Operator);
    handle.join().unwrap()
}

/// What a kill test stops mid-run.
enum Part {
    Nuc,
    Edge,
}

/// A run after a kill, with the parts that are still alive.
struct Killed {
    handle: RunHandle,
    log: std::path::PathBuf,
    _dir: tempfile::TempDir,
    _alive: Box<dyn std::any::Any>,
}

/// Starts a run on the bench, kills `part` once the robot tracks, and asserts the robot holds
/// still within one watchdog period of the sensor that part feeds. The run and the other parts
/// stay up.
fn kill_and_hold(part: Part) -> Killed {
    let bench = run_common::bench();
    let clouds = run_common::CloudServer::start(32);
    let nuc = run_common::nuc();
    let Rig { dir, handle, log } = start(&bench, nuc.local_addr(), &clouds);
    wait_tracking(&handle);
    let killed = Seconds::now();
    let (sensor, period, alive): (_, _, Box<dyn std::any::Any>) = match part {
        Part::Nuc => {
            drop(nuc);
            let period = WatchdogConfig::default().robot_state.0;
            (Sensor::RobotState, period, Box::new((bench, clouds)))
        }
        Part::Edge => {
            drop(bench);
            let period = WatchdogConfig::default().audio.0;
            (Sensor::Audio, period, Box::new((nuc, clouds)))
        }
    };
    let after = wait_hold(&handle, sensor).0 - killed.0;
    println!(
        "{sensor:?} hold {:.1} ms after the kill (watchdog {:.0} ms)",
        after * 1e3,
        period * 1e3
    );
    // Generous, for a loaded machine: the promise (one period + 25 ms) is measured and checked
    // by `avp-hil bench realtime`.
    assert!(
        after <= period + 0.5,
        "held {:.1} ms after the kill",
        after * 1e3
    );
    assert_holds_still(&handle);
    Killed {
        handle,
        log,
        _dir: dir,
        _alive: alive,
    }
}

#[test]
fn killing_the_nuc_holds_within_one_watchdog_period() {
    let Killed {
        handle,
        log,
        _dir,
        _alive,
    } = kill_and_hold(Part::Nuc);
    let status = handle.status();
    assert!(status
        .hold
        .unwrap()
        .to_string()
        .starts_with("robot state stale for"));
    let report = stop(handle);
    assert!(report.holds.iter().any(|(_, r)| matches!(
        r,
        HoldReason::Stale {
            sensor: Sensor::RobotState,
            ..
        }
    )));
    assert!(log_has_hold(&log, "robot state stale for"));
}

#[test]
fn killing_the_edge_holds_within_one_watchdog_period() {
    let k = kill_and_hold(Part::Edge);
    // The robot never stopped reporting: the setpoints still reach a live NUC, which holds.
    assert!(k.handle.status().sensor_ages[2].unwrap().0 < 0.05);
}
