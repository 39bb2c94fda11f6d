//! Demonstrations into a replay buffer, one control step (100 ms) at a time: the recorder
//! behind `avp record`, also used for the `log.store` of `avp run`.
//!
//! Step k at host time `t_k` holds the newest point cloud and robot state at or before `t_k`,
//! and the ten wire frames whose host time lies in `(t_k − 100 ms, t_k]` (the newest ten if
//! clock jitter put more there; if frames were lost, the missing ones are filled at the start
//! by repeating the step's oldest frame, or the newest earlier frame, with their onset flags
//! cleared; with no audio source, silence: code 0 = −96 dB). A step is assembled only
//! [`ASSEMBLY_DELAY`] after its time, once its frames have arrived (a frame reaches the host
//! some 40 ms after its first sample).
//!
//! The action of step k is the commanded target; for kinesthetic teaching, where the arm is
//! guided by hand and nothing is commanded, it is the **next measured pose**, the state of
//! step k + 1 (the last step of an episode takes its own state: the arm rests there).
//!
//! Episodes end at a key press ([`Boundary::Next`]): the steps at or before the press belong
//! to the finished episode, which is appended durably at once, and recording continues into
//! the next. [`Boundary::Finish`] ends the last one and the store. An interrupted recording
//! ([`Recorder::abort`]) keeps every finished episode and drops only the unfinished one; even
//! a killed process leaves them in `PATH.partial`, which the next `avp record` resumes.

use std::collections::VecDeque;
use std::path::PathBuf;

use avp_dataset::{
    DatasetError, Episode, EpisodeMeta, ReplayBufferWriter, Step, FRAMES_PER_STEP, N_MELS,
};

use super::observation::{heard_us, History, NotReady, ObservationLayout, Sample};
use crate::motion::{Seconds, CONTROL_PERIOD};
use crate::safety::WatchdogConfig;

/// How long after its time a step is assembled.
pub const ASSEMBLY_DELAY: Seconds = Seconds(0.15);

/// One assembled step, before its action is known.
#[derive(Debug, Clone, PartialEq)]
pub struct StepData {
    /// Its host time.
    pub t: Seconds,
    /// N × 3 points.
    pub point_cloud: Vec<f32>,
    /// The 10-D state.
    pub state: [f32; 10],
    /// Ten wire frames × 64 quantised mels.
    pub audio_mel: Vec<u8>,
    /// Ten onset flags.
    pub onset: Vec<u8>,
    /// Ten onset strengths.
    pub onset_strength: Vec<f32>,
}

/// Why a step could not be assembled.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum StepGap {
    /// A sensor has delivered nothing yet.
    #[error(transparent)]
    Missing(#[from] NotReady),
    /// A sensor's newest sample at the step is older than its watchdog allows.
    #[error("{sensor} is {age_ms:.0} ms old at the step")]
    Stale {
        /// Which.
        sensor: &'static str,
        /// How old.
        age_ms: f64,
    },
}

/// Assembles step `t` from `history` (see the module doc); `watchdog` bounds the age of
/// every sample used (an audio age of ∞ means no audio source: silence).
pub fn assemble(
    history: &History,
    t: Seconds,
    watchdog: &WatchdogConfig,
) -> Result<StepData, StepGap> {
    let cloud = history.cloud_at(t, t).ok_or(NotReady::PointCloud)?;
    check_age("point cloud", t, cloud.t, watchdog.point_cloud)?;
    if cloud.points.len() != history.layout().n_points {
        return Err(NotReady::CloudSize.into());
    }
    let state = history.state_at(t, t).ok_or(NotReady::RobotState)?;
    check_age("robot state", t, state.t, watchdog.robot_state)?;
    let mut step = StepData {
        t,
        point_cloud: cloud.points.iter().flatten().copied().collect(),
        state: state.vector(),
        audio_mel: vec![0; FRAMES_PER_STEP * N_MELS],
        onset: vec![0; FRAMES_PER_STEP],
        onset_strength: vec![0.0; FRAMES_PER_STEP],
    };
    if watchdog.audio.0.is_finite() {
        audio_of_step(history, t, watchdog, &mut step)?;
    }
    Ok(step)
}

fn check_age(
    sensor: &'static str,
    t: Seconds,
    sample: Seconds,
    max: Seconds,
) -> Result<(), StepGap> {
    let age = t.0 - sample.0;
    if age > max.0 {
        Err(StepGap::Stale {
            sensor,
            age_ms: age * 1e3,
        })
    } else {
        Ok(())
    }
}

