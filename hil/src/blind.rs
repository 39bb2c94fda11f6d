//! The blind diagnostic controllers: no privileged state and no audio — timing, vision (the
//! point cloud) and proprioception only. Each is calibrated to be safe in the worst case it
//! cannot tell apart, which is what a careful engineer would do without hearing.

use nalgebra::Vector3;

use crate::container::ContainerId;
use crate::controller::{approach, Controller};
use crate::expert::approach_vec;
use crate::motion::{
    ending_step, lip_and_tilt, lip_path, locate_container, pour_point, pour_target, CabinetBelief,
    ContainerSighting, Ending, MIN_ARC_STEP,
};
use crate::pose::Pose;
use crate::pouring::{onset_tilt, source, CUP_NOMINAL, INITIAL_LEVEL};
use crate::rng::SimRng;
use crate::task::Privileged;
use crate::world::Observation;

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
        let r_in = (seen.radius - crate::container::WALL).max(0.01);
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
        radius: c.r_top + crate::container::WALL,
    }
}

impl Controller for PourBlind {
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

/// How far past the start position the blind closer pushes (m): the best fixed push over the
/// hidden seal, latch and base-friction ranges (a sweep of 12–40 mm gave S = 0.73, 0.37, 1.00,
/// 1.56, 2.42 at 12, 18, 24, 30, 40 mm over 40 episodes).
pub const BLIND_PUSH: f64 = 0.018;

#[derive(Debug, Clone, Copy, PartialEq)]
enum CabinetPhase {
    Open,
    Dwell(usize),
    Close,
    Push(usize),
    End(Ending),
}

/// Blind cabinet: believes the cabinet is at its nominal yaw, placed so that the closed handle
/// is where the gripper started; opens and closes along that arc and pushes a fixed distance
/// past the start position, then releases.
pub struct CabinetBlind {
    open_to: f64,
    fast: f64,
    dwell: usize,
    push: f64,
    push_steps: usize,
    belief: Option<CabinetBelief>,
    start: Vector3<f64>,
    phase: CabinetPhase,
    anchor: Pose,
}

impl CabinetBlind {
    /// A blind closer with jitter from `seed`.
    pub fn new(seed: u64) -> Self {
        let mut r = SimRng::fork(seed, 201);
        Self {
            open_to: r.range(55.0, 75.0f64).to_radians(),
            fast: r.range(20.0, 30.0f64).to_radians() * DT,
            dwell: r.range(3.0, 8.0) as usize,
            push: BLIND_PUSH + r.range(-0.001, 0.001),
            push_steps: r.range(8.0, 12.0) as usize,
            belief: None,
            start: Vector3::zeros(),
            phase: CabinetPhase::Open,
            anchor: Pose::from_vec10(&[0.0; 10]),
        }
    }
}

impl Controller for CabinetBlind {
    fn name(&self) -> &'static str {
        "blind"
    }

    fn act(&mut self, obs: &Observation, _privileged: &Privileged) -> Pose {
        let measured = Pose::from_vec10(&obs.state);
        let p = measured.position;
        let belief = *self
            .belief
            .get_or_insert_with(|| CabinetBelief::from_start(p));
        if obs.step == 0 {
            self.start = p;
        }
        let theta = belief.angle_of(p);
        match self.phase {
            CabinetPhase::Open => {
                if theta >= self.open_to {
                    self.phase = CabinetPhase::Dwell(0);
                }
                belief.arc_step(
                    p,
                    self.fast.min(self.open_to - theta + MIN_ARC_STEP).max(0.0),
                    1.0,
                )
            }
            CabinetPhase::Dwell(k) => {
                self.phase = if k + 1 >= self.dwell {
                    CabinetPhase::Close
                } else {
                    CabinetPhase::Dwell(k + 1)
                };
                belief.arc_step(p, 0.0, 1.0)
            }
            CabinetPhase::Close => {
                let stop_at = 8f64.to_radians();
                if theta <= stop_at {
                    self.phase = CabinetPhase::Push(0);
                }
                belief.arc_step(
                    p,
                    -self.fast.min(theta - stop_at + MIN_ARC_STEP).max(0.0),
                    1.0,
                )
            }
            CabinetPhase::Push(k) => {
                let s = ((k + 1) as f64 / self.push_steps as f64).min(1.0);
                let from = belief.handle_at(8f64.to_radians());
                let to = self.start + belief.inward() * self.push;
                if k + 1 >= self.push_steps + 5 {
                    self.anchor = measured;
                    self.phase = CabinetPhase::End(Ending::Relieve(0));
                    return measured;
                }
                self.phase = CabinetPhase::Push(k + 1);
                belief.grip(from + (to - from) * s, 8f64.to_radians() * (1.0 - s), 1.0)
            }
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
