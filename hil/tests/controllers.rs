//! The simulation asks the paper's question: on the same episodes, the expert (privileged state)
//! clearly beats the blind controller (no audio, no privileged state), and hearing alone gets
//! close to the expert.

use avp_hil::actors::actor::ScriptedActor;
use avp_hil::eval::diagnose::{verdicts, Stats};
use avp_hil::eval::score::Verdict;
use avp_hil::sim::container::ContainerId;
use avp_hil::sim::task::{Outcome, TaskKind};

const EPISODES: usize = 6;

/// The mean headline score and the number of failures.
fn mean_metric(task: TaskKind, kind: ScriptedActor) -> (Stats, usize) {
    let vs = verdicts((task, ContainerId::I), kind, EPISODES, 11, 2);
    let m: Vec<f64> = vs.iter().map(Verdict::score).collect();
    (Stats::of(&m), vs.iter().filter(|v| v.failed()).count())
}

#[test]
fn pouring_expert_beats_blind() {
    let (expert, expert_fail) = mean_metric(TaskKind::Pour, ScriptedActor::Expert);
    let (blind, _) = mean_metric(TaskKind::Pour, ScriptedActor::Blind);
    let (audio, _) = mean_metric(TaskKind::Pour, ScriptedActor::AudioOnly);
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

/// Cabinet episodes per controller: the blind closer's misses come in about four of ten.
const CABINET_EPISODES: usize = 12;

/// Cabinet verdicts of a controller, their mean score, and how many disturbed the cabinet (slid
/// it over 1 mm or turned it over 0.1°) or failed (a door left open).
fn cabinet(kind: ScriptedActor) -> (Vec<Verdict>, Stats, usize) {
    let vs = verdicts(
        (TaskKind::Cabinet, ContainerId::I),
        kind,
        CABINET_EPISODES,
        11,
        2,
    );
    let m: Vec<f64> = vs.iter().map(Verdict::score).collect();
    let disturbed = vs
        .iter()
        .filter(|v| match v.outcome {
            Outcome::Cabinet(c) => {
                v.failed() || c.d_disp_m > 0.001 || c.theta_rot_rad.abs() > 0.1f64.to_radians()
            }
            Outcome::Pour(_) => true,
        })
        .count();
    (vs, Stats::of(&m), disturbed)
}

#[test]
fn cabinet_expert_beats_blind() {
    let (expert_vs, expert, expert_disturbed) = cabinet(ScriptedActor::Expert);
    let (_, blind, blind_disturbed) = cabinet(ScriptedActor::Blind);
    let (_, audio, audio_disturbed) = cabinet(ScriptedActor::AudioOnly);
    assert!(
        expert_vs.iter().all(|v| !v.failed()),
        "the expert left the door unlatched"
    );
    // The blind closer feels the door stall on its seal, but not whether the latch caught: to
    // latch it pushes on until the cabinet gives, or stops short and leaves the door open.
    // Hearing the click, audio-only does neither.
    assert!(
        blind_disturbed >= CABINET_EPISODES / 4,
        "blind disturbed {blind_disturbed} of {CABINET_EPISODES}"
    );
    assert!(
        expert_disturbed == 0 && audio_disturbed <= 1,
        "expert {expert_disturbed}, audio-only {audio_disturbed}"
    );
    // A slide it feels and stops within a step costs about 0.5 in S, so the margin in mean
    // score is a tenth of one rather than the 0.3 a blind push of fixed depth used to lose.
    assert!(
        blind.mean > 2.0 * expert.mean + 0.1,
        "blind {blind:?} vs expert {expert:?}"
    );
    assert!(
        audio.mean < blind.mean,
        "audio-only {audio:?} vs blind {blind:?}"
    );
}
