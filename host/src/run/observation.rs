//! Sensor histories on the host time base, and the policy's observation built from them.
//!
//! Every sample carries the host time it was measured at: audio frames the host time of their
//! first sample (the edge clock mapped by [`crate::edge_link::ClockMap`]), point clouds their
//! capture time, robot states their arrival time. A frame is *heard* [`avp_edge::FRAME_US`] after
//! its first sample, when its newest sample is: audio is placed in time by that, as a
//! dataset's row holds the frames completed by the row's time (placing it by its first sample
//! made every observation wait 32 ms for audio that training never waited for). An
//! observation for time `t` has N_o steps at `t − (N_o − 1 − k) · 100 ms`, oldest first, and
//! for each step `s`:
//!
//! - **audio**: the last T frames (T = the policy's window, 100 in the reference
//!   configurations) heard at or before `s`, in dB as dequantised on the wire. Lost frames
//!   are not invented: the window then reaches a little further back. When fewer than T frames
//!   are held (the first second of a run), the window is padded at its start by repeating its
//!   oldest frame, as Diffusion Policy pads the start of an episode by repeating the first
//!   observation.
//! - **point cloud**: the newest cloud at or before `s`.
//! - **robot state**: the newest state at or before `s`, as the 10-D layout of the root
//!   ARCHITECTURE.md ("Contracts"): position, the first two columns of the rotation matrix,
//!   closure. A policy that also reads the commanded pose ([`StateInput`]: the pose, or only
//!   how far it lies from the measured one) gets beside it the target the controller had
//!   commanded for the step before (the newest accepted target stamped at or before
//!   `s − 50 ms`, as a store's row reads its previous row's action), or the measured pose
//!   where nothing was commanded yet.
//!
//! A step whose time the history cannot serve yet (no frame, cloud or state at or before it:
//! the first 100 ms of a run, or of the audio after a restart) repeats the first step that it
//! can, as training repeats an episode's first step for the steps before it.
//!
//! Audio frames of one DSP epoch only ([`crate::edge_link::FrameRecord::dsp_epoch`]): a frame
//! of another epoch than those held (the edge's `Hello` changed how frames are computed or
//! read) restarts the audio history, as [`History::restart_audio`] does, so no window mixes
//! frames read two ways. The first windows after a restart are padded as at a run's start.
//!
//! Only the choice of each step's samples by host time is the host's own: the observation is
//! cut from them by [`avp_models::window::ObservationWindow`], as training and the bench cut
//! theirs.

use std::collections::VecDeque;

use avp_edge::FRAME_US;
use avp_models::policy::{Observation, ObservationShape};
use avp_models::window::{ObservationWindow, StateInput, WindowStep};
use avp_protocol::nuc_link::{ErrorFlags, RobotMode};

use crate::edge_link::TimedFrame;
use crate::motion::{Action, Pose, Seconds, TimedAction, TimedActions, CONTROL_PERIOD};

/// When a frame has been heard whole: the host time of its newest sample, and never later than
/// its arrival (a stamp that is off cannot place audio in the future).
pub fn heard_us(f: &TimedFrame) -> u64 {
    f.t_host_us.saturating_add(FRAME_US).min(f.t_rx_us)
}

/// A preprocessed point cloud: N points, robot base frame, metres.
#[derive(Debug, Clone, PartialEq)]
pub struct TimedCloud {
    /// Host time of the capture.
    pub t: Seconds,
    /// The points.
    pub points: Vec<[f32; 3]>,
}

/// A robot state as the controller uses it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimedState {
    /// Host time of the measurement (arrival of the NUC's datagram).
    pub t: Seconds,
    /// Measured end-effector pose and closure (0 … 1), base frame.
    pub pose: Pose,
    /// The NUC's error flags.
    pub errors: ErrorFlags,
    /// The NUC's controller mode.
    pub mode: RobotMode,
}

impl TimedState {
    /// The 10-D state vector.
    pub fn vector(&self) -> Action {
        self.pose.to_vec10()
    }
}

/// One sensor sample, stamped on the host time base.
// Passed by value at ~100 Hz; boxing the audio frame would allocate for each one.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq)]
pub enum Sample {
    /// A feature frame from the edge.
    Audio(TimedFrame),
    /// A preprocessed point cloud.
    Cloud(TimedCloud),
    /// A robot state.
    Robot(TimedState),
}