fn audio_of_step(
    history: &History,
    t: Seconds,
    watchdog: &WatchdogConfig,
    step: &mut StepData,
) -> Result<(), StepGap> {
    let from = t - CONTROL_PERIOD;
    let mut frames = history.frames_between(from, t);
    if frames.len() > FRAMES_PER_STEP {
        frames.drain(..frames.len() - FRAMES_PER_STEP);
    }
    let filler = match frames.first() {
        Some(f) => *f,
        None => *history
            .frames_between(Seconds(f64::NEG_INFINITY), from)
            .last()
            .ok_or(NotReady::Audio)?,
    };
    check_age(
        "audio",
        t,
        Seconds::from_us(heard_us(frames.last().unwrap_or(&filler))),
        watchdog.audio,
    )?;
    let pad = FRAMES_PER_STEP - frames.len();
    for j in 0..FRAMES_PER_STEP {
        let (f, real) = if j < pad {
            (filler, false)
        } else {
            (frames[j - pad], true)
        };
        step.audio_mel[j * N_MELS..(j + 1) * N_MELS].copy_from_slice(&f.frame.mel_q);
        step.onset[j] = u8::from(real && f.frame.onset_us.is_some());
        step.onset_strength[j] = f.frame.onset_strength;
    }
    Ok(())
}

/// What ends an episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Boundary {
    /// Enter: this episode is done, the next begins.
    Next,
    /// `q`: this episode is done, and so is the recording.
    Finish,
}

/// What [`Recorder::advance`] says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Progress {
    /// Still recording.
    Recording,
    /// A [`Boundary::Finish`] has been reached: call [`Recorder::finish`].
    Done,
}

/// Counters of a recording.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RecordStats {
    /// Episodes appended (this session).
    pub episodes: u64,
    /// Steps appended (this session).
    pub steps: u64,
    /// Episodes discarded because a sensor went stale in them.
    pub discarded: u64,
    /// Steps that could not be assembled.
    pub gaps: u64,
    /// Episodes the store held before this session (resumed or appended to).
    pub resumed: u64,
}

/// The recorder (time passed in, as for [`super::Controller`]).
pub struct Recorder {
    history: History,
    watchdog: WatchdogConfig,
    writer: Option<ReplayBufferWriter>,
    meta: EpisodeMeta,
    episode: Episode,
    pending: Option<StepData>,
    next_tick: Seconds,
    boundaries: VecDeque<(Seconds, Boundary)>,
    discard_on_gap: bool,
    stale_in_episode: bool,
    stats: RecordStats,
}

impl Recorder {
    /// A recorder writing to `writer`, first step at `t0`. `discard_on_gap`: a stale sensor
    /// throws the episode away (recording demonstrations) instead of just skipping the step
    /// (logging a run).
    pub fn new(
        writer: ReplayBufferWriter,
        n_points: usize,
        uses_audio: bool,
        watchdog: WatchdogConfig,
        meta: EpisodeMeta,
        t0: Seconds,
        discard_on_gap: bool,
    ) -> Self {
        let layout = ObservationLayout {
            n_obs: 1,
            audio_frames: FRAMES_PER_STEP,
            n_mels: N_MELS,
            n_points,
            uses_audio,
            state_input: avp_models::window::StateInput::Measured,
            step: CONTROL_PERIOD,
        };
        let resumed = writer.n_episodes() as u64;
        Self {
            history: History::new(layout),
            watchdog,
            writer: Some(writer),
            meta,
            episode: Episode::new(n_points),
            pending: None,
            next_tick: t0,
            boundaries: VecDeque::new(),
            discard_on_gap,
            stale_in_episode: false,
            stats: RecordStats {
                resumed,
                ..Default::default()
            },
        }
    }

    /// Takes in one sensor sample.
    pub fn observe(&mut self, sample: Sample) {
        self.history.push(sample);
    }

    /// A key press at host time `t`.
    pub fn mark(&mut self, t: Seconds, boundary: Boundary) {
        self.boundaries.push_back((t, boundary));
    }

