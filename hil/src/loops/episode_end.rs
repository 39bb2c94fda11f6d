//! When a learned policy's episode is over. A policy never says it is done, so the bench
//! decides from the commanded end-effector pose at the 10 Hz control rate, in every loop
//! ([`DoneRule`]). The pose is still while it stays within [`STILL_M`] of the mean position
//! since it came to rest, and within [`STILL_RAD`] of the rotation it came to rest in: a ball,
//! not a per-step bound, since a diffusion policy's resting targets jitter by several
//! millimetres from one chunk to the next. For pouring, once the source cup has been tilted past [`POURED_TILT`] and
//! is upright again (below [`UPRIGHT_TILT`]) and still for [`STILL_STEPS`] steps; for the
//! cabinet, after it has moved and then stayed still with the gripper open for
//! [`CABINET_STILL_STEPS`] steps.
//! Otherwise the episode's time limit ([`crate::loops::episode::max_duration_s`]) ends it.

use nalgebra::Vector3;

use crate::sim::pose::Pose;
use crate::sim::pouring::tilt_of;
use crate::sim::task::TaskKind;

/// A pour has happened once the commanded tilt exceeded this (rad); the onset tilt of the
/// fullest source cup is about 42°.
pub const POURED_TILT: f64 = 25.0 * std::f64::consts::PI / 180.0;
/// The commanded source cup counts as upright below this tilt (rad).
pub const UPRIGHT_TILT: f64 = 5.0 * std::f64::consts::PI / 180.0;
/// Steps the target must stay within [`STILL_M`] / [`STILL_RAD`] to count as still (pouring).
pub const STILL_STEPS: usize = 5;
/// Steps of stillness that end a cabinet episode (the expert dwells up to 8 steps mid-task).
pub const CABINET_STILL_STEPS: usize = 20;
/// How far the target may be from the mean of its resting positions and still be still (m);
/// the slowest deliberate motion (the cabinet push, about 2 mm a step) leaves it within 12
/// steps, fewer than [`CABINET_STILL_STEPS`].
pub const STILL_M: f64 = 0.012;
/// Gripper closure below which the cabinet's handle counts as let go.
pub const RELEASED_CLOSURE: f64 = 0.5;
/// How far it may turn from the rotation it came to rest in (rad).
pub const STILL_RAD: f64 = 3.0 * std::f64::consts::PI / 180.0;

/// When a policy episode counts as finished.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DoneRule {
    /// Poured, upright again and still.
    Pour,
    /// Moved, then still with the gripper open for [`CABINET_STILL_STEPS`].
    Cabinet,
    /// Never: the episode runs to its time limit.
    TimeLimit,
}

impl DoneRule {
    /// The rule for a task.
    pub fn for_task(task: TaskKind) -> Self {
        match task {
            TaskKind::Pour => DoneRule::Pour,
            TaskKind::Cabinet => DoneRule::Cabinet,
        }
    }
}

/// Watches the poses of an episode, one per control step, for its [`DoneRule`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeEnd {
    rule: DoneRule,
    last: Option<Pose>,
    /// The pose the current stillness began in, and the sum of its positions since.
    rest: Option<(Pose, Vector3<f64>)>,
    poured: bool,
    moved_m: f64,
    still: usize,
    done: bool,
}

impl EpisodeEnd {
    /// A watcher that has seen nothing yet.
    pub fn new(rule: DoneRule) -> Self {
        Self {
            rule,
            last: None,
            rest: None,
            poured: false,
            moved_m: 0.0,
            still: 0,
            done: false,
        }
    }

