//! Motion primitives the scripted actors share: where the pouring lip goes, how to find the
//! container in a point cloud, and how to move a grasped handle along a door's arc. (The
//! host's `avp_host::motion` is another thing: its smoother and limits.)

use nalgebra::{Vector2, Vector3};

use crate::sim::cabinet::{angle_of_handle, handle_world};
use crate::sim::pose::{tool_down, Pose};
use crate::sim::pouring::{lip_offset, pose_for_lip, tilt_of};

/// Smallest compliant step along a door's arc (rad, about 5 mm at the handle): enough force
/// through the arm's impedance to overcome hinge friction and the door's drift.
pub const MIN_ARC_STEP: f64 = 0.02;

/// Clearance of the lip above the container's rim while pouring (m).
pub const LIP_CLEARANCE: f64 = 0.05;

/// Smooth 0 → 1 ramp (cubic smoothstep).
pub fn smoothstep(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

/// The lip position and tilt of a measured pouring state.
pub fn lip_and_tilt(state: &[f32; 10]) -> (Vector3<f64>, f64) {
    let p = Pose::from_vec10(state);
    (
        p.position + lip_offset(&p.orientation),
        tilt_of(&p.orientation),
    )
}

/// What vision tells about the target container: centre, rim height, outer rim radius.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContainerSighting {
    pub centre: [f64; 2],
    pub rim_z: f64,
    pub radius: f64,
}

/// Finds the target container in a pouring point cloud: the points above the table on the far
/// side of the held cup (y < 0.09 m), their bounding box centre, top and half-width.
pub fn locate_container(cloud: &[[f32; 3]]) -> Option<ContainerSighting> {
    let pts: Vec<_> = cloud
        .iter()
        .filter(|p| p[2] > 0.02 && p[2] < 0.16 && p[1] < 0.09)
        .collect();
    if pts.len() < 10 {
        return None;
    }
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    let mut top = f64::NEG_INFINITY;
    for p in &pts {
        for a in 0..2 {
            lo[a] = lo[a].min(p[a] as f64);
            hi[a] = hi[a].max(p[a] as f64);
        }
        top = top.max(p[2] as f64);
    }
    let centre = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
    let radius = ((hi[0] - lo[0]) + (hi[1] - lo[1])) / 4.0;
    Some(ContainerSighting {
        centre,
        rim_z: top,
        radius,
    })
}

/// The pouring point: the lip above the container's centre.
pub fn pour_point(centre: [f64; 2], rim_z: f64) -> Vector3<f64> {
    Vector3::new(centre[0], centre[1], rim_z + LIP_CLEARANCE)
}

/// A lip trajectory from `from` to `to` in `n` steps; the target at step `k`.
pub fn lip_path(from: Vector3<f64>, to: Vector3<f64>, k: usize, n: usize) -> Vector3<f64> {
    from + (to - from) * smoothstep(k as f64 / n.max(1) as f64)
}

/// Pouring target for a lip position and tilt.
pub fn pour_target(lip: Vector3<f64>, tilt: f64) -> Pose {
    pose_for_lip(lip, tilt)
}

/// A controller's belief of where the cabinet is (base centre, yaw).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CabinetBelief {
    pub base: [f64; 2],
    pub yaw: f64,
}

impl CabinetBelief {
    /// The belief of a controller without privileged state: the nominal yaw (0) and the base
    /// placed so that the closed door's handle is where the gripper started.
    pub fn from_start(handle0: Vector3<f64>) -> Self {
        let offset = handle_world([0.0, 0.0], 0.0, 0.0);
        Self {
            base: [handle0.x - offset.x, handle0.y - offset.y],
            yaw: 0.0,
        }
    }

    /// The door angle this belief gives for a measured handle position.
    pub fn angle_of(&self, p: Vector3<f64>) -> f64 {
        angle_of_handle(self.base, self.yaw, p)
    }

    /// The handle position this belief gives for a door angle.
    pub fn handle_at(&self, theta: f64) -> Vector3<f64> {
        handle_world(self.base, self.yaw, theta)
    }

    /// A compliant step along the believed arc: from the measured handle position, move by the
    /// arc displacement from its angle to that angle plus `dtheta`.
    pub fn arc_step(&self, measured: Vector3<f64>, dtheta: f64, closure: f64) -> Pose {
        let th = self.angle_of(measured);
        let delta = self.handle_at(th + dtheta) - self.handle_at(th);
        self.grip(measured + delta, th + dtheta, closure)
    }

    /// The gripper pose at `p` for door angle `theta`.
    pub fn grip(&self, p: Vector3<f64>, theta: f64, closure: f64) -> Pose {
        let r = nalgebra::UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw - theta)
            * tool_down();
        Pose::new(p, r, closure)
    }

    /// The direction that pushes the closed door into the cabinet (unit, xy).
    pub fn inward(&self) -> Vector3<f64> {
        let d = nalgebra::Rotation2::new(self.yaw) * Vector2::new(1.0, 0.0);
        Vector3::new(d.x, d.y, 0.0)
    }
}

