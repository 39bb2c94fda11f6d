//! The observation window: how the N_o-step [`Observation`] the policy consumes is cut from a
//! history. Training (`train::SequenceSampler`), the bench's direct loop (`avp-hil`'s
//! `PolicyActor`) and the host runtime (`avp-host`'s `run::observation::History`) all build
//! their observations here, so the policy sees at run time what it saw in training (root
//! ARCHITECTURE.md, "The policy sees what training saw").
//!
//! A history is a sequence of steps (state, point cloud) and a sequence of wire frames; how a
//! caller finds the steps of an observation is its own (rows of an episode, control steps, or
//! host times), the rest is fixed here:
//!
//! - N_o steps, oldest first. Counted in steps ([`ObservationWindow::steps`]), the steps before
//!   the first one held repeat it, as Diffusion Policy pads the start of an episode (and those
//!   after the last one held repeat that).
//! - Each step's audio is the T frames ending with that step's newest frame
//!   ([`ObservationWindow::frames`]), padded at the start by repeating the oldest frame held.
//! - Audio in dB as dequantised from the wire, empty for a policy without audio; clouds N × 3;
//!   states as [`StateInput`] lays them out.

use std::ops::RangeInclusive;

use avp_protocol::layout::STATE_DIM;

use crate::policy::{Observation, ObservationShape};

/// What a policy's robot-state input holds at each step: the measured pose (the 10-D layout),
/// or the measured pose and beside it the pose commanded at the step before (libfranka's
/// `O_T_EE_d`: what the arm was last told to reach; in a store, the previous row's action).
/// The commanded pose tells a policy how far a push it is ramping has got, which the measured
/// pose of a door stalled in its gasket does not.
///
/// [`Self::MeasuredAndPushOffset`] keeps of the commanded pose only how far its position lies
/// from the measured one (m): the impedance's force over its stiffness, which a Panda's
/// external-force estimate (`O_F_ext_hat_K`) also reports. It says how hard the arm pushes but
/// not which way it is going, so a policy cannot read its own last action back from it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StateInput {
    Measured,
    MeasuredAndCommanded,
    MeasuredAndPushOffset,
}

impl std::str::FromStr for StateInput {
    type Err = crate::ModelError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "measured" => Ok(Self::Measured),
            "commanded" => Ok(Self::MeasuredAndCommanded),
            "push_offset" => Ok(Self::MeasuredAndPushOffset),
            _ => Err(crate::ModelError::UnknownName {
                what: "state input",
                name: s.to_string(),
                known: "measured, commanded, push_offset".into(),
            }),
        }
    }
}

impl StateInput {
    /// Every state input.
    pub const ALL: [Self; 3] = [
        Self::Measured,
        Self::MeasuredAndCommanded,
        Self::MeasuredAndPushOffset,
    ];

    /// The input of a policy whose state has `state_dim` values (10, 20 or 11).
    pub fn of_width(state_dim: usize) -> Option<Self> {
        Self::ALL.into_iter().find(|s| s.width() == state_dim)
    }

    /// Values per step.
    pub fn width(self) -> usize {
        match self {
            Self::Measured => STATE_DIM,
            Self::MeasuredAndCommanded => 2 * STATE_DIM,
            Self::MeasuredAndPushOffset => STATE_DIM + 1,
        }
    }

    /// Appends a step's state to `out`: `measured`, then `commanded` (or how far its position
    /// lies from the measured one); where nothing was commanded yet (an episode's first step)
    /// the measured pose stands for it: the arm was told to stay where it is.
    pub fn push(self, measured: &[f32], commanded: Option<&[f32]>, out: &mut Vec<f32>) {
        out.extend_from_slice(measured);
        let commanded = commanded.unwrap_or(measured);
        match self {
            Self::Measured => {}
            Self::MeasuredAndCommanded => out.extend_from_slice(commanded),
            Self::MeasuredAndPushOffset => {
                let d2: f32 = (0..3).map(|i| (commanded[i] - measured[i]).powi(2)).sum();
                out.push(d2.sqrt());
            }
        }
    }

