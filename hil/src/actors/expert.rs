//! The scripted experts (the demonstrators): they read the privileged state — the true liquid
//! level, flow and source volume; the door angle, latch and cabinet pose — and are randomised by
//! their seed (speeds, targets, timing) so that demonstrations vary.

use nalgebra::Vector3;

use crate::actors::actor::{approach, Actor};
use crate::actors::primitives::{
    ending_step, lip_and_tilt, lip_path, pour_point, pour_target, CabinetBelief, Ending,
    MIN_ARC_STEP,
};
use crate::sim::pose::Pose;
use crate::sim::pouring::{onset_tilt, source};
use crate::sim::rng::SimRng;
use crate::sim::task::Privileged;
use crate::sim::world::Observation;

/// Seconds per control step.
const DT: f64 = 0.1;

#[derive(Debug, Clone, Copy, PartialEq)]
enum PourPhase {
    Approach(usize),
    PreTilt,
    Pour,
    Retract,
    Rest(usize),
    Done,
}

/// Slowest flow the expert pours at (m³/s): 10 mL/s, so the last second of a pour is a stream
/// loud enough to carry the resonance's pitch.
const MIN_FLOW: f64 = 10e-6;
/// Steps the expert rests, upright and still, before it is done: what a finished pour looks
/// like, so that a policy learns to stay there.
const REST_STEPS: usize = 10;
/// Where the lip goes once the pour is over, from the pouring point (m): up and away from
/// the robot, off the path the hand came in on (it approaches from above and +y), so that no
/// state after a pour looks like one before it.
const RETREAT: [f64; 3] = [0.07, 0.0, 0.08];

/// The pouring expert: fills to a target air column of about 1 cm, regulating the flow from the
/// true source volume and tilt, stopping on the true level plus what is still in flight. Every
/// phase after the pour is a motion, not a timed hold, so a state shows what comes next: the
/// stop tilts the cup back at once, then it keeps turning upright while the hand withdraws,
/// and rests.
pub struct PourExpert {
    target_air: f64,
    max_flow: f64,
    tilt_rate: f64,
    approach_steps: usize,
    clearance: f64,
    phase: PourPhase,
    lip_from: Vector3<f64>,
    lip: Vector3<f64>,
    tilt: f64,
}

impl PourExpert {
    /// An expert whose style is drawn from `seed`.
    pub fn new(seed: u64) -> Self {
        let mut r = SimRng::fork(seed, 100);
        Self {
            target_air: r.range(0.008, 0.012),
            max_flow: r.range(30e-6, 45e-6),
            tilt_rate: r.range(15.0, 25.0f64).to_radians() * DT,
            approach_steps: r.range(12.0, 20.0) as usize,
            clearance: r.range(-0.01, 0.01),
            phase: PourPhase::Approach(0),
            lip_from: Vector3::zeros(),
            lip: Vector3::zeros(),
            tilt: 0.0,
        }
    }

    /// The air column (m) this expert fills to.
    pub fn target_air(&self) -> f64 {
        self.target_air
    }

    fn pour_step(&mut self, s: &crate::sim::pouring::PourState) {
        let c = &s.container;
        let goal = c.volume_below(c.height - self.target_air);
        let remaining = goal - (s.cup_volume + s.in_flight);
        if remaining <= s.flow_out * 0.12 || s.source_volume < 3e-6 {
            self.stop(s);
            return;
        }
        let q = (remaining / 1.5).clamp(MIN_FLOW, self.max_flow);
        let head = (q / s.flow_coeff).powf(2.0 / 3.0);
        let excess = head * std::f64::consts::PI * source::RADIUS * source::RADIUS;
        let want = onset_tilt((s.source_volume - excess).max(0.0));
        self.tilt = approach(self.tilt, want, self.tilt_rate);
    }

    /// Ends the pour: the tilt drops 20° below where the source would pour.
    fn stop(&mut self, s: &crate::sim::pouring::PourState) {
        self.tilt = (onset_tilt(s.source_volume) - 20f64.to_radians()).max(0.0);
        self.phase = PourPhase::Retract;
    }
}

