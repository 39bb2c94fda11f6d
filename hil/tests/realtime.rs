//! The realtime bench (`avp-hil eval --realtime`): `avp run` as a child process with the
//! emulated MCU on a pty hearing the simulated world live, the emulated NUC moving the
//! simulated arm over UDP and the world's clouds on the TCP stream, with a tiny random policy.
//! A pouring episode runs to its end within every limit, and its trace (what its picture draws)
//! has the frames the host received on the episode's clock and the world at 10 Hz; killing the
//! MCU or the NUC mid-episode makes the robot hold within one watchdog period and the run log
//! (and the trace) says why.
//!
//! The tests run one at a time (each is a real-time episode with its own `avp run` process on a
//! small machine). They need the `avp` binary: built once with cargo if it is missing. Their
//! timing bounds are generous, for a loaded machine: the promised figures (1 kHz setpoints,
//! a click heard within 100 ms and acted on within 300 ms, a hold within one watchdog period
//! + 25 ms) are measured, and checked, by `avp-hil bench realtime`.

use std::path::PathBuf;
use std::sync::{Mutex, OnceLock};
use std::time::Instant;

use avp_hil::loops::realtime::{self, Kill, RealtimeEpisode, RealtimeOptions};
use avp_hil::sim::container::ContainerId;
use avp_hil::sim::task::TaskKind;
use avp_hil::sim::world::{EpisodeSpec, World};
use avp_host::run::log::Record;
use avp_host::safety::WatchdogConfig;

/// How late after one watchdog period a hold may come here: generous, for a loaded machine
/// (the promise, 25 ms, is `avp-hil bench realtime`'s).
const HOLD_SLACK_S: f64 = 0.5;

/// One real-time episode at a time.
static SERIAL: Mutex<()> = Mutex::new(());

/// The `avp` binary next to this test's target folder, built with cargo if missing.
fn avp_bin() -> PathBuf {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| {
        if let Ok(p) = realtime::find_avp() {
            return p;
        }
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let exe = std::env::current_exe().unwrap();
        let mut cmd = std::process::Command::new(cargo);
        cmd.args(["build", "-p", "avp-host", "--bin", "avp"]);
        if exe.components().any(|c| c.as_os_str() == "release") {
            cmd.arg("--release");
        }
        let status = cmd.status().expect("cargo runs");
        assert!(status.success(), "cargo build -p avp-host --bin avp failed");
        realtime::find_avp().expect("avp built")
    })
    .clone()
}

fn pour() -> EpisodeSpec {
    EpisodeSpec {
        task: TaskKind::Pour,
        container: ContainerId::Ii,
        seed: 5,
    }
}

/// Runs one realtime pouring episode with a tiny random policy around its start pose.
fn episode(max_s: f64, kill: Option<Kill>, qemu: bool) -> (RealtimeEpisode, tempfile::TempDir) {
    episode_of(pour(), max_s, kill, qemu)
}

/// [`episode`] of `spec`.
fn episode_of(
    spec: EpisodeSpec,
    max_s: f64,
    kill: Option<Kill>,
    qemu: bool,
) -> (RealtimeEpisode, tempfile::TempDir) {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    avp_models::set_num_threads(1);
    let dir = tempfile::tempdir().unwrap();
    let start = World::new(spec, 32).robot_pose();
    let policy = realtime::random_policy(dir.path(), &start, 3).unwrap();
    let opts = RealtimeOptions {
        avp_bin: Some(avp_bin()),
        watchdog_kill: kill,
        max_s: Some(max_s),
        qemu,
        // A click mid-episode: the onset-to-setpoint latency of every run is measured.
        click_at_s: Some(max_s * 0.4),
        trace: true,
        ..RealtimeOptions::new(dir.path().join("run"))
    };
    let t = Instant::now();
    let ep = realtime::run_episode(spec, &policy, &opts).unwrap();
    let latency = ep.latency_ms.iter().sum::<f64>() / ep.latency_ms.len().max(1) as f64;
    println!(
        "{:.1} s episode in {:.1} s wall: {} setpoints ({:.0} Hz, jitter p50/p99 {:?} ms), {} violations, clouds {:.1} Hz, \
         {} chunks (mean latency {latency:.1} ms), click {:?}, exit {}, hold {:?}, at rest after {:?} s, world lag {:.3} s; avp: {}",
        ep.duration_s,
        t.elapsed().as_secs_f64(),
        ep.setpoints,
        ep.setpoint_rate_hz,
        ep.jitter_ms,
        ep.limit_violations,
        ep.cloud_rate_hz,
        ep.latency_ms.len(),
        ep.click_latency_ms,
        ep.exit_code,
        ep.hold,
        ep.still_s,
        ep.world_lag_s,
        ep.summary
    );
    (ep, dir)
}

