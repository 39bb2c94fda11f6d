//! The edge link end to end on the bench: the firmware (in process, and the real ELF under
//! QEMU) behind a pty, the host's `EdgeLink` reading it, checked against `avp features` for
//! the same audio.

use avp_edge::firmware::{stream_recording, BoardInfo};
use avp_emulators::faults::FaultSpec;
use avp_emulators::mcu::{Harness, HarnessOptions, Pace};
use avp_host::commands::features::frames_from_wire;
use avp_host::edge_link::{EdgeLink, FrameRecord, LinkOptions, LinkState};
use avp_protocol::edge_link::CostUnit;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

fn demo_pcm() -> Vec<i16> {
    let wav = Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/demo_impacts.wav");
    avp_host::audio_file::load_pcm16k(&wav).expect("bundled demo WAV")
}

/// What `avp features` yields for `pcm`, by sequence number.
fn ground_truth(pcm: &[i16]) -> BTreeMap<u32, FrameRecord> {
    let mut wire = Vec::new();
    let info = BoardInfo {
        board: "truth",
        cost_unit: CostUnit::Cycles,
    };
    stream_recording(info, pcm, |f| wire.extend_from_slice(f));
    frames_from_wire(&wire)
        .unwrap()
        .into_iter()
        .map(|f| (f.seq, f))
        .collect()
}

/// Same features (timestamps aside: every edge has its own clock).
fn same_content(a: &FrameRecord, b: &FrameRecord) -> bool {
    a.seq == b.seq
        && a.mel_q == b.mel_q
        && a.onset_strength == b.onset_strength
        && a.onset_us.is_some() == b.onset_us.is_some()
}

fn options(
    pcm: Vec<i16>,
    qemu: bool,
    faults: FaultSpec,
    link: Option<PathBuf>,
    looping: bool,
) -> HarnessOptions {
    HarnessOptions {
        pcm,
        qemu,
        firmware: avp_emulators::mcu::qemu::default_firmware(),
        icount: false,
        pace: Pace::Realtime,
        looping,
        faults,
        link,
    }
}

