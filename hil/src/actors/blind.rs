//! The blind diagnostic controllers: no privileged state and no audio — timing, vision (the
//! point cloud) and proprioception only. Each is calibrated to be safe in the worst case it
//! cannot tell apart, which is what a careful engineer would do without hearing.

use nalgebra::Vector3;

use crate::actors::actor::{approach, Actor};
use crate::actors::expert::approach_vec;
use crate::actors::primitives::{
    ending_step, lip_and_tilt, lip_path, locate_container, pour_point, pour_target, CabinetBelief,
    ContainerSighting, Ending, OpenClose, PUSH_LIMIT,
};
use crate::sim::cabinet::GRIP_STIFFNESS;
use crate::sim::container::ContainerId;
use crate::sim::pose::Pose;
use crate::sim::pouring::{onset_tilt, source, CUP_NOMINAL, INITIAL_LEVEL};
use crate::sim::rng::SimRng;
use crate::sim::task::Privileged;
use crate::sim::world::Observation;

const DT: f64 = 0.1;

/// Air column (m) the blind pourer leaves with the fullest possible source cup.
pub const BLIND_SAFE_AIR: f64 = 0.006;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Approach(usize),
    PreTilt,
    Ramp,
    Hold(usize),
    Stop(usize),
    Retract(usize),
    Done,
}

/// Blind pouring: finds the container in the point cloud (centre, rim height, radius), then runs
/// a fixed tilt schedule whose final tilt would leave [`BLIND_SAFE_AIR`] with the fullest source
/// cup in a cylinder of the seen size. The unseen source volume decides how much it pours.
pub struct PourBlind {
    ramp_rate: f64,
    hold_steps: usize,
    approach_steps: usize,
    phase: Phase,
    lip_from: Vector3<f64>,
    lip: Vector3<f64>,
    target_lip: Vector3<f64>,
    tilt: f64,
    end_tilt: f64,
}

impl PourBlind {
    /// A blind pourer with timing jitter from `seed`.
    pub fn new(seed: u64) -> Self {
        let mut r = SimRng::fork(seed, 200);
        Self {
            ramp_rate: r.range(3.5, 4.5f64).to_radians() * DT,
            hold_steps: r.range(28.0, 34.0) as usize,
            approach_steps: r.range(14.0, 18.0) as usize,
            phase: Phase::Approach(0),
            lip_from: Vector3::zeros(),
            lip: Vector3::zeros(),
            target_lip: Vector3::zeros(),
            tilt: 0.0,
            end_tilt: 0.0,
        }
    }

    /// The tilt that leaves the fullest source cup holding just what must stay in it.
    fn plan(&mut self, seen: ContainerSighting) {
        let r_in = (seen.radius - crate::sim::container::WALL).max(0.01);
        let height = seen.rim_z;
        let room =
            std::f64::consts::PI * r_in * r_in * (height - BLIND_SAFE_AIR - INITIAL_LEVEL).max(0.0);
        self.end_tilt = onset_tilt((source::VOLUME_RANGE.1 - room).max(0.0));
        self.target_lip = pour_point(seen.centre, seen.rim_z);
    }
}

/// What vision gives when the container is not found: the training cup at its nominal place.
fn nominal_sighting() -> ContainerSighting {
    let c = ContainerId::I.spec();
    ContainerSighting {
        centre: CUP_NOMINAL,
        rim_z: c.height,
        radius: c.r_top + crate::sim::container::WALL,
    }
}