/// Whether the episode's run log has a hold whose reason starts with `reason`.
fn log_has_hold(ep: &RealtimeEpisode, reason: &str) -> bool {
    avp_host::run::log::read(&ep.run_log)
        .unwrap()
        .records
        .iter()
        .any(|r| matches!(r, Record::Hold { reason: why, .. } if why.starts_with(reason)))
}

#[test]
fn a_pouring_episode_runs_through_avp_run_within_the_limits() {
    let (ep, _dir) = episode(6.0, None, false);
    assert_eq!(ep.exit_code, 0, "avp run: {}", ep.summary);
    assert!(ep.summary.contains("stopped by Ctrl-C"), "{}", ep.summary);
    assert!(ep.duration_s >= 5.9, "{}", ep.duration_s);
    assert!(ep.setpoint_rate_hz > 500.0, "{} Hz", ep.setpoint_rate_hz);
    assert!(ep.cloud_rate_hz > 20.0, "{} Hz", ep.cloud_rate_hz);
    assert!(ep.latency_ms.len() >= 10, "{} chunks", ep.latency_ms.len());
    assert_eq!(ep.limit_violations, 0);
    assert!(ep.verdict.score().is_finite());
    assert!(ep.hold.is_none() && ep.still_s.is_none());
    // The click reaches the host, then the robot (generous bounds: a loaded machine has read
    // 635 ms to the host; the promise, ~30 ms, is `avp-hil bench realtime`'s).
    let click = ep.click_latency_ms.expect("the click was heard");
    assert!(
        click.to_host_ms > 0.0 && click.to_host_ms < 2_000.0,
        "{click:?}"
    );
    assert!(
        click.to_setpoint_ms > click.to_host_ms && click.to_setpoint_ms < 3_000.0,
        "{click:?}"
    );
    assert!(ep.jitter_ms.0 < 5.0, "{:?}", ep.jitter_ms);
    let trace = ep.trace.as_ref().expect("asked for");
    assert_steps_at_10_hz(trace, ep.duration_s);
    // The frames span the episode, from the audio history of its first observation on.
    let (t0, t_last) = frame_span(trace);
    assert!((-1.05..=0.0).contains(&t0), "first frame at {t0} s");
    assert!(t_last >= ep.duration_s - 0.5, "last frame at {t_last} s");
    // On a quiet machine nothing holds and no chunk is refused. On a loaded one (a build beside
    // the suite) the host can fall behind its own clock: then a sensor reads stale or a chunk
    // arrives after its actions' time, and holding or refusing is the safety layer doing its job. Anything else is
    // a failure.
    for (t, why) in &trace.holds {
        assert!(why.contains(" stale for "), "hold at {t} s: {why}");
    }
    for (t, why) in &trace.refused {
        // "all N executed actions are stale", "holding: … stale for …", or a chunk answered
        // after the episode's Ctrl-C ("holding: stop requested by Ctrl-C").
        assert!(
            why.contains("stale") || why.contains("stop requested"),
            "chunk at {t} s refused: {why}"
        );
    }
    // The click is where it was played on the episode's clock: the loudest frame.
    let loudest = (0..trace.frames.len())
        .max_by_key(|&i| trace.frames[i].iter().map(|&c| u32::from(c)).sum::<u32>())
        .unwrap();
    let at = trace.frames_t0_s + loudest as f64 * 0.01;
    assert!((at - 6.0 * 0.4).abs() < 0.15, "click heard at {at} s");
}

#[test]
fn a_cabinet_episode_starting_on_the_camera_crop_edge_runs() {
    // The demo's episode 9: its handle starts at x = 0.46999 m, on the camera crop's edge
    // (0.47), and its first measurement lies 0.07 mm beyond it. When the realtime loop used the
    // bare crop as the safety box, `avp run` refused to start here.
    let spec = EpisodeSpec {
        task: TaskKind::Cabinet,
        container: ContainerId::I,
        seed: avp_hil::loops::parallel::episode_seed(100, 9),
    };
    let (ep, _dir) = episode_of(spec, 2.0, None, false);
    assert_eq!(ep.exit_code, 0, "avp run: {}", ep.summary);
    assert_eq!(ep.limit_violations, 0);
}

/// The world was sampled every 100 ms of episode time from its start to its end.
fn assert_steps_at_10_hz(trace: &avp_hil::eval::episode_trace::EpisodeTrace, duration_s: f64) {
    let t: Vec<f64> = trace.steps.iter().map(|s| s.t_s).collect();
    assert_eq!(t[0], 0.0);
    assert!(
        t.windows(2)
            .all(|w| w[1] - w[0] > 0.05 && w[1] - w[0] < 0.2),
        "{t:?}"
    );
    let mean = (t[t.len() - 1] - t[0]) / (t.len() - 1) as f64;
    assert!((mean - 0.1).abs() < 0.005, "mean step {mean} s");
    assert!(t[t.len() - 1] > duration_s - 0.25, "{t:?}");
}