impl Sample {
    /// Host time at which the sample reached the host: an audio frame's arrival (its stamp
    /// is the edge's word, placed by [`heard_us`]), a cloud's or a state's own time.
    pub fn t(&self) -> Seconds {
        match self {
            Sample::Audio(f) => Seconds::from_us(f.t_rx_us),
            Sample::Cloud(c) => c.t,
            Sample::Robot(s) => s.t,
        }
    }
}

/// What an observation is made of (the policy's [`avp_models::policy::ObservationShape`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObservationLayout {
    /// Observation steps N_o.
    pub n_obs: usize,
    /// Audio frames per window T.
    pub audio_frames: usize,
    /// Mel bands M.
    pub n_mels: usize,
    /// Points per cloud N.
    pub n_points: usize,
    /// Whether the policy reads audio at all.
    pub uses_audio: bool,
    /// What each step's state holds.
    pub state_input: StateInput,
    /// Time between observation steps (100 ms).
    pub step: Seconds,
}

impl ObservationLayout {
    /// The layout of a policy's observations.
    pub fn of(shape: &avp_models::policy::ObservationShape) -> Self {
        Self {
            n_obs: shape.n_obs,
            audio_frames: shape.audio_frames,
            n_mels: shape.n_mels,
            n_points: shape.n_points,
            uses_audio: shape.uses_audio,
            // A checkpoint of any other width is refused at load (`PolicyConfig::validate`).
            state_input: StateInput::of_width(shape.state_dim).unwrap_or(StateInput::Measured),
            step: CONTROL_PERIOD,
        }
    }

    /// The window that cuts the observation (the one training and the bench use).
    pub fn window(&self) -> ObservationWindow {
        ObservationWindow::new(ObservationShape {
            n_obs: self.n_obs,
            audio_frames: self.audio_frames,
            n_mels: self.n_mels,
            n_points: self.n_points,
            state_dim: self.state_input.width(),
            uses_audio: self.uses_audio,
        })
    }

    /// The host times of the N_o steps of an observation at `t`, oldest first.
    pub fn step_times(&self, t: Seconds) -> Vec<Seconds> {
        (0..self.n_obs)
            .map(|k| Seconds(t.0 - (self.n_obs - 1 - k) as f64 * self.step.0))
            .collect()
    }
}

/// Which modality an observation is still missing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum NotReady {
    /// No audio frame at or before the observation time.
    #[error("no audio frame yet")]
    Audio,
    /// No point cloud at or before the observation time.
    #[error("no point cloud yet")]
    PointCloud,
    /// No robot state at or before the observation time.
    #[error("no robot state yet")]
    RobotState,
    /// A cloud has a different number of points than the policy reads.
    #[error("a point cloud has the wrong number of points")]
    CloudSize,
}

/// Recent samples of every sensor, each sorted by host time.
#[derive(Debug, Clone)]
pub struct History {
    layout: ObservationLayout,
    audio: VecDeque<TimedFrame>,
    /// The DSP epoch of the frames in `audio`.
    audio_epoch: Option<u32>,
    audio_restarts: u64,
    clouds: VecDeque<TimedCloud>,
    states: VecDeque<TimedState>,
    /// The targets of the accepted chunks, a newer chunk's replacing the older's from its
    /// first stamp on.
    commanded: VecDeque<TimedAction>,
}

/// Clouds kept: a few control steps' worth.
const CLOUDS_KEPT: usize = 16;
/// Robot states kept: 2 s at 1 kHz, far more than N_o steps reach back.
const STATES_KEPT: usize = 2000;
/// Commanded targets kept: a few chunks' worth.
const COMMANDED_KEPT: usize = 64;

impl History {
    /// Empty histories for `layout`.
    pub fn new(layout: ObservationLayout) -> Self {
        Self {
            layout,
            audio: VecDeque::new(),
            audio_epoch: None,
            audio_restarts: 0,
            clouds: VecDeque::new(),
            states: VecDeque::new(),
            commanded: VecDeque::new(),
        }
    }

    /// The layout.
    pub fn layout(&self) -> &ObservationLayout {
        &self.layout
    }