impl Actor for PourBlind {
    fn name(&self) -> &'static str {
        "blind"
    }

    fn act(&mut self, obs: &Observation, _privileged: &Privileged) -> Pose {
        if obs.step == 0 {
            self.lip_from = lip_and_tilt(&obs.state).0;
            self.lip = self.lip_from;
            self.plan(locate_container(&obs.point_cloud).unwrap_or_else(nominal_sighting));
        }
        let start_tilt = onset_tilt(source::VOLUME_RANGE.1) - 2f64.to_radians();
        match self.phase {
            Phase::Approach(k) => {
                self.lip = lip_path(self.lip_from, self.target_lip, k + 1, self.approach_steps);
                self.phase = if k + 1 >= self.approach_steps {
                    Phase::PreTilt
                } else {
                    Phase::Approach(k + 1)
                };
            }
            Phase::PreTilt => {
                self.tilt = approach(self.tilt, start_tilt, 4.0 * self.ramp_rate);
                if (self.tilt - start_tilt).abs() < 1e-9 {
                    self.phase = Phase::Ramp;
                }
            }
            Phase::Ramp => {
                self.tilt = approach(self.tilt, self.end_tilt, self.ramp_rate);
                if (self.tilt - self.end_tilt).abs() < 1e-9 {
                    self.phase = Phase::Hold(0);
                }
            }
            Phase::Hold(k) => {
                self.phase = if k + 1 >= self.hold_steps {
                    Phase::Stop(0)
                } else {
                    Phase::Hold(k + 1)
                };
            }
            Phase::Stop(k) => {
                self.tilt = (self.end_tilt - 25f64.to_radians()).max(0.0);
                self.phase = if k >= 8 {
                    Phase::Retract(0)
                } else {
                    Phase::Stop(k + 1)
                };
            }
            Phase::Retract(k) => {
                self.tilt = approach(self.tilt, 0.0, 6.0 * self.ramp_rate);
                self.lip = approach_vec(
                    self.lip,
                    self.target_lip + Vector3::new(0.0, 0.05, 0.06),
                    0.01,
                );
                self.phase = if k >= 10 {
                    Phase::Done
                } else {
                    Phase::Retract(k + 1)
                };
            }
            Phase::Done => {}
        }
        pour_target(self.lip, self.tilt)
    }

    fn done(&self) -> bool {
        self.phase == Phase::Done
    }
}

/// Force (N) the blind closer adds after it feels the door stall before it stops pushing: the
/// best over 40 episodes (seed 7) of 0, 1, 2, 3, 4 and 6 N, which scored 1.69, 0.40, 0.20, 0.26,
/// 0.36, 0.44, leaving 6, 1, 0, 0, 0, 0 doors open and sliding the cabinet in 3, 10, 17, 22, 30,
/// 35 episodes. Without hearing the click, latching every door takes pushing until the cabinet
/// gives in about half of them.
pub const PUSH_PAST_STALL: f64 = 2.0;

/// The handle has stalled when over two steps it advanced less than this fraction of what its
/// target did (the rest went into the arm's spring), and moves with its target above
/// [`MOVING_RATIO`]. Two steps keep the 0.2 mm pose noise under a third of the slowest push's
/// advance.
const STALL_RATIO: f64 = 0.3;
const MOVING_RATIO: f64 = 0.7;
/// How far (m) the handle may go inside where it started (the latched door's handle) before
/// the cabinet itself must be moving: past the deepest strike (under 5 mm past flush at the
/// handle) and the stop 1 mm behind it.
pub const DEEPEST: f64 = 0.008;

/// What the arm feels at a step of the push.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Feel {
    /// Force on the handle along the push (N): the arm's impedance [`GRIP_STIFFNESS`] times how
    /// far the measured handle is short of the last commanded target.
    pub force: f64,
    /// The handle's advance over the last two steps over its target's.
    pub keep_up: f64,
}

/// The push so far: the targets sent and the handle positions measured, one per step.
#[derive(Debug, Clone, Default)]
struct PushHistory {
    targets: Vec<Vector3<f64>>,
    measured: Vec<Vector3<f64>>,
}

