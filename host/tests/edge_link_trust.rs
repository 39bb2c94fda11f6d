//! What the host takes on the edge's word, and what it does not: the firmware core behind a
//! real pty (the bench's MCU), the host's `EdgeLink` reading it, and messages forged into the
//! stream or faults the bench performs (a reboot, a replug under another name).
//!
//! - a frame stamped in the future is stamped at its arrival, and does not keep the audio
//!   watchdog fed once the edge goes silent;
//! - a pong that answers no ping does not move the clock map;
//! - an edge reboot restarts the clock map, and frames after it map to their true time;
//! - with discovery, a device that comes back under another name is found, past a decoy;
//! - a hello with another DSP mid-run restarts the policy's audio window.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use avp_emulators::faults::FaultSpec;
use avp_emulators::mcu::pty::Pty;
use avp_emulators::mcu::{Harness, HarnessOptions, Pace};
use avp_host::edge_link::{Discovery, EdgeLink, LinkOptions, LinkState, TimedFrame};
use avp_host::motion::{Pose, Seconds, CONTROL_PERIOD};
use avp_host::run::{Controller, ControllerConfig, History, ObservationLayout, Sample, TimedState};
use avp_host::safety::{HoldReason, SafetyConfig, Sensor, WatchdogConfig};
use avp_protocol::edge_link::{DspConfig, EdgeMsg, FeatureFrame, Hello, Pong};
use avp_protocol::host_time;
use avp_protocol::nuc_link::{ErrorFlags, RobotMode};
use nalgebra::{UnitQuaternion, Vector3};

/// Clicks over noise, one second, looped by the bench.
fn pcm() -> Vec<i16> {
    let mut seed = 1u32;
    (0..16_000)
        .map(|i| {
            seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            let noise = ((seed >> 16) as i16) / 64;
            if i % 800 < 40 {
                noise.saturating_mul(40)
            } else {
                noise
            }
        })
        .collect()
}

fn bench(faults: &str, link: Option<PathBuf>) -> Harness {
    Harness::start(HarnessOptions {
        pcm: pcm(),
        qemu: false,
        firmware: PathBuf::new(),
        icount: false,
        pace: Pace::Realtime,
        looping: true,
        faults: faults.parse::<FaultSpec>().unwrap(),
        link,
    })
    .expect("bench starts")
}

/// Link options whose ring keeps every frame of a test (the test reads it at its own pace).
fn options(port: &Path) -> LinkOptions {
    let mut o = LinkOptions::new(port.to_string_lossy());
    o.ring_frames = 10_000;
    o.max_backoff = Duration::from_millis(100);
    o
}