    /// Audio frames kept: the oldest step's window plus a second of slack for late arrivals.
    fn audio_kept(&self) -> usize {
        let per_step = (self.layout.step.0 / 0.01).round() as usize;
        self.layout.audio_frames + (self.layout.n_obs.saturating_sub(1) + 10) * per_step
    }

    /// Adds a sample.
    pub fn push(&mut self, sample: Sample) {
        match sample {
            Sample::Audio(f) => {
                let epoch = f.frame.dsp_epoch;
                if self.audio_epoch.is_some_and(|held| held != epoch) {
                    tracing::info!(epoch, "audio window restarted: the edge's DSP changed");
                    self.restart_audio();
                }
                self.audio_epoch = Some(epoch);
                let cap = self.audio_kept();
                insert_sorted(&mut self.audio, f, |f| heard_us(f) as f64, cap);
            }
            Sample::Cloud(c) => insert_sorted(&mut self.clouds, c, |c| c.t.0, CLOUDS_KEPT),
            Sample::Robot(s) => insert_sorted(&mut self.states, s, |s| s.t.0, STATES_KEPT),
        }
    }

    /// Records the targets of an accepted chunk: from its first stamp on they replace what an
    /// older chunk had commanded.
    pub fn push_commanded(&mut self, targets: &TimedActions) {
        let Some(first) = targets.actions.first() else {
            return;
        };
        let keep = self.commanded.partition_point(|a| a.t.0 < first.t.0 - 1e-6);
        self.commanded.truncate(keep);
        self.commanded.extend(targets.actions.iter().copied());
        let excess = self.commanded.len().saturating_sub(COMMANDED_KEPT);
        self.commanded.drain(..excess);
    }

    /// Forgets what was commanded: after a hold or a re-anchor the arm was told to stay where
    /// it is, so the next windows read the measured pose (as an episode's first step does).
    pub fn forget_commanded(&mut self) {
        self.commanded.clear();
    }

    /// The target commanded for the step before `s`: the newest stamped at or before
    /// `s` − half a step.
    pub fn commanded_before(&self, s: Seconds) -> Option<&Action> {
        let until = s.0 - self.layout.step.0 / 2.0;
        let n = self.commanded.partition_point(|a| a.t.0 <= until);
        n.checked_sub(1).map(|i| &self.commanded[i].action)
    }

    /// Forgets every audio frame: the next window starts with the next frame, padded as at
    /// the start of a run.
    pub fn restart_audio(&mut self) {
        self.audio.clear();
        self.audio_epoch = None;
        self.audio_restarts += 1;
    }

    /// Times the audio history was restarted.
    pub fn audio_restarts(&self) -> u64 {
        self.audio_restarts
    }

    /// When the newest frame was heard (see [`heard_us`]).
    pub fn newest_audio(&self) -> Option<Seconds> {
        self.audio.back().map(|f| Seconds::from_us(heard_us(f)))
    }

    /// The newest robot state.
    pub fn newest_state(&self) -> Option<&TimedState> {
        self.states.back()
    }

    /// The newest cloud.
    pub fn newest_cloud(&self) -> Option<&TimedCloud> {
        self.clouds.back()
    }

    /// Frames heard in `(from, to]`, oldest first.
    pub fn frames_between(&self, from: Seconds, to: Seconds) -> Vec<&TimedFrame> {
        let (a, b) = (from.as_us(), to.as_us());
        let start = self.audio.partition_point(|f| heard_us(f) <= a);
        let end = self.audio.partition_point(|f| heard_us(f) <= b);
        self.audio.range(start..end.max(start)).collect()
    }

    /// The position in the audio history of the newest frame heard at or before `s` (else of
    /// the oldest, if heard at or before `fallback_until`).
    fn newest_frame_at(&self, s: Seconds, fallback_until: Seconds) -> Option<usize> {
        at_or_before_index(&self.audio, heard_us, s.as_us(), fallback_until.as_us())
    }

    /// The frames of the audio window for step time `s` (see the module doc), oldest first,
    /// exactly T of them; `fallback_until` is the newest step's time.
    pub fn audio_window(&self, s: Seconds, fallback_until: Seconds) -> Option<Vec<&TimedFrame>> {
        let newest = self.newest_frame_at(s, fallback_until)?;
        let frames = self.layout.window().frames(newest, 0);
        Some(frames.map(|i| &self.audio[i]).collect())
    }