    /// A store's state rows as the policy reads them: `measured` (10 per row) with, for
    /// [`Self::MeasuredAndCommanded`], each row's previous action (`action`, 10 per row) within
    /// its episode beside it.
    pub fn rows(
        self,
        measured: &[f32],
        action: &[f32],
        episodes: &[std::ops::Range<usize>],
    ) -> Vec<f32> {
        if self == Self::Measured {
            return measured.to_vec();
        }
        let rows = measured.len() / STATE_DIM;
        fn row(v: &[f32], r: usize) -> &[f32] {
            &v[r * STATE_DIM..(r + 1) * STATE_DIM]
        }
        let mut out = Vec::with_capacity(rows * self.width());
        for ep in episodes {
            for r in ep.clone() {
                let commanded = (r > ep.start).then(|| row(action, r - 1));
                self.push(row(measured, r), commanded, &mut out);
            }
        }
        out
    }
}

/// One observation step of a history, as the window reads it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindowStep<'a> {
    /// The step's state (`state_dim` values).
    pub state: &'a [f32],
    /// Its point cloud, N × 3 values.
    pub point_cloud: &'a [f32],
    /// The position of the step's newest wire frame among the history's frames.
    pub newest_frame: usize,
}

/// The observation a policy of a given [`ObservationShape`] reads (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ObservationWindow {
    shape: ObservationShape,
}

impl ObservationWindow {
    /// The window of a policy with this shape.
    pub fn new(shape: ObservationShape) -> Self {
        Self { shape }
    }

    /// The shape it builds.
    pub fn shape(&self) -> &ObservationShape {
        &self.shape
    }

    /// The positions of the N_o steps of the observation whose newest step is at `newest`,
    /// oldest first, each clamped into `held` (the history's first and last step): steps
    /// before the first repeat it, steps after the last repeat that.
    pub fn steps(
        &self,
        newest: isize,
        held: RangeInclusive<usize>,
    ) -> impl Iterator<Item = usize> + Clone {
        let n = self.shape.n_obs as isize;
        let (first, last) = (*held.start() as isize, *held.end() as isize);
        (0..n).map(move |k| (newest - (n - 1 - k)).clamp(first, last.max(first)) as usize)
    }

    /// The positions of the T frames of the audio window that ends with frame `newest`, oldest
    /// first; those before `first` (the oldest frame held) repeat it.
    pub fn frames(&self, newest: usize, first: usize) -> impl Iterator<Item = usize> + Clone {
        let t = self.shape.audio_frames;
        (0..t).map(move |j| (newest + j + 1).saturating_sub(t).max(first))
    }