impl PushHistory {
    /// The feel at the newest measurement, along `inward`, once three targets have been sent.
    fn feel(&self, inward: Vector3<f64>) -> Option<Feel> {
        let (t, m) = (&self.targets, &self.measured);
        let (nt, nm) = (t.len(), m.len());
        if nt < 3 || nm < 3 {
            return None;
        }
        let commanded = (t[nt - 1] - t[nt - 3]).dot(&inward);
        let advanced = (m[nm - 1] - m[nm - 3]).dot(&inward);
        Some(Feel {
            force: GRIP_STIFFNESS * (t[nt - 1] - m[nm - 1]).dot(&inward),
            keep_up: advanced / commanded.max(1e-6),
        })
    }
}

/// Decides from the feel alone when a push is done: once the door moves with its target (it
/// broke away from the hinge's friction), it waits for the door to stall and pushes on by
/// `push_past` newtons; it stops at once when the handle moves again after the stall (the door
/// or the cabinet gave way).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StallStop {
    push_past: f64,
    moving: bool,
    /// The force felt when the door stalled.
    stalled_at: Option<f64>,
}

impl StallStop {
    /// A rule that pushes `push_past` newtons beyond the stall.
    pub fn new(push_past: f64) -> Self {
        Self {
            push_past,
            moving: false,
            stalled_at: None,
        }
    }

    /// The force (N) at which the door was felt to stall, once it has.
    pub fn stalled_at(&self) -> Option<f64> {
        self.stalled_at
    }