/// Believed door angle (rad) where the controllers without privileged state end their fast
/// close and begin to push: open enough to clear the widest seal and the belief's yaw error.
pub const PUSH_FROM: f64 = 8.0 * std::f64::consts::PI / 180.0;
/// Believed door angle (rad) at which a slow push gives up: 10° past flush, about 5 cm inside
/// the closed handle, where no latch can still be ahead.
pub const PUSH_LIMIT: f64 = -10.0 * std::f64::consts::PI / 180.0;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Stroke {
    Open,
    Dwell(usize),
    Close,
    Closed,
}

/// The first part of the cabinet task for controllers without privileged state: open along the
/// believed arc to `open_to`, dwell, and close again to [`PUSH_FROM`] at a fast rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OpenClose {
    open_to: f64,
    fast: f64,
    dwell: usize,
    stroke: Stroke,
}

impl OpenClose {
    /// A stroke opening to `open_to` (rad) at `fast` (rad per step), dwelling `dwell` steps.
    pub fn new(open_to: f64, fast: f64, dwell: usize) -> Self {
        Self {
            open_to,
            fast,
            dwell,
            stroke: Stroke::Open,
        }
    }

    /// True once the door is back at [`PUSH_FROM`] (the push begins at the next step).
    pub fn closed(&self) -> bool {
        self.stroke == Stroke::Closed
    }

    /// The target for this step, given the measured handle position `p`.
    pub fn step(&mut self, belief: &CabinetBelief, p: Vector3<f64>) -> Pose {
        let theta = belief.angle_of(p);
        let dtheta = match self.stroke {
            Stroke::Open => {
                if theta >= self.open_to {
                    self.stroke = Stroke::Dwell(0);
                }
                self.fast.min(self.open_to - theta + MIN_ARC_STEP).max(0.0)
            }
            Stroke::Dwell(k) => {
                if k + 1 >= self.dwell {
                    self.stroke = Stroke::Close;
                } else {
                    self.stroke = Stroke::Dwell(k + 1);
                }
                0.0
            }
            Stroke::Close | Stroke::Closed => {
                if theta <= PUSH_FROM {
                    self.stroke = Stroke::Closed;
                }
                -self.fast.min(theta - PUSH_FROM + MIN_ARC_STEP).max(0.0)
            }
        };
        belief.arc_step(p, dtheta, 1.0)
    }
}

/// Steps of the release-and-retract ending shared by the cabinet controllers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Ending {
    /// Hold the measured position (no force) for a few steps.
    Relieve(usize),
    /// Open the gripper.
    Release(usize),
    /// Back away from the door.
    Retract(usize),
    /// Stay where the retreat ended, so a demonstration shows what follows the task: nothing.
    Rest(usize),
    Done,
}

/// Steps of each ending phase.
const RELIEVE_STEPS: usize = 2;
const RELEASE_STEPS: usize = 9;
const RETRACT_STEPS: usize = 10;
/// Longer than [`crate::loops::episode_end::CABINET_STILL_STEPS`], so a policy that learned it ends
/// its episode the way the bench recognises.
const REST_STEPS: usize = 25;
/// Where the retreat ends, from the anchor (m).
const RETREAT: Vector3<f64> = Vector3::new(-0.10, 0.0, 0.06);

/// The gripper open at the end of the retreat.
fn retreated(anchor: Pose) -> Pose {
    Pose {
        position: anchor.position + RETREAT,
        closure: 0.0,
        ..anchor
    }
}

/// One step of the ending: returns the target and the next phase. `anchor` is where the
/// gripper was when the ending began.
pub fn ending_step(phase: Ending, anchor: Pose) -> (Pose, Ending) {
    match phase {
        Ending::Relieve(k) => {
            let next = if k + 1 >= RELIEVE_STEPS {
                Ending::Release(0)
            } else {
                Ending::Relieve(k + 1)
            };
            (anchor, next)
        }
        Ending::Release(k) => {
            let next = if k + 1 >= RELEASE_STEPS {
                Ending::Retract(0)
            } else {
                Ending::Release(k + 1)
            };
            (
                Pose {
                    closure: 0.0,
                    ..anchor
                },
                next,
            )
        }
        Ending::Retract(k) => {
            let s = smoothstep((k + 1) as f64 / RETRACT_STEPS as f64);
            let p = anchor.position + RETREAT * s;
            let next = if k + 1 >= RETRACT_STEPS {
                Ending::Rest(0)
            } else {
                Ending::Retract(k + 1)
            };
            (
                Pose {
                    position: p,
                    closure: 0.0,
                    ..anchor
                },
                next,
            )
        }
        Ending::Rest(k) => {
            let next = if k + 1 >= REST_STEPS {
                Ending::Done
            } else {
                Ending::Rest(k + 1)
            };
            (retreated(anchor), next)
        }
        Ending::Done => (retreated(anchor), Ending::Done),
    }
}
