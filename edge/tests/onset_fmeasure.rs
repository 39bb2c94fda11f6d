//! Onset detection on impacts in room noise at 20/10/3 dB SNR: our causal detector against
//! librosa's offline `onset.onset_detect`, scored with a reimplementation of
//! `mir_eval.onset.f_measure` (±50 ms). Clips, ground truth and librosa's detections come from
//! `fixtures/onset.json` (made by `fixtures/make_fixtures.py`).

mod common;

use std::collections::BTreeMap;

use common::{fixture, fnv1a, read_wav, run_frontend};
use serde_json::Value;

/// `mir_eval.onset.f_measure`: (F, precision, recall, matches). Hits are pairs with
/// `est − window ≤ ref ≤ est + window` (its `_fast_hit_windows`), matched by a maximum
/// bipartite matching (any maximum matching has the same size as its Hopcroft–Karp one).
fn f_measure(reference: &[f64], estimated: &[f64], window: f64) -> (f64, f64, f64, usize) {
    if reference.is_empty() || estimated.is_empty() {
        return (0.0, 0.0, 0.0, 0);
    }
    let hits: Vec<Vec<usize>> = estimated
        .iter()
        .map(|&e| {
            (0..reference.len())
                .filter(|&r| reference[r] >= e - window && reference[r] <= e + window)
                .collect()
        })
        .collect();
    let matches = max_matching(&hits, reference.len());
    let precision = matches as f64 / estimated.len() as f64;
    let recall = matches as f64 / reference.len() as f64;
    let f = if precision == 0.0 && recall == 0.0 {
        0.0
    } else {
        2.0 * precision * recall / (precision + recall)
    };
    (f, precision, recall, matches)
}

/// Size of a maximum matching (Kuhn's augmenting paths) between estimates and references.
fn max_matching(hits: &[Vec<usize>], n_ref: usize) -> usize {
    fn augment(
        e: usize,
        hits: &[Vec<usize>],
        seen: &mut [bool],
        owner: &mut [Option<usize>],
    ) -> bool {
        for &r in &hits[e] {
            if !seen[r] {
                seen[r] = true;
                if owner[r].is_none_or(|o| augment(o, hits, seen, owner)) {
                    owner[r] = Some(e);
                    return true;
                }
            }
        }
        false
    }
    let mut owner = vec![None; n_ref];
    (0..hits.len())
        .filter(|&e| augment(e, hits, &mut vec![false; n_ref], &mut owner))
        .count()
}

/// The manifest's mixing rule: `clip(rint(impacts · gain + noise))` in f64.
fn mix(impacts: &[i16], noise: &[i16], gain: f64) -> Vec<i16> {
    impacts
        .iter()
        .zip(noise)
        .map(|(&i, &n)| {
            (f64::from(i) * gain + f64::from(n))
                .round_ties_even()
                .clamp(-32768.0, 32767.0) as i16
        })
        .collect()
}

fn times(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|t| t.as_f64().unwrap())
        .collect()
}

/// Our detector's onset times in seconds.
fn our_onsets(pcm: &[i16]) -> Vec<f64> {
    run_frontend(pcm)
        .iter()
        .filter_map(|f| f.onset_time_us())
        .map(|us| us as f64 * 1e-6)
        .collect()
}

#[derive(Default)]
struct Tally {
    matches: usize,
    n_ref: usize,
    n_est: usize,
}

impl Tally {
    fn add(&mut self, matches: usize, n_ref: usize, n_est: usize) {
        self.matches += matches;
        self.n_ref += n_ref;
        self.n_est += n_est;
    }

    /// Pooled F: 2M / (N_ref + N_est), as `make_fixtures.py` computes librosa's.
    fn f(&self) -> f64 {
        if self.matches == 0 {
            return 0.0;
        }
        let (p, r) = (
            self.matches as f64 / self.n_est as f64,
            self.matches as f64 / self.n_ref as f64,
        );
        2.0 * p * r / (p + r)
    }
}

#[test]
fn onset_f_measure_at_least_librosa_per_snr() {
    let manifest: Value =
        serde_json::from_str(&std::fs::read_to_string(fixture("onset.json")).unwrap()).unwrap();
    let window = manifest["window_s"].as_f64().unwrap();
    let mut failures = Vec::new();
    for set in ["tune", "heldout"] {
        let entry = &manifest["sets"][set];
        let mut ours: BTreeMap<String, Tally> = BTreeMap::new();
        let mut theirs: BTreeMap<String, Tally> = BTreeMap::new();
        for clip in entry["clips"].as_array().unwrap() {
            let impacts = read_wav(&fixture(clip["impacts"].as_str().unwrap()));
            let noise = read_wav(&fixture(clip["noise"].as_str().unwrap()));
            let reference = times(&clip["onsets_s"]);
            for (snr, by_snr) in clip["by_snr"].as_object().unwrap() {
                let pcm = mix(&impacts, &noise, by_snr["gain"].as_f64().unwrap());
                let sum = fnv1a(pcm.iter().flat_map(|s| s.to_le_bytes()));
                assert_eq!(
                    format!("{sum:016x}"),
                    by_snr["checksum"].as_str().unwrap(),
                    "mix differs from Python's"
                );

                // Our mir_eval must reproduce mir_eval's own figure for librosa's detections.
                let lib = times(&by_snr["librosa_onsets_s"]);
                let (lf, _, _, lm) = f_measure(&reference, &lib, window);
                let expected = by_snr["librosa_f"].as_f64().unwrap();
                assert!(
                    (lf - expected).abs() < 1e-12,
                    "f_measure {lf} vs mir_eval {expected}"
                );
                theirs
                    .entry(snr.clone())
                    .or_default()
                    .add(lm, reference.len(), lib.len());

                let est = our_onsets(&pcm);
                let (_, _, _, m) = f_measure(&reference, &est, window);
                ours.entry(snr.clone())
                    .or_default()
                    .add(m, reference.len(), est.len());
            }
        }
        for snr in manifest["snrs_db"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.to_string())
        {
            let (tally, lib_f) = (&ours[&snr], theirs[&snr].f());
            let committed = entry["librosa_f_pooled"][&snr].as_f64().unwrap();
            assert!(
                (lib_f - committed).abs() < 1e-12,
                "pooled librosa F {lib_f} vs committed {committed}"
            );
            println!(
                "{set:8} {snr:>2} dB SNR: ours F = {:.4} ({} hits, {} refs, {} detections), librosa F = {lib_f:.4}",
                tally.f(),
                tally.matches,
                tally.n_ref,
                tally.n_est
            );
            if tally.f() < lib_f {
                failures.push(format!(
                    "{set} {snr} dB: ours {} < librosa {lib_f}",
                    tally.f()
                ));
            }
        }
    }
    assert!(failures.is_empty(), "{failures:?}");
}

#[test]
fn f_measure_edge_cases() {
    assert_eq!(f_measure(&[], &[1.0], 0.05).0, 0.0);
    assert_eq!(f_measure(&[1.0], &[1.05], 0.05).3, 1);
    // One estimate between two references matches only one of them.
    assert_eq!(f_measure(&[1.0, 1.08], &[1.04], 0.05).3, 1);
    // Greedy would pair 1.04 with 1.0 and leave 0.97 unmatched; the maximum matching pairs both.
    assert_eq!(f_measure(&[1.0, 1.08], &[0.97, 1.04], 0.05).3, 2);
}