    /// Assembles every step due by `now` and closes episodes at the marks passed.
    pub fn advance(&mut self, now: Seconds) -> Result<Progress, DatasetError> {
        while self.next_tick.0 + ASSEMBLY_DELAY.0 <= now.0 {
            let t = self.next_tick;
            if let Some(progress) = self.boundary_before(t)? {
                return Ok(progress);
            }
            self.record_step(t);
            self.next_tick = t + CONTROL_PERIOD;
        }
        Ok(Progress::Recording)
    }

    /// Closes the episode if a mark lies before step `t`.
    fn boundary_before(&mut self, t: Seconds) -> Result<Option<Progress>, DatasetError> {
        let Some(&(at, boundary)) = self.boundaries.front() else {
            return Ok(None);
        };
        if at.0 >= t.0 {
            return Ok(None);
        }
        self.boundaries.pop_front();
        self.close_episode()?;
        Ok((boundary == Boundary::Finish).then_some(Progress::Done))
    }

    fn record_step(&mut self, t: Seconds) {
        match assemble(&self.history, t, &self.watchdog) {
            Ok(step) => {
                if let Some(prev) = self.pending.take() {
                    self.push(&prev, &step.state);
                }
                self.pending = Some(step);
            }
            Err(gap) => {
                self.stats.gaps += 1;
                if self.discard_on_gap && !self.episode_is_empty() && !self.stale_in_episode {
                    tracing::warn!("episode discarded: {gap} (recording goes on in a new episode)");
                    self.stale_in_episode = true;
                } else {
                    tracing::debug!("step skipped: {gap}");
                }
                if self.discard_on_gap && self.stale_in_episode {
                    self.discard();
                }
            }
        }
    }

    fn episode_is_empty(&self) -> bool {
        self.episode.is_empty() && self.pending.is_none()
    }

    fn discard(&mut self) {
        if !self.episode_is_empty() {
            self.stats.discarded += 1;
        }
        self.episode = Episode::new(self.episode.n_points);
        self.pending = None;
        self.stale_in_episode = false;
    }

    fn push(&mut self, step: &StepData, action: &[f32; 10]) {
        let pushed = self.episode.push(&Step {
            point_cloud: &step.point_cloud,
            state: &step.state,
            action,
            audio_mel: &step.audio_mel,
            onset: &step.onset,
            onset_strength: &step.onset_strength,
        });
        if let Err(e) = pushed {
            tracing::warn!("step not recorded: {e}");
        }
    }

    /// Appends the current episode (if it has steps) and starts the next.
    fn close_episode(&mut self) -> Result<(), DatasetError> {
        if let Some(last) = self.pending.take() {
            let own = last.state;
            self.push(&last, &own);
        }
        let n_points = self.episode.n_points;
        let episode = std::mem::replace(&mut self.episode, Episode::new(n_points));
        self.stale_in_episode = false;
        if episode.is_empty() {
            return Ok(());
        }
        if let Some(w) = self.writer.as_mut() {
            w.append_episode(&episode, &self.meta)?;
            self.stats.episodes += 1;
            self.stats.steps += episode.len() as u64;
            tracing::info!(steps = episode.len(), "episode {} saved", w.n_episodes());
        }
        Ok(())
    }

    /// Ends the current episode now (keeping it) and publishes the store.
    pub fn finish(mut self) -> Result<(PathBuf, RecordStats), DatasetError> {
        self.close_episode()?;
        self.publish()
    }

    /// Interrupted: drops the unfinished episode, publishes the finished ones.
    pub fn abort(mut self) -> Result<(PathBuf, RecordStats), DatasetError> {
        self.discard();
        self.publish()
    }

    fn publish(mut self) -> Result<(PathBuf, RecordStats), DatasetError> {
        let writer = self.writer.take().ok_or(DatasetError::EmptyEpisode)?;
        let path = writer.finish()?;
        Ok((path, self.stats))
    }

    /// Counters so far.
    pub fn stats(&self) -> RecordStats {
        self.stats
    }

    /// Steps in the unfinished episode.
    pub fn current_steps(&self) -> usize {
        self.episode.len() + usize::from(self.pending.is_some())
    }

    /// Episodes in the store so far (resumed ones included).
    pub fn episodes_in_store(&self) -> usize {
        self.writer.as_ref().map_or(0, |w| w.n_episodes())
    }
}

