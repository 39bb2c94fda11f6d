//! Observation alignment on host time with real frames: the bench's MCU on a pty, the host's
//! edge link mapping edge time to host time by its clock, and the observation history picking
//! exactly the frames heard at or before each step.

mod run_common;

use std::time::{Duration, Instant};

use avp_host::edge_link::{EdgeLink, LinkOptions, TimedFrame};
use avp_host::motion::{Pose, Seconds, CONTROL_PERIOD};
use avp_host::run::observation::heard_us;
use avp_host::run::{History, ObservationLayout, Sample, TimedCloud, TimedState};
use avp_protocol::nuc_link::{ErrorFlags, RobotMode};
use nalgebra::{UnitQuaternion, Vector3};

/// 160 frames (1.6 s) from the bench, as the link stamped them, with the clock at the end.
fn live_frames() -> (Vec<TimedFrame>, avp_host::edge_link::ClockEstimate, u64) {
    let bench = run_common::bench();
    let link = EdgeLink::open(LinkOptions::new(bench.path().to_string_lossy())).unwrap();
    let mut frames: Vec<TimedFrame> = Vec::new();
    let mut seen = 0u64;
    // However slowly a loaded machine brings the link up: a generous deadline.
    let deadline = Instant::now() + Duration::from_secs(30);
    while frames.len() < 160 || link.state().clock_estimate().is_none() {
        assert!(Instant::now() < deadline, "{} frames", frames.len());
        std::thread::sleep(Duration::from_millis(20));
        let s = link.state();
        let new = (s.stats.frames - seen).min(s.ring.len() as u64) as usize;
        seen = s.stats.frames;
        let all = s.ring.window_until(u64::MAX, s.ring.len());
        frames.extend(all[all.len() - new..].iter().map(|f| (*f).clone()));
    }
    let s = link.state();
    let clock = s.clock_estimate().expect("pongs arrived");
    let lost = s.counters.seq.lost;
    (frames, clock, lost)
}

#[test]
fn the_window_is_the_last_frames_at_or_before_each_step() {
    let (frames, clock, lost) = live_frames();
    assert!(frames.len() >= 120, "{} frames", frames.len());
    assert_eq!(lost, 0);
    // Frames are stamped by the clock mapping of their edge time (the fit moves a little as
    // pongs arrive, so allow a couple of milliseconds), i.e. at their first sample, not at
    // their arrival, which is at least a frame (32 ms) later.
    let late = &frames[frames.len() - 40..];
    for f in late {
        let mapped = clock.to_host_us(f.frame.t_edge_us);
        assert!(
            f.t_host_us.abs_diff(mapped) < 3_000,
            "frame {} at {} µs, clock says {} µs",
            f.frame.seq,
            f.t_host_us,
            mapped
        );
    }
    let layout = ObservationLayout {
        n_obs: 2,
        audio_frames: 100,
        n_mels: 64,
        n_points: 1,
        uses_audio: true,
        state_input: avp_models::window::StateInput::Measured,
        step: CONTROL_PERIOD,
    };
    let mut h = History::new(layout);
    for f in &frames {
        h.push(Sample::Audio(f.clone()));
    }
    // A frame joins the window once heard whole: its first sample's stamp plus the frame's
    // 32 ms (its arrival is later, but for the clock fit's couple of milliseconds).
    for f in late {
        let early = (f.t_host_us + avp_edge::FRAME_US).saturating_sub(heard_us(f));
        assert!(
            early < 3_000,
            "frame {} heard {early} µs early",
            f.frame.seq
        );
    }
    let t_last = Seconds::from_us(heard_us(frames.last().unwrap()));
    for k in 0..10 {
        // Step times between frames and exactly on one.
        let t = Seconds(t_last.0 - 0.0937 - 0.01 * k as f64);
        let t = if k == 0 {
            Seconds::from_us(heard_us(&frames[frames.len() - 20]))
        } else {
            t
        };
        let want: Vec<u32> = frames
            .iter()
            .filter(|f| heard_us(f) <= t.as_us())
            .map(|f| f.frame.seq)
            .collect();
        let want = &want[want.len().saturating_sub(100)..];
        let window = h.audio_window(t, t).unwrap();
        assert_eq!(window.len(), 100);
        let got: Vec<u32> = window[100 - want.len()..]
            .iter()
            .map(|f| f.frame.seq)
            .collect();
        assert_eq!(got, want, "window at {t:?}");
        assert!(
            window[..100 - want.len()]
                .iter()
                .all(|f| f.frame.seq == want[0]),
            "padding repeats the oldest"
        );
    }
    // The two steps of an observation at t are 100 ms apart, oldest first, in dB.
    let t = t_last;
    h.push(Sample::Cloud(TimedCloud {
        t: Seconds(t.0 - 0.5),
        points: vec![[0.5, 0.0, 0.1]],
    }));
    h.push(Sample::Robot(TimedState {
        t: Seconds(t.0 - 0.5),
        pose: Pose::new(Vector3::new(0.5, 0.0, 0.3), UnitQuaternion::identity(), 0.0),
        errors: ErrorFlags::NONE,
        mode: RobotMode::Tracking,
    }));
    let obs = h.observation(t).unwrap();
    let older = h.audio_window(t - CONTROL_PERIOD, t).unwrap();
    let newer = h.audio_window(t, t).unwrap();
    assert_eq!(&obs.mel_db[..64], &older[0].frame.mel_db[..]);
    assert_eq!(
        &obs.mel_db[100 * 64 - 64..100 * 64],
        &older[99].frame.mel_db[..]
    );
    assert_eq!(&obs.mel_db[200 * 64 - 64..], &newer[99].frame.mel_db[..]);
    assert_eq!(newer[99].frame.seq, frames.last().unwrap().frame.seq);
    let hops = newer[99].frame.seq - older[99].frame.seq;
    assert!(
        (9..=11).contains(&hops),
        "100 ms is about 10 hops, got {hops}"
    );
    let db = newer[99].frame.mel_db[0];
    assert_eq!(
        db,
        -96.0 + 0.5 * f32::from(newer[99].frame.mel_q[0]),
        "dequantised dB"
    );
}