/// Polls `cond` on the link's state until it holds; panics after `secs` with `what`.
fn wait_state(link: &EdgeLink, secs: u64, what: &str, mut cond: impl FnMut(&LinkState) -> bool) {
    let deadline = Instant::now() + Duration::from_secs(secs);
    loop {
        {
            let s = link.state();
            if cond(&s) {
                return;
            }
            assert!(
                Instant::now() < deadline,
                "{what}: not within {secs} s; stats {:?}, counters {:?}",
                s.stats,
                s.counters
            );
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn ring(link: &EdgeLink) -> Vec<TimedFrame> {
    let s = link.state();
    s.ring
        .window_until(u64::MAX, s.ring.len())
        .into_iter()
        .cloned()
        .collect()
}

/// The real-time benches run one at a time: on a 2-core machine two starve each other.
fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

#[test]
fn a_future_stamped_frame_does_not_keep_the_audio_watchdog_fed() {
    let _one = one_at_a_time();
    let bench = bench("", None);
    let link = EdgeLink::open(options(bench.path())).unwrap();
    wait_state(&link, 10, "clock map and frames", |s| {
        s.clock_estimate().is_some_and(|c| c.samples >= 2) && s.ring.len() >= 50
    });
    // An hour ahead of the edge's clock, numbered as the newest frame (a duplicate, so the
    // numbering is not disturbed).
    let newest = link.state().ring.latest().unwrap().frame.clone();
    let forged_t_edge = newest.t_edge_us + 3_600_000_000;
    bench.forge(&EdgeMsg::Frame(FeatureFrame {
        seq: newest.seq,
        t_edge_us: forged_t_edge,
        mel: [200; 64],
        onset_strength: 0,
        onset: false,
    }));
    wait_state(&link, 5, "the forged frame", |s| s.stats.future_frames == 1);
    // The edge goes silent.
    drop(bench);
    let frames = ring(&link);
    let forged_at = frames
        .iter()
        .position(|f| f.frame.t_edge_us == forged_t_edge)
        .expect("the forged frame is in the ring");
    let forged = &frames[forged_at];
    assert_eq!(forged.t_host_us, forged.t_rx_us, "stamped at its arrival");
    assert!(
        frames.iter().all(|f| f.t_host_us <= f.t_rx_us),
        "no frame is stamped after its arrival"
    );
    assert_eq!(link.state().stats.future_frames, 1, "only the forged one");

    // The controller gets every frame up to the forged one, then nothing.
    let t0 = Seconds::from_us(frames[0].t_rx_us);
    let mut c = controller(t0);
    for f in &frames[..=forged_at] {
        c.observe(Sample::Audio(f.clone()));
    }
    let last = Seconds::from_us(forged.t_rx_us);
    c.step(last + Seconds(0.15));
    assert_eq!(c.hold_reason(), None, "fresh 150 ms after the last arrival");
    c.step(last + Seconds(0.25));
    assert!(
        matches!(
            c.hold_reason(),
            Some(HoldReason::Stale {
                sensor: Sensor::Audio,
                ..
            })
        ),
        "audio stale 250 ms after the last arrival: {:?}",
        c.hold_reason()
    );
}

/// A controller whose only watchdog is the audio one (200 ms).
fn controller(t0: Seconds) -> Controller {
    let config = ControllerConfig {
        safety: SafetyConfig {
            watchdog: WatchdogConfig {
                audio: Seconds(0.2),
                point_cloud: Seconds(f64::INFINITY),
                robot_state: Seconds(f64::INFINITY),
            },
            ..Default::default()
        },
        layout: layout(),
        inference_budget: Seconds(0.1),
        seed: 0,
        replan_every: 1,
    };
    let start = TimedState {
        t: t0,
        pose: Pose::new(Vector3::new(0.5, 0.0, 0.3), UnitQuaternion::identity(), 0.0),
        errors: ErrorFlags::NONE,
        mode: RobotMode::Tracking,
    };
    Controller::new(config, t0, &start).unwrap()
}

fn layout() -> ObservationLayout {
    ObservationLayout {
        n_obs: 2,
        audio_frames: 100,
        n_mels: 64,
        n_points: 1,
        uses_audio: true,
        state_input: avp_models::window::StateInput::Measured,
        step: CONTROL_PERIOD,
    }
}

#[test]
fn an_unmatched_pong_does_not_move_the_clock_map() {
    let _one = one_at_a_time();
    let bench = bench("", None);
    let link = EdgeLink::open(options(bench.path())).unwrap();
    wait_state(&link, 10, "a clock map", |s| {
        s.clock_estimate().is_some_and(|c| c.samples >= 2)
    });
    let before = link.state().clock_estimate().unwrap();
    // An hour off, with the shortest round trip a pong could have: were it taken, it would be
    // its second's sample and drag the fit by minutes.
    let now = host_time::now_us();
    let t_edge = before.to_edge_us(now) + 3_600_000_000;
    for (id, t_host_us) in [(u32::MAX, now), (0, now - 1)] {
        bench.forge(&EdgeMsg::Pong(Pong {
            id,
            t_host_us,
            t_edge_rx_us: t_edge,
            t_edge_tx_us: t_edge,
        }));
    }
    wait_state(&link, 5, "both forged pongs", |s| {
        s.stats.pongs_unmatched == 2
    });
    // Real pongs after them.
    let samples = link.state().clock_estimate().unwrap().samples;
    wait_state(&link, 5, "another real sample", |s| {
        s.clock_estimate().is_some_and(|c| c.samples > samples)
    });
    let after = link.state().clock_estimate().unwrap();
    let probe = host_time::now_us();
    let moved = after.to_edge_us(probe).abs_diff(before.to_edge_us(probe));
    assert!(moved < 5_000, "the map moved {moved} µs");
    assert!(
        after.residual_us < 5_000.0,
        "residual {} µs",
        after.residual_us
    );
}

#[test]
fn an_edge_reboot_mid_run_resumes_with_a_fresh_clock_map() {
    let _one = one_at_a_time();
    let bench = bench("reboot=3s", None);
    let link = EdgeLink::open(options(bench.path())).unwrap();
    wait_state(&link, 15, "a reboot seen and a new map", |s| {
        s.stats.reboots == 1 && s.clock_estimate().is_some_and(|c| c.samples >= 2)
    });
    let report = bench.report();
    assert_eq!(report.faults.reboots, 1, "one reboot performed");
    {
        let s = link.state();
        assert_eq!(s.counters.seq.restarts, 1);
        assert_eq!(s.counters.seq.lost, 0, "a reboot is not a loss");
    }
    // Frames of the new boot (clock restarted at 0) as they arrive from now on: their mapped
    // time is that of their first sample, a few tens of ms before their arrival, by a map
    // made of the new clock only. A map mixing both clocks would be off by the old epoch.
    let seen = link.state().stats.frames;
    wait_state(&link, 5, "frames after the new map", |s| {
        s.stats.frames >= seen + 30
    });
    let s = link.state();
    let fresh: Vec<&TimedFrame> = s
        .ring
        .window_until(u64::MAX, 30)
        .into_iter()
        .filter(|f| f.frame.t_edge_us < 10_000_000)
        .collect();
    assert_eq!(fresh.len(), 30, "all of the new boot's clock");
    for f in fresh {
        let lag = f.t_rx_us - f.t_host_us;
        assert!(
            (1_000..300_000).contains(&lag),
            "frame {} mapped {lag} µs before its arrival",
            f.frame.seq
        );
    }
    assert_eq!(s.stats.future_frames, 0);
    assert!(s.connected);
}

#[test]
fn a_device_that_comes_back_under_another_name_is_found() {
    let _one = one_at_a_time();
    let dir = tempfile::tempdir().unwrap();
    // A decoy that sorts before the new name and never answers: a serial device that is not
    // an avp edge.
    let decoy = Pty::open().unwrap();
    avp_emulators::mcu::pty::point_link(&dir.path().join("ttyACM-decoy"), decoy.path()).unwrap();
    let first = dir.path().join("ttyACM0");
    let bench = bench("unplug=2s:300ms,rename=true", Some(first.clone()));
    let mut o = options(&first);
    o.hello_timeout = Duration::from_millis(500);
    o.discovery = Some(Discovery::Dir {
        dir: dir.path().to_path_buf(),
        prefix: "ttyACM".into(),
    });
    let link = EdgeLink::open(o).unwrap();
    wait_state(&link, 10, "found again", |s| s.stats.rediscoveries == 1);
    let seen = link.state().stats.frames;
    wait_state(&link, 5, "frames from the new name", |s| {
        s.stats.frames >= seen + 20
    });
    let report = bench.report();
    let renamed = dir.path().join("ttyACM1");
    assert_eq!(report.faults.renames.first(), Some(&renamed));
    let s = link.state();
    assert_eq!(Path::new(&s.port), renamed);
    assert_eq!(s.stats.reconnects, 1);
    assert!(s.connected);
}

#[test]
fn a_mid_run_hello_with_another_dsp_restarts_the_audio_window() {
    let _one = one_at_a_time();
    let bench = bench("", None);
    let link = EdgeLink::open(options(bench.path())).unwrap();
    wait_state(&link, 10, "frames", |s| s.ring.len() >= 150);
    let old = link.state().hello.clone().unwrap();
    let new_dsp = DspConfig {
        mel_floor_db: old.dsp.mel_floor_db - 10.0,
        mel_step_db: old.dsp.mel_step_db * 2.0,
        ..old.dsp.clone()
    };
    bench.forge(&EdgeMsg::Hello(Hello {
        dsp: new_dsp.clone(),
        ..old.clone()
    }));
    wait_state(&link, 5, "the new DSP in use", |s| {
        s.counters.dsp_changes == 1
            && s.ring
                .window_until(u64::MAX, 150)
                .iter()
                .filter(|f| f.frame.dsp_epoch == 1)
                .count()
                >= 150
    });
    let frames = ring(&link);
    let first_new = frames.iter().position(|f| f.frame.dsp_epoch == 1).unwrap();
    assert!(first_new >= 150, "old frames before the hello");
    assert!(frames[first_new..].iter().all(|f| f.frame.dsp_epoch == 1));
    for f in &frames[first_new..] {
        let want: Vec<f32> = f.frame.mel_q.iter().map(|&q| new_dsp.mel_db(q)).collect();
        assert_eq!(f.frame.mel_db.to_vec(), want, "read the new way");
    }
    let mut h = History::new(layout());
    for f in &frames {
        h.push(Sample::Audio(f.clone()));
    }
    assert_eq!(h.audio_restarts(), 1);
    // Windows ending anywhere from just after the change to the newest frame hold new
    // frames only; the first new frame pads those that reach back past it.
    let t_new = frames[first_new].t_host_us;
    let t_last = frames.last().unwrap().t_host_us;
    let last = Seconds::from_us(t_last);
    for s in [t_new, t_new + 50_000, t_new + 500_000, t_last] {
        let w = h.audio_window(Seconds::from_us(s), last).unwrap();
        assert!(w.iter().all(|f| f.frame.dsp_epoch == 1), "window at {s}");
    }
    let obs_t = Seconds::from_us(t_new + 20_000);
    let w = h.audio_window(obs_t - CONTROL_PERIOD, last).unwrap();
    assert!(
        w.iter().all(|f| f.frame.seq == frames[first_new].frame.seq),
        "a step before the change takes the first new frame throughout"
    );
}