/// Times of the trace's first and last frame (s).
fn frame_span(trace: &avp_hil::eval::episode_trace::EpisodeTrace) -> (f64, f64) {
    let n = trace.frames.len();
    assert!(n > 0, "no frames");
    assert!(trace.frames.iter().all(|f| f.len() == avp_edge::N_MELS));
    (trace.frames_t0_s, trace.frames_t0_s + (n - 1) as f64 * 0.01)
}

#[test]
fn killing_the_mcu_holds_within_one_watchdog_period() {
    let (ep, _dir) = episode(5.0, Some(Kill::Mcu { at_s: 3.0 }), false);
    let (after, reason) = ep
        .hold
        .clone()
        .unwrap_or_else(|| panic!("no hold after the kill: {}", ep.summary));
    let period = WatchdogConfig::default().audio.0;
    assert!(
        after <= period + HOLD_SLACK_S,
        "held {:.1} ms after the kill",
        after * 1e3
    );
    assert!(reason.starts_with("audio stale for"), "{reason}");
    assert!(log_has_hold(&ep, "audio stale for"));
    // The NUC is alive: it sees the arm brake to rest and stay there.
    let still = ep.still_s.expect("setpoints at rest after the kill");
    assert!(
        still > after && still < after + 1.0,
        "at rest {still} s after the kill"
    );
    assert!(ep.summary.contains("audio stale"), "{}", ep.summary);
    assert_eq!(ep.exit_code, 0);
    assert_eq!(ep.limit_violations, 0);
    // The trace: frames stop at the kill, and the hold is on the episode's clock.
    let trace = ep.trace.as_ref().expect("asked for");
    let (_, t_last) = frame_span(trace);
    // Generous: on a loaded machine the kill comes late and frames already in the pipe arrive
    // after it (3.116 s read beside a build, 3.345 s beside a release build and the demo).
    // Frames that did not stop would run to the episode's end, 5 s.
    assert!((2.8..3.8).contains(&t_last), "last frame at {t_last} s");
    // The kill's hold (a loaded machine may have held, and resumed, before it).
    let (held_at, why) = trace
        .holds
        .iter()
        .find(|(t, _)| *t >= 3.0 - 0.05)
        .unwrap_or_else(|| panic!("no hold after the kill in the trace: {:?}", trace.holds));
    // Within one watchdog period of the kill on the episode's clock (the summary's `after` may
    // name a hold for lagging audio that was still on when the kill came).
    assert!(
        held_at - 3.0 <= period + HOLD_SLACK_S,
        "held at {held_at} s"
    );
    assert!(why.starts_with("audio stale for"), "{why}");
}

#[test]
fn killing_the_nuc_holds_within_one_watchdog_period() {
    let (ep, _dir) = episode(5.0, Some(Kill::Nuc { at_s: 3.0 }), false);
    let (after, reason) = ep
        .hold
        .clone()
        .unwrap_or_else(|| panic!("no hold after the kill: {}", ep.summary));
    let period = WatchdogConfig::default().robot_state.0;
    assert!(
        after <= period + HOLD_SLACK_S,
        "held {:.1} ms after the kill",
        after * 1e3
    );
    assert!(reason.starts_with("robot state stale for"), "{reason}");
    // The log, not the summary: the summary names only the first hold, and a loaded machine
    // may have held (and resumed) for stale audio before the kill.
    assert!(log_has_hold(&ep, "robot state stale for"));
    assert_eq!(ep.exit_code, 0);
    assert_eq!(ep.limit_violations, 0);
}

/// The same with the real firmware under QEMU hearing the world live (skipped without QEMU or
/// the firmware ELF, unless tools are required: `cargo xtask test` builds and installs both).
#[test]
fn the_real_firmware_under_qemu_hears_the_world_live() {
    let firmware = avp_emulators::mcu::qemu::default_firmware();
    let test = "the_real_firmware_under_qemu_hears_the_world_live";
    if avp_testkit::qemu_with_firmware(test, &firmware).is_none() {
        return;
    }
    let (ep, _dir) = episode(5.0, Some(Kill::Mcu { at_s: 3.0 }), true);
    // Chunks keep coming with the firmware in the loop (a machine loaded 2.5 times over gave 9
    // in 5 s; the bound is generous).
    assert!(ep.latency_ms.len() >= 5, "{} chunks", ep.latency_ms.len());
    let (after, reason) = ep
        .hold
        .clone()
        .unwrap_or_else(|| panic!("no hold after the kill: {}", ep.summary));
    assert!(reason.starts_with("audio stale for"), "{reason}");
    assert!(after <= WatchdogConfig::default().audio.0 + HOLD_SLACK_S);
    assert_eq!(ep.exit_code, 0);
    assert_eq!(ep.limit_violations, 0);
}