    /// The observation of `steps` (N_o of them, oldest first): their states and clouds, and,
    /// when the policy reads audio, each one's window of frames ([`Self::frames`], `first_frame`
    /// being the history's oldest frame), frame `i` in dB given by `frame_db(i)` (its first M
    /// values are taken). Lengths are the caller's: [`crate::policy::Policy::act`] checks them.
    pub fn observation<'a, F, I>(
        &self,
        steps: impl IntoIterator<Item = WindowStep<'a>>,
        first_frame: usize,
        frame_db: F,
    ) -> Observation
    where
        F: FnMut(usize) -> I,
        I: IntoIterator<Item = f32>,
    {
        let s = &self.shape;
        let mut out = Observation {
            mel_db: Vec::with_capacity(if s.uses_audio { s.mel_len() } else { 0 }),
            point_cloud: Vec::with_capacity(s.points_len()),
            state: Vec::with_capacity(s.state_len()),
        };
        self.append(steps, first_frame, frame_db, &mut out);
        out
    }

    /// [`Self::observation`], appended to `out` (a batch of observations, one after another).
    pub fn append<'a, F, I>(
        &self,
        steps: impl IntoIterator<Item = WindowStep<'a>>,
        first_frame: usize,
        mut frame_db: F,
        out: &mut Observation,
    ) where
        F: FnMut(usize) -> I,
        I: IntoIterator<Item = f32>,
    {
        let s = &self.shape;
        for step in steps {
            out.state.extend_from_slice(step.state);
            out.point_cloud.extend_from_slice(step.point_cloud);
            if s.uses_audio {
                for f in self.frames(step.newest_frame, first_frame) {
                    out.mel_db.extend(frame_db(f).into_iter().take(s.n_mels));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn window(n_obs: usize, audio_frames: usize, uses_audio: bool) -> ObservationWindow {
        ObservationWindow::new(ObservationShape {
            n_obs,
            audio_frames,
            n_mels: 2,
            n_points: 1,
            state_dim: 1,
            uses_audio,
        })
    }

    #[test]
    fn the_commanded_pose_is_the_previous_action_of_the_same_episode() {
        let row = |v: f32| [v; STATE_DIM];
        let measured: Vec<f32> = [1.0, 2.0, 3.0, 4.0].iter().flat_map(|&v| row(v)).collect();
        let action: Vec<f32> = [10.0, 20.0, 30.0, 40.0]
            .iter()
            .flat_map(|&v| row(v))
            .collect();
        let episodes = [0..2, 2..4];
        let rows = StateInput::MeasuredAndCommanded.rows(&measured, &action, &episodes);
        let firsts: Vec<(f32, f32)> = rows
            .chunks(2 * STATE_DIM)
            .map(|r| (r[0], r[STATE_DIM]))
            .collect();
        // An episode's first row was told to stay; the next row's command is the action before.
        assert_eq!(firsts, [(1.0, 1.0), (2.0, 10.0), (3.0, 3.0), (4.0, 30.0)]);
        assert_eq!(
            StateInput::Measured.rows(&measured, &action, &episodes),
            measured
        );
        let offsets: Vec<f32> = StateInput::MeasuredAndPushOffset
            .rows(&measured, &action, &episodes)
            .chunks(STATE_DIM + 1)
            .map(|r| r[STATE_DIM])
            .collect();
        let d = 3f32.sqrt();
        assert_eq!(offsets, [0.0, 8.0 * d, 0.0, 26.0 * d]);
        assert_eq!(
            StateInput::of_width(20),
            Some(StateInput::MeasuredAndCommanded)
        );
        assert_eq!(
            StateInput::of_width(11),
            Some(StateInput::MeasuredAndPushOffset)
        );
        assert_eq!(StateInput::of_width(12), None);
    }

    #[test]
    fn steps_repeat_the_first_and_last_held() {
        let w = window(3, 4, true);
        assert_eq!(w.steps(5, 0..=9).collect::<Vec<_>>(), [3, 4, 5]);
        assert_eq!(w.steps(1, 0..=9).collect::<Vec<_>>(), [0, 0, 1]);
        assert_eq!(w.steps(11, 4..=9).collect::<Vec<_>>(), [9, 9, 9]);
        assert_eq!(w.steps(-1, 4..=9).collect::<Vec<_>>(), [4, 4, 4]);
    }

    #[test]
    fn audio_pads_its_start_with_the_oldest_frame() {
        let w = window(2, 4, true);
        assert_eq!(w.frames(9, 0).collect::<Vec<_>>(), [6, 7, 8, 9]);
        assert_eq!(w.frames(1, 0).collect::<Vec<_>>(), [0, 0, 0, 1]);
        assert_eq!(w.frames(12, 10).collect::<Vec<_>>(), [10, 10, 11, 12]);
    }

    #[test]
    fn the_observation_is_oldest_step_first_with_each_steps_window() {
        let w = window(2, 3, true);
        let states = [[1.0], [2.0]];
        let clouds = [[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]];
        let steps = (0..2).map(|k| WindowStep {
            state: &states[k],
            point_cloud: &clouds[k],
            newest_frame: 2 * k + 1,
        });
        // Frame i holds (i, -i) dB and a third value the window must drop (M = 2).
        let obs = w.observation(steps.clone(), 0, |i| [i as f32, -(i as f32), 99.0]);
        assert_eq!(obs.state, [1.0, 2.0]);
        assert_eq!(obs.point_cloud, [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]);
        let frames: Vec<f32> = obs.mel_db.iter().step_by(2).copied().collect();
        assert_eq!(frames, [0.0, 0.0, 1.0, 1.0, 2.0, 3.0]);
        assert_eq!(obs.mel_db[1], -0.0);
        // Without audio the mel values stay empty.
        let silent = window(2, 3, false).observation(steps, 0, |i| [i as f32; 2]);
        assert!(silent.mel_db.is_empty());
        assert_eq!(silent.state, [1.0, 2.0]);
    }
}