    /// Takes the pose of the next control step; true once the episode is over (and after).
    pub fn watch(&mut self, pose: &Pose) -> bool {
        if let Some(prev) = self.last {
            self.moved_m += (pose.position - prev.position).norm();
        }
        let n = (self.still + 1) as f64;
        // A cabinet is finished with the handle let go: holding it still is the push's dwell.
        let holding = self.rule == DoneRule::Cabinet && pose.closure >= RELEASED_CLOSURE;
        let near = |(first, sum): &(Pose, Vector3<f64>)| {
            !holding
                && (pose.position - sum / n).norm() < STILL_M
                && pose.orientation.angle_to(&first.orientation) < STILL_RAD
        };
        match &mut self.rest {
            Some(rest) if near(rest) => {
                rest.1 += pose.position;
                self.still += 1;
            }
            _ => {
                self.rest = Some((*pose, pose.position));
                self.still = 0;
            }
        }
        self.last = Some(*pose);
        let tilt = tilt_of(&pose.orientation);
        match self.rule {
            DoneRule::Pour => {
                self.poured |= tilt > POURED_TILT;
                self.done |= self.poured && tilt < UPRIGHT_TILT && self.still >= STILL_STEPS;
            }
            DoneRule::Cabinet => {
                self.done |= self.moved_m > 0.05 && self.still >= CABINET_STILL_STEPS;
            }
            DoneRule::TimeLimit => {}
        }
        self.done
    }

    /// Whether the episode is over.
    pub fn done(&self) -> bool {
        self.done
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::actors::actor::ScriptedActor;
    use crate::loops::episode::run_noisy_episode;
    use crate::sim::container::ContainerId;
    use crate::sim::world::EpisodeSpec;

    /// The first step at which the rule calls the expert's recorded targets done.
    fn first_done(task: TaskKind, seed: u64, noise: f64) -> (Option<usize>, usize) {
        let spec = EpisodeSpec {
            task,
            container: ContainerId::I,
            seed,
        };
        let ep = run_noisy_episode(spec, ScriptedActor::Expert, 16, true, noise);
        let mut end = EpisodeEnd::new(DoneRule::for_task(task));
        let at = ep
            .steps
            .iter()
            .position(|s| end.watch(&Pose::from_vec10(&s.action)));
        (at, ep.steps.len())
    }

    // A policy can only learn an ending its demonstrations show: the rule must recognise the
    // expert's own, and only in its last rest (not at a mid-task dwell or during release).
    #[test]
    fn the_rule_ends_an_expert_demonstration_in_its_final_rest_and_not_before() {
        for task in [TaskKind::Pour, TaskKind::Cabinet] {
            for seed in [3, 11, 29] {
                for noise in [0.0, 0.5] {
                    let (at, n) = first_done(task, seed, noise);
                    let at = at.unwrap_or_else(|| panic!("{task} seed {seed}: never done"));
                    assert!(
                        at + 26 >= n,
                        "{task} seed {seed}: done at step {at} of {n}, before the final rest"
                    );
                }
            }
        }
    }

    /// Feeds `n` cabinet poses, the k-th from `at(k)`, after a 10 cm approach; the step at which
    /// the rule first says done.
    fn cabinet_done_at(n: usize, at: impl Fn(usize) -> [f64; 3]) -> Option<usize> {
        let mut end = EpisodeEnd::new(DoneRule::Cabinet);
        let pose = |p: [f64; 3]| Pose {
            position: p.into(),
            ..Pose::from_vec10(&[0.0; 10])
        };
        for k in 0..10 {
            end.watch(&pose([0.4 + 0.01 * k as f64, 0.0, 0.2]));
        }
        (0..n).position(|k| end.watch(&pose(at(k))))
    }

    #[test]
    fn a_rest_that_jitters_by_millimetres_is_still_and_a_slow_push_is_not() {
        // A policy's resting targets, ±4 mm from chunk to chunk.
        let jitter = |k: usize| {
            let j = if k.is_multiple_of(2) { 0.004 } else { -0.004 };
            [0.5 + j, 0.1 - j, 0.26]
        };
        let at = cabinet_done_at(40, jitter).expect("a jittering rest ends the episode");
        assert!(at >= CABINET_STILL_STEPS, "done after {at} steps");
        // The slowest deliberate motion: 2 mm a step for 40 steps.
        let push = |k: usize| [0.5 + 0.002 * k as f64, 0.1, 0.2];
        assert_eq!(cabinet_done_at(40, push), None);
    }
}
