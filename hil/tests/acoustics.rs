//! The air-column resonance, as the edge front end sees it, rises monotonically with the fill
//! level (quarter-wave tube with end correction), in every container.

use avp_edge::{FrontEnd, HOP_LEN};
use avp_hil::sim::audio_features::quarter_wave_fundamental;
use avp_hil::sim::container::ContainerId;
use avp_hil::sim::pouring::steady_pour_audio;

/// The resonance heard in 1 s of steady pouring at air column `l`.
fn heard_resonance(id: ContainerId, l: f64, seed: u64) -> f64 {
    let audio = steady_pour_audio(id, l, 35e-6, 1.0, seed);
    let mut fe = FrontEnd::new();
    let mut frames = Vec::new();
    for hop in audio.chunks_exact(HOP_LEN) {
        let hop: &[i16; HOP_LEN] = hop.try_into().unwrap();
        if let Some(f) = fe.push_hop(hop) {
            frames.push(f.mel_q);
        }
    }
    // Skip the first 0.2 s (filters and envelopes settle).
    let spec = avp_hil::sim::audio_features::mean_db(&frames[20..]);
    quarter_wave_fundamental(&spec, 300.0, 5000.0, 3.0).expect("a resonance stands out")
}

#[test]
fn resonance_rises_monotonically_as_the_container_fills() {
    for id in ContainerId::ALL {
        let c = id.spec();
        let mut last = 0.0;
        let mut report = Vec::new();
        // From nearly empty to 1 cm below the rim, in 1 cm steps.
        let mut level = 0.01;
        while level <= c.height - 0.01 + 1e-9 {
            let l = c.height - level;
            let f = heard_resonance(id, l, 7);
            let want = c.resonance_hz(l);
            report.push(format!(
                "L={:.1}cm: heard {f:.0} Hz, model {want:.0} Hz",
                l * 100.0
            ));
            assert!(f > last, "cup {id}: not monotonic: {report:?}");
            // Within a mel band or so of the quarter-wave model.
            assert!(
                (f / want - 1.0).abs() < 0.12,
                "cup {id}: far from the model: {report:?}"
            );
            last = f;
            level += 0.01;
        }
    }
}