    /// The newest cloud at or before `s` (else the oldest, if at or before `fallback_until`).
    pub fn cloud_at(&self, s: Seconds, fallback_until: Seconds) -> Option<&TimedCloud> {
        at_or_before(&self.clouds, s, fallback_until, |c| c.t)
    }

    /// The newest state at or before `s` (else the oldest, if at or before `fallback_until`).
    pub fn state_at(&self, s: Seconds, fallback_until: Seconds) -> Option<&TimedState> {
        at_or_before(&self.states, s, fallback_until, |c| c.t)
    }

    /// The observation for time `t` (see the module doc), cut by the policy's
    /// [`ObservationWindow`] from the samples each step time selects.
    pub fn observation(&self, t: Seconds) -> Result<Observation, NotReady> {
        let l = &self.layout;
        let window = l.window();
        let times = l.step_times(t);
        let newest = l.n_obs.saturating_sub(1);
        let first = times.iter().position(|&s| self.serves(s)).unwrap_or(newest);
        let mut steps = Vec::with_capacity(l.n_obs);
        for s in window
            .steps(newest as isize, first..=newest)
            .map(|i| times[i])
        {
            let newest_frame = if l.uses_audio {
                self.newest_frame_at(s, t).ok_or(NotReady::Audio)?
            } else {
                0
            };
            let cloud = self.cloud_at(s, t).ok_or(NotReady::PointCloud)?;
            if cloud.points.len() != l.n_points {
                return Err(NotReady::CloudSize);
            }
            let measured = self.state_at(s, t).ok_or(NotReady::RobotState)?.vector();
            let mut state = Vec::with_capacity(l.state_input.width());
            let commanded = self.commanded_before(s).map(|a| a.as_slice());
            l.state_input.push(&measured, commanded, &mut state);
            steps.push((state, cloud, newest_frame));
        }
        let steps = steps.iter().map(|(state, cloud, newest_frame)| WindowStep {
            state,
            point_cloud: cloud.points.as_flattened(),
            newest_frame: *newest_frame,
        });
        Ok(window.observation(steps, 0, |i| self.audio[i].frame.mel_db))
    }

    /// Whether every sensor the policy reads has a sample at or before `s`, to the microsecond
    /// of the wire's stamps (a step time `t − 0.1 s` may fall a rounding error short of a
    /// sample stamped at it).
    fn serves(&self, s: Seconds) -> bool {
        let s = s.as_us();
        let audio = !self.layout.uses_audio || self.audio.front().is_some_and(|f| heard_us(f) <= s);
        audio
            && self.clouds.front().is_some_and(|c| c.t.as_us() <= s)
            && self.states.front().is_some_and(|x| x.t.as_us() <= s)
    }
}

/// Inserts keeping the queue sorted by `key` (samples nearly always arrive in order, so this
/// is a push at the back), then drops the oldest beyond `cap`.
fn insert_sorted<T>(q: &mut VecDeque<T>, item: T, key: impl Fn(&T) -> f64, cap: usize) {
    let k = key(&item);
    if q.back().is_none_or(|last| key(last) <= k) {
        q.push_back(item);
    } else {
        let at = q.partition_point(|x| key(x) <= k);
        q.insert(at, item);
    }
    while q.len() > cap.max(1) {
        q.pop_front();
    }
}

fn at_or_before<T>(
    q: &VecDeque<T>,
    s: Seconds,
    fallback_until: Seconds,
    t: impl Fn(&T) -> Seconds,
) -> Option<&T> {
    at_or_before_index(q, |x| t(x).0, s.0, fallback_until.0).and_then(|i| q.get(i))
}

