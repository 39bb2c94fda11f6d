//! The recipe's demonstrations (`collect --noise 1`) contain recoveries: states the expert's
//! own path never visits — the arm tilted away from where the expert last asked it to be —
//! each labelled with the expert's correction rather than with where the arm went. Clean
//! demonstrations contain (almost) none.

use avp_dataset::ReplayBuffer;
use avp_hil::actors::actor::ScriptedActor;
use avp_hil::data::collect::{self, CollectArgs};
use avp_hil::sim::container::ContainerId;
use avp_hil::sim::pose::Pose;
use avp_hil::sim::pouring::tilt_of;
use avp_hil::sim::task::TaskKind;

/// The arm is off the expert's path when its tilt is this far (rad) from the expert's previous
/// target: 3°, beyond what tracking lags behind a steady target.
const OFF_PATH_RAD: f64 = 3.0 * std::f64::consts::PI / 180.0;
/// The expert's target is steady when it moved less than this (rad) in a step (the stop's jump
/// and the fast pre-tilt are not recoveries).
const STEADY_RAD: f64 = 1.0 * std::f64::consts::PI / 180.0;

/// (off-path steps, of which labelled back towards the expert's path).
fn recoveries(noise: f64) -> (usize, usize) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("pour.zarr");
    collect::run(&CollectArgs {
        task: TaskKind::Pour,
        container: ContainerId::I,
        episodes: 4,
        seed: 31,
        out: out.clone(),
        overwrite: false,
        resume: false,
        controller: ScriptedActor::Expert,
        points: 64,
        threads: Some(2),
        dagger: None,
        noise,
    })
    .unwrap();
    let buf = ReplayBuffer::open(&out).unwrap();
    let tilt = |row: &[f32]| {
        let v: [f32; 10] = row.try_into().unwrap();
        tilt_of(&Pose::from_vec10(&v).orientation)
    };
    let (mut off, mut corrected) = (0, 0);
    for e in 0..buf.n_episodes() {
        let ep = buf.read_episode(e).unwrap();
        let states: Vec<f64> = ep.state.chunks_exact(10).map(tilt).collect();
        let labels: Vec<f64> = ep.action.chunks_exact(10).map(tilt).collect();
        for t in 1..states.len() {
            let steady = (labels[t] - labels[t - 1]).abs() < STEADY_RAD;
            if steady && (states[t] - labels[t - 1]).abs() > OFF_PATH_RAD {
                off += 1;
                // The label stays with the expert's path, not with where the arm is.
                corrected +=
                    usize::from((labels[t] - labels[t - 1]).abs() < (labels[t] - states[t]).abs());
            }
        }
    }
    (off, corrected)
}

#[test]
fn noisy_demonstrations_show_the_expert_correcting_and_clean_ones_do_not() {
    let (off, corrected) = recoveries(1.0);
    assert!(off >= 10, "only {off} off-path steps in 4 noisy episodes");
    assert_eq!(
        corrected, off,
        "every off-path step is labelled with the correction"
    );
    let (clean_off, _) = recoveries(0.0);
    println!("off-path steps in 4 episodes: noisy {off} (all corrected), clean {clean_off}");
    assert!(
        clean_off * 5 <= off,
        "clean demonstrations leave the path too: {clean_off} vs {off} steps"
    );
}