/// Collects every frame the link delivers until `done` holds for the link's state and the
/// frames so far (by sequence number), or `limit` has passed (the asserts after it say what
/// is missing).
fn collect(
    link: &EdgeLink,
    limit: Duration,
    mut done: impl FnMut(&LinkState, &BTreeMap<u32, FrameRecord>) -> bool,
) -> Vec<FrameRecord> {
    let deadline = Instant::now() + limit;
    let mut frames: BTreeMap<u32, FrameRecord> = BTreeMap::new();
    let mut seen = 0u64;
    loop {
        {
            let state = link.state();
            // Only the frames that came since the last look: copying the whole ring under the
            // link's lock would slow the link itself.
            let new = (state.stats.frames - seen) as usize;
            seen = state.stats.frames;
            for f in state.ring.window_until(u64::MAX, new) {
                frames.entry(f.frame.seq).or_insert_with(|| f.frame.clone());
            }
            if done(&state, &frames) || Instant::now() > deadline {
                return frames.into_values().collect();
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Whether the bench has finished and every frame it sent undamaged has arrived, except as
/// many as the edge reports dropping: the state the fault tests' books are checked in.
fn all_delivered(
    bench: &Harness,
    truth: &BTreeMap<u32, FrameRecord>,
    state: &LinkState,
    frames: &BTreeMap<u32, FrameRecord>,
) -> bool {
    if !bench.is_done() {
        return false;
    }
    let lost = bench.report().faults.frames_lost;
    let missing = truth
        .keys()
        .filter(|s| !lost.contains(s) && !frames.contains_key(s))
        .count();
    missing as u64 <= edge_dropped(state)
}

/// Link options whose ring keeps every frame of a test stream, so a reader that polls less
/// often than bursts arrive (after an unplug the edge flushes its queue) misses none.
fn lossless(port: &str) -> LinkOptions {
    let mut opts = LinkOptions::new(port);
    opts.ring_frames = 100_000;
    opts.max_backoff = Duration::from_millis(100);
    opts
}

/// The clock fit's residual must stay well under a control period. Each ping/pong round trip
/// includes the scheduler's delays, so on a loaded machine (a build beside the suite) one fit
/// read 1.34 ms; the bound here is generous, and the figure on a quiet link is the
/// `residual … ms` that `avp listen` prints against `avp-hil mcu` or a board.
const CLOCK_RESIDUAL_BOUND_US: f64 = 5_000.0;

#[test]
fn in_process_mcu_on_a_pty_matches_avp_features_with_no_loss() {
    let _one = one_at_a_time();
    let pcm = demo_pcm();
    let truth = ground_truth(&pcm);
    let bench = Harness::start(options(pcm, false, FaultSpec::default(), None, false)).unwrap();
    let link = EdgeLink::open(lossless(bench.path().to_str().unwrap())).unwrap();
    let got = collect(&link, Duration::from_secs(60), |_, got| {
        truth.keys().all(|k| got.contains_key(k))
    });
    let state = link.state();
    let missing: Vec<&u32> = truth
        .keys()
        .filter(|k| !got.iter().any(|f| f.seq == **k))
        .collect();
    assert!(
        missing.is_empty(),
        "every frame arrives; missing {missing:?}"
    );
    assert!(got.iter().all(|f| same_content(f, &truth[&f.seq])));
    assert_eq!(state.counters.seq.lost, 0);
    assert_eq!(state.counters.decode.errors(), 0);
    let clock = state.clock_estimate().expect("pongs arrived");
    assert!(
        clock.residual_us < CLOCK_RESIDUAL_BOUND_US,
        "clock residual {} µs",
        clock.residual_us
    );
}

#[test]
fn qemu_firmware_on_a_pty_matches_avp_features_with_no_loss_at_real_time() {
    let _one = one_at_a_time();
    let pcm = demo_pcm();
    let truth = ground_truth(&pcm);
    let bench = Harness::start(options(pcm, true, FaultSpec::default(), None, false)).expect(
        "QEMU and the firmware are installed by `cargo xtask setup` and `cargo xtask firmware`",
    );
    let link = EdgeLink::open(lossless(bench.path().to_str().unwrap())).unwrap();
    let got = collect(&link, Duration::from_secs(60), |_, got| {
        truth.keys().all(|k| got.contains_key(k))
    });
    let state = link.state();
    assert_eq!(
        state.hello.as_ref().map(|h| h.board.as_str()),
        Some("mps2-an386")
    );
    assert_eq!(got.len(), truth.len(), "every frame arrives");
    let differing: Vec<u32> = got
        .iter()
        .filter(|f| !same_content(f, &truth[&f.seq]))
        .map(|f| f.seq)
        .collect();
    assert!(
        differing.is_empty(),
        "firmware frames differ from avp features at {differing:?}"
    );
    assert_eq!(
        (state.counters.seq.lost, state.counters.decode.errors()),
        (0, 0)
    );
    let clock = state.clock_estimate().expect("pongs arrived");
    assert!(
        clock.residual_us < CLOCK_RESIDUAL_BOUND_US,
        "clock residual {} µs",
        clock.residual_us
    );
}

/// The scenario: a 60 s stream under bit errors (1e-4), garbage bursts and five
/// unplug/replug cycles. Set AVP_FAULT_SECONDS to shorten it while developing.
#[test]
fn faults_never_let_a_corrupt_frame_through_and_loss_is_counted_exactly() {
    let _one = one_at_a_time();
    let seconds: usize = std::env::var("AVP_FAULT_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(60);
    let demo = demo_pcm();
    let pcm: Vec<i16> = demo
        .iter()
        .copied()
        .cycle()
        .take(seconds * 16_000)
        .collect();
    let truth = ground_truth(&pcm);
    let period = seconds as f64 / 5.5; // five unplugs within the stream
    let spec: FaultSpec = format!("ber=1e-4,garbage=2s:64,unplug={period:.3}s:300ms,seed=11")
        .parse()
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let link_path = dir.path().join("edge");
    let bench = Harness::start(options(pcm, false, spec, Some(link_path.clone()), false)).unwrap();
    let link = EdgeLink::open(lossless(link_path.to_str().unwrap())).unwrap();
    let limit = Duration::from_secs(seconds as u64 * 2 + 60);
    let got = collect(&link, limit, |state, got| {
        all_delivered(&bench, &truth, state, got)
    });
    let report = bench.stop().unwrap();
    let state = link.state();

    let corrupt: Vec<u32> = got
        .iter()
        .filter(|f| !same_content(f, &truth[&f.seq]))
        .map(|f| f.seq)
        .collect();
    assert!(corrupt.is_empty(), "corrupted frames accepted: {corrupt:?}");
    let lost = &report.faults.frames_lost;
    assert_eq!(report.faults.unplugs, 5);
    assert!(report.faults.bits_flipped > 0 && report.faults.garbage_bytes > 0);
    assert!(!lost.is_empty());
    let received: std::collections::BTreeSet<u32> = got.iter().map(|f| f.seq).collect();
    let expected: std::collections::BTreeSet<u32> = truth
        .keys()
        .filter(|s| !lost.contains(s))
        .copied()
        .collect();
    let edge_dropped = edge_dropped(&state);
    assert_arrivals(&received, &expected, edge_dropped, "ber+garbage+unplug");
    assert_eq!(
        state.counters.seq.lost,
        visible_losses(lost, &received) + edge_dropped,
        "the host's loss counter equals what was injected plus what the edge reported dropping"
    );
    assert_eq!(state.stats.reconnects, 5);
    println!(
        "replugs {:?}, reconnects {:?}",
        report.faults.replug_times_us, state.stats.reconnect_times_us
    );
    for (replug, reconnect) in report
        .faults
        .replug_times_us
        .iter()
        .zip(&state.stats.reconnect_times_us)
    {
        assert!(
            reconnect >= replug && reconnect - replug < 1_000_000,
            "resumed {} µs after the replug",
            reconnect - replug
        );
    }
}

/// Runs `seconds` of the demo through `spec` on the in-process MCU and checks the link's
/// books against the bench's: nothing corrupt accepted, every undamaged frame delivered,
/// loss counted exactly. Returns the final link state's clock estimate.
/// The real-time tests run one at a time: each paces an emulated MCU (or QEMU) against the
/// wall clock, and on a 2-core machine two of them starve each other's link threads.
fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// Frames the edge says it dropped itself (its transmit queue overflows while the host is
/// away for long: an unplug, a stall), from its last heartbeat.
/// The injected losses the host can know of: a gap shows only when a later frame arrives, so
/// frames lost after the last one received cannot be counted yet.
fn visible_losses(lost: &BTreeSet<u32>, received: &BTreeSet<u32>) -> u64 {
    let newest = received.last().copied().unwrap_or(0);
    lost.iter().filter(|&&s| s < newest).count() as u64
}

fn edge_dropped(state: &avp_host::edge_link::LinkState) -> u64 {
    u64::from(state.heartbeat.as_ref().map_or(0, |h| h.frames_dropped))
}

/// Every undamaged frame arrives except those the edge reported dropping: nothing else is lost
/// and nothing arrives that should not.
fn assert_arrivals(
    received: &std::collections::BTreeSet<u32>,
    expected: &std::collections::BTreeSet<u32>,
    edge_dropped: u64,
    what: &str,
) {
    let extra: Vec<&u32> = received.difference(expected).collect();
    assert!(
        extra.is_empty(),
        "{what}: frames that were damaged arrived: {extra:?}"
    );
    let missing: Vec<&u32> = expected.difference(received).collect();
    assert_eq!(
        missing.len() as u64,
        edge_dropped,
        "{what}: undamaged frames missing beyond what the edge dropped: {missing:?}"
    );
}

fn run_faults(spec: &str, seconds: usize) -> Option<avp_host::edge_link::ClockEstimate> {
    let pcm: Vec<i16> = demo_pcm()
        .into_iter()
        .cycle()
        .take(seconds * 16_000)
        .collect();
    let truth = ground_truth(&pcm);
    let dir = tempfile::tempdir().unwrap();
    let link_path = dir.path().join("edge");
    let bench = Harness::start(options(
        pcm,
        false,
        spec.parse().unwrap(),
        Some(link_path.clone()),
        false,
    ))
    .unwrap();
    let link = EdgeLink::open(lossless(link_path.to_str().unwrap())).unwrap();
    let limit = Duration::from_secs(seconds as u64 * 2 + 60);
    let got = collect(&link, limit, |state, got| {
        all_delivered(&bench, &truth, state, got)
    });
    let report = bench.stop().unwrap();
    let state = link.state();
    assert!(
        got.iter().all(|f| same_content(f, &truth[&f.seq])),
        "{spec}: a corrupt frame was accepted"
    );
    let lost = &report.faults.frames_lost;
    let received: std::collections::BTreeSet<u32> = got.iter().map(|f| f.seq).collect();
    let expected: std::collections::BTreeSet<u32> = truth
        .keys()
        .filter(|s| !lost.contains(s))
        .copied()
        .collect();
    let edge_dropped = edge_dropped(&state);
    assert_arrivals(&received, &expected, edge_dropped, spec);
    assert_eq!(
        state.counters.seq.lost,
        visible_losses(lost, &received) + edge_dropped,
        "{spec}: loss counted exactly"
    );
    state.clock_estimate()
}

#[test]
fn each_fault_on_its_own_is_survived_and_accounted_for() {
    let _one = one_at_a_time();
    for spec in [
        "drop=2e-3,seed=3",
        "truncate=0.05,seed=4",
        "stall=3s:400ms",
        "garbage=500ms:200,seed=5",
    ] {
        run_faults(spec, 5);
    }
}

#[test]
fn edge_clock_drift_is_measured() {
    let _one = one_at_a_time();
    let clock = run_faults("drift=300", 10).expect("pongs arrived");
    // Generous: each 1 s bucket's offset is good to half its shortest round trip, and a loaded
    // machine's round trips of a few ms over a 10 s fit move the slope by ~100 ppm (361.8 read
    // beside a build). The bound still tells 300 ppm from none.
    assert!(
        (clock.drift_ppm - 300.0).abs() < 150.0,
        "drift estimate {} ppm for 300 injected",
        clock.drift_ppm
    );
    assert!(
        clock.residual_us < CLOCK_RESIDUAL_BOUND_US,
        "residual {} µs",
        clock.residual_us
    );
}
