//! The simulation asks the paper's question: on the same episodes, the expert (privileged state)
//! clearly beats the blind controller (no audio, no privileged state), and hearing alone gets
//! close to the expert.

use avp_hil::container::ContainerId;
use avp_hil::controller::ControllerKind;
use avp_hil::diagnose::{verdicts, Stats};
use avp_hil::score::Verdict;
use avp_hil::task::TaskKind;

const EPISODES: usize = 6;

/// The mean headline score and the number of failures.
fn mean_metric(task: TaskKind, kind: ControllerKind) -> (Stats, usize) {
    let vs = verdicts((task, ContainerId::I), kind, EPISODES, 11, 2);
    let m: Vec<f64> = vs.iter().map(Verdict::score).collect();
    (Stats::of(&m), vs.iter().filter(|v| v.failed()).count())
}

#[test]
fn pouring_expert_beats_blind() {
    let (expert, expert_fail) = mean_metric(TaskKind::Pour, ControllerKind::Expert);
    let (blind, _) = mean_metric(TaskKind::Pour, ControllerKind::Blind);
    let (audio, _) = mean_metric(TaskKind::Pour, ControllerKind::AudioOnly);
    assert_eq!(expert_fail, 0, "the expert spilled");
    assert!(expert.mean < 1.5, "expert air column {expert:?} cm");
    assert!(
        blind.mean > expert.mean + 0.8,
        "blind {blind:?} vs expert {expert:?}"
    );
    assert!(
        audio.mean < blind.mean,
        "audio-only {audio:?} vs blind {blind:?}"
    );
}

#[test]
fn cabinet_expert_beats_blind() {
    let (expert, expert_fail) = mean_metric(TaskKind::Cabinet, ControllerKind::Expert);
    let (blind, _) = mean_metric(TaskKind::Cabinet, ControllerKind::Blind);
    let (audio, _) = mean_metric(TaskKind::Cabinet, ControllerKind::AudioOnly);
    assert_eq!(expert_fail, 0, "the expert left the door unlatched");
    assert!(
        blind.mean > 2.0 * expert.mean + 0.3,
        "blind {blind:?} vs expert {expert:?}"
    );
    assert!(
        audio.mean < blind.mean,
        "audio-only {audio:?} vs blind {blind:?}"
    );
}