/// The position of the newest item whose `key` is at or before `s`, else of the oldest if it is
/// at or before `fallback_until`.
fn at_or_before_index<T, K: PartialOrd>(
    q: &VecDeque<T>,
    key: impl Fn(&T) -> K,
    s: K,
    fallback_until: K,
) -> Option<usize> {
    match q.partition_point(|x| key(x) <= s) {
        0 => q.front().filter(|x| key(x) <= fallback_until).map(|_| 0),
        n => Some(n - 1),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::edge_link::FrameRecord;
    use crate::motion::ACTION_DIM;
    use nalgebra::{UnitQuaternion, Vector3};

    fn layout() -> ObservationLayout {
        ObservationLayout {
            n_obs: 2,
            audio_frames: 100,
            n_mels: 64,
            n_points: 2,
            uses_audio: true,
            state_input: StateInput::Measured,
            step: CONTROL_PERIOD,
        }
    }

    /// A frame heard at `t_us` (stamped, as the edge does, with its first sample).
    fn frame(seq: u32, t_us: u64) -> TimedFrame {
        TimedFrame {
            t_host_us: t_us.saturating_sub(FRAME_US),
            t_rx_us: t_us,
            frame: FrameRecord {
                seq,
                t_edge_us: 0,
                mel_q: [0; 64],
                mel_db: [seq as f32; 64],
                onset_strength: 0.0,
                onset_us: None,
                dsp_epoch: 0,
            },
        }
    }

    fn state(t: f64, x: f64) -> TimedState {
        TimedState {
            t: Seconds(t),
            pose: Pose::new(Vector3::new(x, 0.0, 0.3), UnitQuaternion::identity(), 0.5),
            errors: ErrorFlags::NONE,
            mode: RobotMode::Tracking,
        }
    }

    #[test]
    fn windows_pad_by_repeating_the_oldest_frame() {
        let mut h = History::new(layout());
        for seq in 0..30 {
            h.push(Sample::Audio(frame(
                seq,
                1_000_000 + u64::from(seq) * 10_000,
            )));
        }
        let w = h.audio_window(Seconds(1.2), Seconds(1.3)).unwrap();
        assert_eq!(w.len(), 100);
        assert!(w[..79].iter().all(|f| f.frame.seq == 0));
        assert_eq!(w.last().unwrap().frame.seq, 20);
        // A step before every frame takes the oldest frame throughout, if the newest step has
        // audio; otherwise it is not ready.
        let w = h.audio_window(Seconds(0.5), Seconds(1.3)).unwrap();
        assert!(w.iter().all(|f| f.frame.seq == 0));
        assert!(h.audio_window(Seconds(0.5), Seconds(0.6)).is_none());
    }

    #[test]
    fn a_frame_joins_the_window_when_its_newest_sample_is_heard() {
        let mut h = History::new(layout());
        // The edge stamps frames with their first sample: these span 1.000–1.032 s and
        // 1.010–1.042 s.
        for seq in 0..2 {
            let first = 1_000_000 + u64::from(seq) * 10_000;
            let mut f = frame(seq, first + FRAME_US);
            f.t_rx_us = first + FRAME_US + 8_000; // the link's delay only adds
            h.push(Sample::Audio(f));
        }
        assert_eq!(h.newest_audio(), Some(Seconds(1.042)));
        assert!(h.audio_window(Seconds(1.031), Seconds(1.031)).is_none());
        let last = |s: f64| {
            h.audio_window(Seconds(s), Seconds(s)).unwrap()[99]
                .frame
                .seq
        };
        assert_eq!(last(1.032), 0);
        assert_eq!(last(1.041), 0);
        assert_eq!(last(1.042), 1);
        assert_eq!(h.frames_between(Seconds(1.032), Seconds(1.05)).len(), 1);
    }

    #[test]
    fn an_audio_sample_is_timed_by_its_arrival_not_its_stamp() {
        let mut f = frame(0, 1_032_000);
        f.t_rx_us = 1_040_000;
        assert_eq!(Sample::Audio(f).t(), Seconds(1.04));
    }

    #[test]
    fn a_new_dsp_epoch_restarts_the_audio_window() {
        let mut h = History::new(layout());
        for seq in 0..150 {
            let mut f = frame(seq, 1_000_000 + u64::from(seq) * 10_000);
            f.frame.dsp_epoch = u32::from(seq >= 120);
            h.push(Sample::Audio(f));
        }
        assert_eq!(h.audio_restarts(), 1);
        // Every window, at any step, holds frames of the new epoch only: the oldest new frame
        // pads the start, and steps before it take that frame throughout.
        for s in [2.49, 2.3, 2.2, 2.0] {
            let w = h.audio_window(Seconds(s), Seconds(2.49)).unwrap();
            assert!(w.iter().all(|f| f.frame.dsp_epoch == 1), "step {s}");
            assert_eq!(w[0].frame.seq, 120);
        }
    }

    #[test]
    fn a_step_before_the_history_repeats_the_first_step() {
        let mut h = History::new(layout());
        // Frames from 0.91 s, clouds and states from 0.95 s: the step at 0.9 s has none.
        for seq in 0..10 {
            h.push(Sample::Audio(frame(seq, 910_000 + u64::from(seq) * 10_000)));
        }
        for (t, v) in [(0.95, 1.0), (1.0, 2.0)] {
            h.push(Sample::Cloud(TimedCloud {
                t: Seconds(t),
                points: vec![[v; 3]; 2],
            }));
        }
        h.push(Sample::Robot(state(0.95, 0.4)));
        h.push(Sample::Robot(state(1.0, 0.5)));
        let obs = h.observation(Seconds(1.0)).unwrap();
        let half = obs.mel_db.len() / 2;
        assert_eq!(obs.mel_db[..half], obs.mel_db[half..]);
        assert_eq!(
            obs.mel_db[half - 1],
            9.0,
            "the window ends with the newest frame"
        );
        assert_eq!(obs.mel_db[0], 0.0, "padded with the oldest");
        assert_eq!(obs.point_cloud, [2.0; 12]);
        assert_eq!((obs.state[0], obs.state[10]), (0.5, 0.5));
    }

    #[test]
    fn a_newer_chunk_replaces_what_was_commanded_from_its_first_stamp_on() {
        let mut h = History::new(layout());
        let chunk = |t0: f64, x: f32| {
            let a: Vec<Action> = (0..3).map(|k| [x + k as f32; ACTION_DIM]).collect();
            TimedActions::uniform(Seconds(t0), CONTROL_PERIOD, &a)
        };
        assert!(h.commanded_before(Seconds(1.0)).is_none());
        h.push_commanded(&chunk(1.0, 10.0)); // 10 @ 1.0, 11 @ 1.1, 12 @ 1.2
        h.push_commanded(&chunk(1.1, 20.0)); // 20 @ 1.1, 21 @ 1.2, 22 @ 1.3
        let at = |t: f64| h.commanded_before(Seconds(t)).map(|a| a[0]);
        // Nothing was commanded half a step before 1.0; the step before 1.1 was told 10.
        assert_eq!(at(1.04), None);
        assert_eq!(at(1.1), Some(10.0));
        assert_eq!(at(1.2), Some(20.0));
        assert_eq!(at(1.4), Some(22.0));
    }

    #[test]
    fn the_observation_is_oldest_step_first() {
        let mut h = History::new(layout());
        for seq in 0..300 {
            h.push(Sample::Audio(frame(seq, u64::from(seq) * 10_000)));
        }
        for k in 0..30 {
            h.push(Sample::Cloud(TimedCloud {
                t: Seconds(k as f64 * 0.1),
                points: vec![[k as f32; 3]; 2],
            }));
        }
        // Out of order on purpose: the history sorts.
        h.push(Sample::Robot(state(2.05, 0.6)));
        h.push(Sample::Robot(state(1.95, 0.5)));
        let obs = h.observation(Seconds(2.05)).unwrap();
        assert_eq!(obs.mel_db.len(), 2 * 100 * 64);
        assert_eq!(
            obs.mel_db[100 * 64 - 1],
            195.0,
            "step 1.95 s ends at frame 195"
        );
        assert_eq!(*obs.mel_db.last().unwrap(), 205.0);
        assert_eq!(&obs.point_cloud[..6], &[19.0; 6]);
        assert_eq!(&obs.point_cloud[6..], &[20.0; 6]);
        assert_eq!(obs.state[0], 0.5);
        assert_eq!(obs.state[10], 0.6);
        assert_eq!(&obs.state[3..10], &[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.5]);
        let mut empty = History::new(layout());
        empty.push(Sample::Robot(state(0.0, 0.5)));
        assert_eq!(empty.observation(Seconds(1.0)), Err(NotReady::Audio));
    }
}