/// A writer for `store`: a new store, the interrupted `store.partial` of an earlier session
/// (resumed, keeping its finished episodes), or with `append`, an existing store reopened.
pub fn open_writer(
    store: &std::path::Path,
    n_points: usize,
    append: bool,
) -> Result<ReplayBufferWriter, DatasetError> {
    let mut partial = store.as_os_str().to_owned();
    partial.push(".partial");
    let partial = PathBuf::from(partial);
    if partial.exists() {
        tracing::warn!(
            "{} exists: resuming that interrupted recording",
            partial.display()
        );
        return ReplayBufferWriter::resume(store);
    }
    if store.exists() {
        if !append {
            return Err(DatasetError::Exists(store.to_path_buf()));
        }
        // The writer appends to a partial store only: reopen the published one as such.
        avp_dataset::durable::rename(store, &partial).map_err(|e| DatasetError::Io {
            path: store.to_path_buf(),
            message: e.to_string(),
        })?;
        return ReplayBufferWriter::resume(store);
    }
    if let Some(parent) = store.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| DatasetError::Io {
            path: parent.to_path_buf(),
            message: e.to_string(),
        })?;
    }
    let writer = ReplayBufferWriter::create(store, n_points)?;
    Ok(writer)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::edge_link::{FrameRecord, TimedFrame};
    use crate::motion::Pose;
    use crate::run::observation::{TimedCloud, TimedState};
    use avp_dataset::ReplayBuffer;
    use avp_protocol::nuc_link::{ErrorFlags, RobotMode};
    use nalgebra::{UnitQuaternion, Vector3};

    fn feed(r: &mut Recorder, t: f64) {
        let us = (t * 1e6).round() as u64;
        r.observe(Sample::Robot(TimedState {
            t: Seconds(t),
            pose: Pose::new(
                Vector3::new(0.4 + t, 0.0, 0.3),
                UnitQuaternion::identity(),
                0.0,
            ),
            errors: ErrorFlags::NONE,
            mode: RobotMode::Idle,
        }));
        if us.is_multiple_of(10_000) {
            r.observe(Sample::Audio(TimedFrame {
                t_host_us: us,
                t_rx_us: us,
                frame: FrameRecord {
                    seq: (us / 10_000) as u32,
                    t_edge_us: us,
                    mel_q: [(us / 10_000 % 256) as u8; 64],
                    mel_db: [0.0; 64],
                    onset_strength: 0.0,
                    onset_us: None,
                    dsp_epoch: 0,
                },
            }));
        }
        if us.is_multiple_of(33_000) {
            r.observe(Sample::Cloud(TimedCloud {
                t: Seconds(t),
                points: vec![[0.5, 0.0, 0.1]; 4],
            }));
        }
    }

    #[test]
    fn episodes_end_at_the_marks_and_actions_are_the_next_pose() {
        let dir = tempfile::tempdir().unwrap();
        let store = dir.path().join("demo.zarr");
        let writer = open_writer(&store, 4, false).unwrap();
        let meta = EpisodeMeta {
            task: "pour".into(),
            container: "cup".into(),
            seed: 0,
            outcome: f64::NAN,
        };
        let mut r = Recorder::new(
            writer,
            4,
            true,
            WatchdogConfig::default(),
            meta,
            Seconds(0.2),
            true,
        );
        for ms in 0..=1600 {
            let t = f64::from(ms) * 1e-3;
            feed(&mut r, t);
            if ms == 755 {
                r.mark(Seconds(t), Boundary::Next);
            }
            if ms == 1320 {
                r.mark(Seconds(t), Boundary::Finish);
            }
            if r.advance(Seconds(t)).unwrap() == Progress::Done {
                break;
            }
        }
        let (path, stats) = r.finish().unwrap();
        assert_eq!(stats.episodes, 2);
        let buf = ReplayBuffer::open(&path).unwrap();
        // Steps at 0.2 … 0.7 s, then 0.8 … 1.3 s.
        assert_eq!(buf.episode_ends(), &[6, 12]);
        let state = buf.read_state(0..12).unwrap();
        let action = buf.read_action(0..12).unwrap();
        assert!((state[0] - 0.6).abs() < 1e-6);
        assert_eq!(action[0], state[10], "action = next measured pose");
        assert_eq!(action[50], state[50], "the last step of an episode rests");
        let mel = buf.read_audio_mel(0..1).unwrap();
        // Frames at 0.11 … 0.20 s for the step at 0.2 s.
        assert_eq!(mel[0], 11);
        assert_eq!(mel[9 * 64], 20);
    }
}