impl Actor for PourExpert {
    fn name(&self) -> &'static str {
        "expert"
    }

    fn act(&mut self, obs: &Observation, privileged: &Privileged) -> Pose {
        let Privileged::Pour(s) = privileged else {
            return Pose::from_vec10(&obs.state);
        };
        if obs.step == 0 {
            self.lip_from = lip_and_tilt(&obs.state).0;
            self.lip = self.lip_from;
        }
        let target_lip = pour_point(s.cup_xy, s.container.height + self.clearance);
        match self.phase {
            PourPhase::Approach(k) => {
                self.lip = lip_path(self.lip_from, target_lip, k + 1, self.approach_steps);
                self.phase = if k + 1 >= self.approach_steps {
                    PourPhase::PreTilt
                } else {
                    PourPhase::Approach(k + 1)
                };
            }
            PourPhase::PreTilt => {
                let want = onset_tilt(s.source_volume) - 3f64.to_radians();
                self.tilt = approach(self.tilt, want, 2.0 * self.tilt_rate);
                if (self.tilt - want).abs() < 1e-9 {
                    self.phase = PourPhase::Pour;
                }
            }
            PourPhase::Pour => {
                self.pour_step(s);
                if obs.time_s > 45.0 {
                    self.stop(s);
                }
            }
            PourPhase::Retract => {
                self.tilt = approach(self.tilt, 0.0, 3.0 * self.tilt_rate);
                let retreat = target_lip + Vector3::from(RETREAT);
                self.lip = approach_vec(self.lip, retreat, 0.01);
                if self.tilt == 0.0 && self.lip == retreat {
                    self.phase = PourPhase::Rest(0);
                }
            }
            PourPhase::Rest(k) => {
                self.phase = if k + 1 >= REST_STEPS {
                    PourPhase::Done
                } else {
                    PourPhase::Rest(k + 1)
                };
            }
            PourPhase::Done => {}
        }
        pour_target(self.lip, self.tilt)
    }

    fn done(&self) -> bool {
        self.phase == PourPhase::Done
    }
}

/// Moves a point towards another by at most `max` (m).
pub fn approach_vec(from: Vector3<f64>, to: Vector3<f64>, max: f64) -> Vector3<f64> {
    let d = to - from;
    let n = d.norm();
    if n <= max {
        to
    } else {
        from + d * (max / n)
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum CabinetPhase {
    Open,
    Dwell(usize),
    Close,
    Push,
    End(Ending),
}

/// The cabinet expert: opens along the true arc, closes, pushes slowly through the seal and
/// stops the moment the latch engages (privileged), then releases and backs away.
pub struct CabinetExpert {
    open_to: f64,
    fast: f64,
    slow: f64,
    dwell: usize,
    phase: CabinetPhase,
    push_theta: f64,
    anchor: Pose,
}

impl CabinetExpert {
    /// An expert whose style is drawn from `seed`.
    pub fn new(seed: u64) -> Self {
        let mut r = SimRng::fork(seed, 101);
        Self {
            open_to: r.range(55.0, 75.0f64).to_radians(),
            fast: r.range(20.0, 30.0f64).to_radians() * DT,
            slow: r.range(3.0, 5.0f64).to_radians() * DT,
            dwell: r.range(3.0, 8.0) as usize,
            phase: CabinetPhase::Open,
            push_theta: 0.0,
            anchor: Pose::from_vec10(&[0.0; 10]),
        }
    }
}

impl Actor for CabinetExpert {
    fn name(&self) -> &'static str {
        "expert"
    }

    fn act(&mut self, obs: &Observation, privileged: &Privileged) -> Pose {
        let measured = Pose::from_vec10(&obs.state);
        let Privileged::Cabinet(s) = privileged else {
            return measured;
        };
        let belief = CabinetBelief {
            base: s.base,
            yaw: s.yaw,
        };
        let p = measured.position;
        match self.phase {
            CabinetPhase::Open => {
                if s.theta >= self.open_to {
                    self.phase = CabinetPhase::Dwell(0);
                    return belief.arc_step(p, 0.0, 1.0);
                }
                belief.arc_step(p, self.fast.min(self.open_to - s.theta + MIN_ARC_STEP), 1.0)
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
                let stop_at = s.seal_angle + 2f64.to_radians();
                if s.theta <= stop_at {
                    self.phase = CabinetPhase::Push;
                    self.push_theta = s.theta;
                    return belief.arc_step(p, 0.0, 1.0);
                }
                belief.arc_step(p, -self.fast.min(s.theta - stop_at + MIN_ARC_STEP), 1.0)
            }
            CabinetPhase::Push => {
                if s.latched {
                    self.anchor = Pose {
                        position: p,
                        ..measured
                    };
                    self.phase = CabinetPhase::End(Ending::Relieve(0));
                    return self.anchor;
                }
                self.push_theta -= self.slow;
                belief.grip(belief.handle_at(self.push_theta), self.push_theta, 1.0)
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