    /// Takes a step's feel; true when the push should stop.
    pub fn done(&mut self, feel: Feel) -> bool {
        if !self.moving {
            self.moving = feel.keep_up > MOVING_RATIO;
            return false;
        }
        match self.stalled_at {
            None if feel.keep_up < STALL_RATIO => {
                self.stalled_at = Some(feel.force);
                self.push_past <= 0.0
            }
            None => false,
            Some(f0) => feel.force >= f0 + self.push_past || feel.keep_up > MOVING_RATIO,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum CabinetPhase {
    Stroke,
    Push,
    End(Ending),
}

/// Blind cabinet: believes the cabinet is at its nominal yaw, placed so that the closed handle
/// is where the gripper started; opens and closes along that arc, then pushes slowly and stops
/// by feel ([`StallStop`]): every cue but sound.
pub struct CabinetBlind {
    stroke: OpenClose,
    slow: f64,
    belief: Option<CabinetBelief>,
    push_theta: f64,
    history: PushHistory,
    rule: StallStop,
    phase: CabinetPhase,
    anchor: Pose,
}

impl CabinetBlind {
    /// A blind closer with jitter from `seed`, pushing [`PUSH_PAST_STALL`] past the stall.
    pub fn new(seed: u64) -> Self {
        Self::pushing_past(seed, PUSH_PAST_STALL)
    }

    /// A blind closer that pushes `push_past` newtons beyond the stall.
    pub fn pushing_past(seed: u64, push_past: f64) -> Self {
        let mut r = SimRng::fork(seed, 201);
        let open_to = r.range(55.0, 75.0f64).to_radians();
        let fast = r.range(20.0, 30.0f64).to_radians() * DT;
        let slow = r.range(3.0, 5.0f64).to_radians() * DT;
        let dwell = r.range(3.0, 8.0) as usize;
        Self {
            stroke: OpenClose::new(open_to, fast, dwell),
            slow,
            belief: None,
            push_theta: 0.0,
            history: PushHistory::default(),
            rule: StallStop::new(push_past),
            phase: CabinetPhase::Stroke,
            anchor: Pose::from_vec10(&[0.0; 10]),
        }
    }

    /// The force (N) at which the push felt the door stall, once it has.
    pub fn stalled_at(&self) -> Option<f64> {
        self.rule.stalled_at()
    }

    /// A step of the push: stop on the feel, or move the target on along the arc.
    fn push(&mut self, belief: &CabinetBelief, measured: Pose) -> Pose {
        self.history.measured.push(measured.position);
        let feel = self.history.feel(belief.inward());
        let stop = feel.is_some_and(|f| self.rule.done(f));
        // The belief puts the latched handle where the push started from (angle 0).
        let depth = (measured.position - belief.handle_at(0.0)).dot(&belief.inward());
        tracing::debug!(?feel, stalled_at = ?self.rule.stalled_at(), depth, stop, "blind push");
        if stop || depth > DEEPEST || self.push_theta < PUSH_LIMIT {
            self.anchor = measured;
            self.phase = CabinetPhase::End(Ending::Relieve(0));
            return measured;
        }
        self.push_theta -= self.slow;
        let target = belief.handle_at(self.push_theta);
        self.history.targets.push(target);
        belief.grip(target, self.push_theta, 1.0)
    }
}

impl Actor for CabinetBlind {
    fn name(&self) -> &'static str {
        "blind"
    }

    fn act(&mut self, obs: &Observation, _privileged: &Privileged) -> Pose {
        let measured = Pose::from_vec10(&obs.state);
        let p = measured.position;
        let belief = *self
            .belief
            .get_or_insert_with(|| CabinetBelief::from_start(p));
        match self.phase {
            CabinetPhase::Stroke => {
                let target = self.stroke.step(&belief, p);
                if self.stroke.closed() {
                    self.phase = CabinetPhase::Push;
                    self.push_theta = belief.angle_of(p);
                }
                target
            }
            CabinetPhase::Push => self.push(&belief, measured),
            CabinetPhase::End(e) => {
                let (target, next) = ending_step(e, self.anchor);
                self.phase = CabinetPhase::End(next);
                target
            }
        }
    }

    fn done(&self) -> bool {
        self.phase == CabinetPhase::End(Ending::Done)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::cabinet::{handle_world, CabinetState};
    use crate::sim::world::StepAudio;

    /// Runs the blind closer against a door that follows its target exactly until it meets a
    /// rigid stop at `stop` (rad); returns whether it felt a stall and the deepest angle it
    /// commanded while pushing.
    fn push_against(stop: f64) -> (bool, f64) {
        let start = handle_world([0.6, 0.05], 0.0, 0.0);
        let belief = CabinetBelief::from_start(start);
        let privileged = Privileged::Cabinet(CabinetState {
            theta: 0.0,
            theta_dot: 0.0,
            latched: false,
            grasped: true,
            base: [0.6, 0.05],
            yaw: 0.0,
            seal_angle: 0.0,
            grip_force: [0.0; 2],
        });
        let mut c = CabinetBlind::new(7);
        let mut door = 0.0f64;
        let mut deepest = f64::INFINITY;
        let mut step = 0;
        while !c.done() && step < 300 {
            let pose = belief.grip(belief.handle_at(door), door, 1.0);
            let obs = Observation {
                step,
                time_s: step as f64 * DT,
                state: pose.to_vec10(),
                point_cloud: Vec::new(),
                audio: StepAudio::default(),
            };
            let target = c.act(&obs, &privileged);
            let commanded = belief.angle_of(target.position);
            if c.phase == CabinetPhase::Push {
                deepest = deepest.min(commanded);
            }
            if target.closure > 0.5 {
                door = commanded.max(stop);
            }
            step += 1;
        }
        (c.stalled_at().is_some(), deepest)
    }

    #[test]
    fn the_blind_closer_stops_pushing_when_the_door_stalls() {
        let stop = 3f64.to_radians();
        let (stalled, deepest) = push_against(stop);
        assert!(stalled, "the stall went unnoticed");
        // Two steps of the slowest push's window and the step that noticed it: under 2°.
        assert!(
            deepest > stop - 2f64.to_radians(),
            "pushed on to {:.1}° against a stop at 3°",
            deepest.to_degrees()
        );
        // A door that never stalls is pushed on to where the cabinet would have to be moving.
        let (stalled, deepest) = push_against(-1.0);
        assert!(!stalled);
        assert!(deepest < -1f64.to_radians(), "{:.1}°", deepest.to_degrees());
    }
}
