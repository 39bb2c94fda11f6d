//! The sensors of `avp run` and `avp record`, each on its own thread, delivering host-time
//! stamped [`Sample`]s into one channel: audio (the edge board on a serial device, a local
//! microphone through the firmware core, or a recorded episode), point clouds (a live
//! RealSense, a recorded episode, or the bench's simulator over [`super::cloud_stream`]),
//! and the robot-state conversion of [`crate::robot_link`] messages.
//!
//! Every point cloud goes through the same preprocessing ([`CloudPipeline`]): the extrinsics
//! into the base frame (for points in the camera frame), the workspace crop, and exact
//! farthest-point sampling to N points. A cloud that has exactly N points after the crop is
//! kept in its order; one with fewer is filled as the sampler does (repeating the first point).

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::Sender;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use avp_dataset::{DatasetError, ReplayBuffer, FRAMES_PER_STEP, N_MELS};
use avp_edge::firmware::{BoardInfo, Firmware};
use avp_protocol::edge_link::CostUnit;
use nalgebra::{Isometry3, Point3};

use super::cloud_stream::CloudClient;
use super::config::{AudioSource, CloudFrame, CloudSource, ConfigError, ReplaySource, RunConfig};
use super::observation::{Sample, TimedCloud, TimedState};
use crate::edge_link::{
    Discovery, EdgeEvent, EdgeLink, EdgeSession, FrameRecord, LinkError, LinkOptions, TimedFrame,
};
use crate::microphone::{Microphone, MicrophoneError};
use crate::motion::{Seconds, CONTROL_PERIOD};
use crate::point_cloud::{farthest_point_indices, Cloud, PointCloudError, WorkspaceBox};
use crate::robot_link::ReceivedState;
use avp_protocol::host_time;

/// What a source thread reports.
// Samples go by value through a channel at ~100 Hz; boxing the audio frame would allocate each.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq)]
pub enum SourceEvent {
    /// A sample.
    Sample(Sample),
    /// The source cannot go on (the run decides whether that ends it).
    Failed {
        /// Which source.
        source: &'static str,
        /// Why, one line.
        message: String,
    },
}

/// Why a source could not start.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// The configuration names something that does not exist or is not built in (exit 2).
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The edge link.
    #[error(transparent)]
    Edge(#[from] LinkError),
    /// The microphone.
    #[error(transparent)]
    Microphone(#[from] MicrophoneError),
    /// A replay buffer.
    #[error("{path}: {error}")]
    Dataset {
        /// The store.
        path: String,
        /// Why.
        error: DatasetError,
    },
    /// The RealSense camera.
    #[error("RealSense: {0}")]
    RealSense(String),
    /// A thread could not be started.
    #[error("cannot start a sensor thread: {0}")]
    Thread(String),
}

impl SourceError {
    /// Whether this is the user's to fix in the configuration (exit code 2).
    pub fn is_bad_input(&self) -> bool {
        matches!(
            self,
            SourceError::Config(_)
                | SourceError::Edge(LinkError::Open { .. } | LinkError::Discovery(_))
                | SourceError::Microphone(MicrophoneError::NoSuchDevice { .. })
                | SourceError::Dataset { .. }
        )
    }
}

/// Preprocessing of every point cloud.
#[derive(Debug, Clone, PartialEq)]
pub struct CloudPipeline {
    /// Frame of the incoming points → base frame (None: already in the base frame).
    pub to_base: Option<Isometry3<f32>>,
    /// Points outside are cropped.
    pub crop: WorkspaceBox,
    /// Points per output cloud.
    pub n_points: usize,
}

impl CloudPipeline {
    /// N points in the base frame from `points`.
    pub fn process(&self, points: &[[f32; 3]]) -> Result<Vec<[f32; 3]>, PointCloudError> {
        if self.n_points == 0 {
            return Err(PointCloudError::ZeroPoints);
        }
        let mut cloud = Cloud::with_capacity(points.len());
        for &p in points {
            let p = match &self.to_base {
                Some(iso) => {
                    let q = iso * Point3::from(p);
                    [q.x, q.y, q.z]
                }
                None => p,
            };
            if p.iter().all(|v| v.is_finite()) && self.crop.contains(p) {
                cloud.push(p);
            }
        }
        if cloud.is_empty() {
            return Err(PointCloudError::EmptyCloud);
        }
        if cloud.len() == self.n_points {
            return Ok((0..cloud.len()).map(|i| cloud.point(i)).collect());
        }
        Ok(cloud.gather(&farthest_point_indices(&cloud, self.n_points)))
    }
}

/// The robot state of a NUC message, on the host time base (None if its pose is not a pose).
pub fn robot_sample(received: &ReceivedState) -> Option<TimedState> {
    let pose = received.pose()?;
    Some(TimedState {
        t: Seconds::from_us(received.t_host_rx_us),
        pose,
        errors: received.state.errors,
        mode: received.state.mode,
    })
}

/// The running sensor threads (audio and point cloud); stopping or dropping ends them.
pub struct Sources {
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
    /// What the audio comes from, for reports.
    pub audio_name: String,
    /// What the clouds come from, for reports.
    pub cloud_name: String,
}

impl Sources {
    /// Starts the audio and point-cloud sources of `config`, delivering to `tx`; clouds are
    /// sampled to `n_points`.
    pub fn start(
        config: &RunConfig,
        n_points: usize,
        tx: Sender<SourceEvent>,
    ) -> Result<Self, SourceError> {
        let stop = Arc::new(AtomicBool::new(false));
        let mut sources = Self {
            stop: stop.clone(),
            threads: Vec::new(),
            audio_name: String::new(),
            cloud_name: String::new(),
        };
        let (name, audio) = start_audio(&config.audio.source, tx.clone(), stop.clone())?;
        sources.audio_name = name;
        sources.threads.extend(audio);
        let pipeline = CloudPipeline {
            to_base: None,
            crop: config.point_cloud.crop,
            n_points,
        };
        let (name, cloud) = start_cloud(config, pipeline, tx, stop)?;
        sources.cloud_name = name;
        sources.threads.push(cloud);
        Ok(sources)
    }

    /// Stops every thread and waits for them.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

impl Drop for Sources {
    fn drop(&mut self) {
        self.shutdown();
    }
}

fn spawn(name: &str, f: impl FnOnce() + Send + 'static) -> Result<JoinHandle<()>, SourceError> {
    std::thread::Builder::new()
        .name(name.into())
        .spawn(f)
        .map_err(|e| SourceError::Thread(e.to_string()))
}

fn start_audio(
    source: &AudioSource,
    tx: Sender<SourceEvent>,
    stop: Arc<AtomicBool>,
) -> Result<(String, Option<JoinHandle<()>>), SourceError> {
    match source {
        AudioSource::Serial { port } => {
            // `auto` finds the board by its USB identity, and finds it again if it comes back
            // under another name.
            let options = if port == "auto" {
                LinkOptions::auto(Discovery::Usb)?
            } else {
                LinkOptions::new(port)
            };
            let port = options.port.clone();
            let link = EdgeLink::open(options)?;
            let t = spawn("edge-forward", move || forward_edge(link, &tx, &stop))?;
            Ok((format!("edge {port}"), Some(t)))
        }
        AudioSource::Microphone { device } => {
            let (ready_tx, ready_rx) = std::sync::mpsc::channel();
            let device = device.clone();
            let t = spawn("microphone", move || {
                microphone(&device, ready_tx, &tx, &stop)
            })?;
            let name = ready_rx
                .recv()
                .map_err(|_| SourceError::Thread("microphone thread died".into()))??;
            Ok((format!("microphone {name}"), Some(t)))
        }
        AudioSource::Replay(r) => {
            let frames = replay_frames(r)?;
            let looping = r.looping;
            let t = spawn("audio-replay", move || {
                replay_audio(frames, looping, &tx, &stop)
            })?;
            Ok((format!("replay {}", r.store.display()), Some(t)))
        }
        AudioSource::None => Ok(("none".into(), None)),
    }
}

/// Forwards the link's new frames: `stats.frames` counts every frame received, so the newest
/// `frames − seen` of the ring are the ones not forwarded yet.
fn forward_edge(link: EdgeLink, tx: &Sender<SourceEvent>, stop: &AtomicBool) {
    let mut seen = {
        let s = link.state();
        s.stats.frames.saturating_sub(s.ring.len() as u64)
    };
    while !stop.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(5));
        let (fresh, mismatch) = {
            let s = link.state();
            let new = (s.stats.frames - seen).min(s.ring.len() as u64) as usize;
            seen = s.stats.frames;
            let all = s.ring.window_until(u64::MAX, s.ring.len());
            let fresh: Vec<TimedFrame> = all[all.len() - new..]
                .iter()
                .map(|f| (*f).clone())
                .collect();
            (fresh, s.version_mismatch)
        };
        if let Some(edge) = mismatch {
            let e = LinkError::Version {
                edge,
                host: avp_protocol::PROTOCOL_VERSION,
            };
            let _ = tx.send(SourceEvent::Failed {
                source: "audio",
                message: e.to_string(),
            });
            return;
        }
        for f in fresh {
            if tx.send(SourceEvent::Sample(Sample::Audio(f))).is_err() {
                return;
            }
        }
    }
}

/// The microphone through the firmware core in process: its "edge clock" is the host clock,
/// so frames need no mapping.
fn microphone(
    device: &str,
    ready: std::sync::mpsc::Sender<Result<String, SourceError>>,
    tx: &Sender<SourceEvent>,
    stop: &AtomicBool,
) {
    let mut mic = match Microphone::open(device) {
        Ok(m) => {
            let _ = ready.send(Ok(m.name.clone()));
            m
        }
        Err(e) => {
            let _ = ready.send(Err(e.into()));
            return;
        }
    };
    let mut core = Firmware::new(BoardInfo {
        board: "host-microphone",
        cost_unit: CostUnit::Cycles,
    });
    let mut session = EdgeSession::new();
    core.boot(host_time::now_us());
    while !stop.load(Ordering::Relaxed) {
        for hop in mic.hops(Duration::from_millis(20)) {
            let t_first = host_time::now_us().saturating_sub(avp_edge::HOP_US);
            core.audio_hop(&hop, t_first);
        }
        core.tick(host_time::now_us());
        while let Some(wire) = core.pop_tx() {
            let mut frames = Vec::new();
            session.feed(&wire, |e| {
                if let EdgeEvent::Frame(f) = e {
                    frames.push(f);
                }
            });
            for frame in frames {
                let timed = TimedFrame {
                    t_host_us: frame.t_edge_us,
                    t_rx_us: host_time::now_us(),
                    frame,
                };
                if tx.send(SourceEvent::Sample(Sample::Audio(timed))).is_err() {
                    return;
                }
            }
        }
    }
}

fn open_store(path: &Path) -> Result<ReplayBuffer, SourceError> {
    ReplayBuffer::open(path).map_err(|error| SourceError::Dataset {
        path: path.display().to_string(),
        error,
    })
}

fn dataset_err(path: &Path) -> impl Fn(DatasetError) -> SourceError + '_ {
    move |error| SourceError::Dataset {
        path: path.display().to_string(),
        error,
    }
}

/// The store of a replay source and the rows of its episode.
fn open_episode(r: &ReplaySource) -> Result<(ReplayBuffer, std::ops::Range<usize>), SourceError> {
    let store = open_store(&r.store)?;
    let rows = store
        .episode_range(r.episode)
        .ok_or_else(|| SourceError::Dataset {
            path: r.store.display().to_string(),
            error: DatasetError::Inconsistent(format!(
                "no episode {} (the store has {})",
                r.episode,
                store.n_episodes()
            )),
        })?;
    Ok((store, rows))
}

/// The wire frames of a recorded episode, in order, as frame records (times filled in later).
fn replay_frames(r: &ReplaySource) -> Result<Vec<FrameRecord>, SourceError> {
    let (store, rows) = open_episode(r)?;
    let err = dataset_err(&r.store);
    let mel = store.read_audio_mel(rows.clone()).map_err(&err)?;
    let onset = store.read_onset(rows.clone()).map_err(&err)?;
    let strength = store.read_onset_strength(rows).map_err(&err)?;
    let frames = mel
        .chunks_exact(N_MELS)
        .zip(onset.iter().zip(&strength))
        .enumerate()
        .map(|(k, (m, (&on, &s)))| {
            let mel_q: [u8; N_MELS] = m.try_into().expect("N_MELS values");
            FrameRecord {
                seq: k as u32,
                t_edge_us: 0,
                mel_q,
                mel_db: mel_q.map(avp_edge::quant::dequantise),
                onset_strength: s,
                onset_us: (on != 0).then_some(0),
                dsp_epoch: 0,
            }
        })
        .collect();
    Ok(frames)
}

/// Sleeps until host time `t_us`; false if stopped meanwhile.
fn sleep_until(t_us: u64, stop: &AtomicBool) -> bool {
    loop {
        if stop.load(Ordering::Relaxed) {
            return false;
        }
        let now = host_time::now_us();
        if now >= t_us {
            return true;
        }
        std::thread::sleep(Duration::from_micros((t_us - now).min(20_000)));
    }
}

/// Plays the frames at 10 ms each, stamped with the host time they are released at.
fn replay_audio(
    frames: Vec<FrameRecord>,
    looping: bool,
    tx: &Sender<SourceEvent>,
    stop: &AtomicBool,
) {
    let hop_us = (CONTROL_PERIOD.0 * 1e6) as u64 / FRAMES_PER_STEP as u64;
    let start = host_time::now_us();
    let mut k: u64 = 0;
    loop {
        for f in &frames {
            let t = start + k * hop_us;
            if !sleep_until(t, stop) {
                return;
            }
            let mut frame = f.clone();
            frame.seq = k as u32;
            frame.t_edge_us = t;
            frame.onset_us = f.onset_us.map(|_| t);
            let timed = TimedFrame {
                t_host_us: t,
                t_rx_us: t,
                frame,
            };
            if tx.send(SourceEvent::Sample(Sample::Audio(timed))).is_err() {
                return;
            }
            k += 1;
        }
        if !looping || frames.is_empty() {
            return;
        }
    }
}

fn start_cloud(
    config: &RunConfig,
    mut pipeline: CloudPipeline,
    tx: Sender<SourceEvent>,
    stop: Arc<AtomicBool>,
) -> Result<(String, JoinHandle<()>), SourceError> {
    match &config.point_cloud.source {
        CloudSource::Replay(r) => {
            let (clouds, n) = replay_clouds(r)?;
            let looping = r.looping;
            let t = spawn("cloud-replay", move || {
                replay_cloud(&clouds, n, looping, &pipeline, &tx, &stop)
            })?;
            Ok((format!("replay {}", r.store.display()), t))
        }
        CloudSource::Sim { address, frame } => {
            if *frame == CloudFrame::Camera {
                pipeline.to_base = Some(config.point_cloud.extrinsics);
            }
            let mut client = CloudClient::new(address.clone(), stop.clone());
            let t = spawn("cloud-sim", move || {
                while let Some(c) = client.next_cloud() {
                    let sent =
                        deliver_cloud(&pipeline, Seconds::from_us(c.t_host_us), &c.points, &tx);
                    if !sent {
                        return;
                    }
                }
            })?;
            Ok((format!("sim {address}"), t))
        }
        CloudSource::RealSense(rs) => {
            pipeline.to_base = Some(config.point_cloud.extrinsics);
            let t = super::realsense::start(rs, pipeline, tx, stop).map_err(|e| match e {
                super::realsense::RealSenseError::NotBuilt => SourceError::Config(
                    config.error("point_cloud.source", super::realsense::NOT_BUILT),
                ),
                other => SourceError::RealSense(other.to_string()),
            })?;
            Ok(("realsense".into(), t))
        }
    }
}

/// Preprocesses and sends one cloud; false once the receiver is gone. A cloud with nothing
/// in the workspace is dropped with a warning (the watchdog holds if that persists).
pub(crate) fn deliver_cloud(
    pipeline: &CloudPipeline,
    t: Seconds,
    points: &[[f32; 3]],
    tx: &Sender<SourceEvent>,
) -> bool {
    match pipeline.process(points) {
        Ok(points) => tx
            .send(SourceEvent::Sample(Sample::Cloud(TimedCloud { t, points })))
            .is_ok(),
        Err(e) => {
            tracing::warn!("point cloud dropped: {e}");
            true
        }
    }
}

/// The clouds of a recorded episode, flat, and their point count.
fn replay_clouds(r: &ReplaySource) -> Result<(Vec<f32>, usize), SourceError> {
    let (store, rows) = open_episode(r)?;
    let clouds = store
        .read_point_cloud(rows)
        .map_err(dataset_err(&r.store))?;
    Ok((clouds, store.n_points()))
}

/// Plays the clouds at the control rate, stamped with the host time they are released at.
fn replay_cloud(
    clouds: &[f32],
    n: usize,
    looping: bool,
    pipeline: &CloudPipeline,
    tx: &Sender<SourceEvent>,
    stop: &AtomicBool,
) {
    let period_us = (CONTROL_PERIOD.0 * 1e6) as u64;
    let start = host_time::now_us();
    let mut k: u64 = 0;
    let rows: Vec<Vec<[f32; 3]>> = clouds
        .chunks_exact((n * 3).max(1))
        .map(|row| row.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect())
        .collect();
    loop {
        for row in &rows {
            let t = start + k * period_us;
            if !sleep_until(t, stop) || !deliver_cloud(pipeline, Seconds::from_us(t), row, tx) {
                return;
            }
            k += 1;
        }
        if !looping || rows.is_empty() {
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pipeline_crops_and_samples_to_n() {
        let pipeline = CloudPipeline {
            to_base: Some(Isometry3::translation(0.0, 0.0, 1.0)),
            crop: WorkspaceBox {
                min: [0.0; 3],
                max: [1.0, 1.0, 1.5],
            },
            n_points: 3,
        };
        let pts: Vec<[f32; 3]> = (0..10).map(|i| [i as f32 * 0.1, 0.0, 0.0]).collect();
        let out = pipeline.process(&pts).unwrap();
        assert_eq!(out.len(), 3);
        assert!(out.iter().all(|p| p[2] == 1.0));
        assert_eq!(out[0], [0.0, 0.0, 1.0]);
        assert_eq!(out[1], [pts[9][0], 0.0, 1.0], "farthest from the first");
        let far = [[5.0, 5.0, 5.0]];
        assert_eq!(pipeline.process(&far), Err(PointCloudError::EmptyCloud));
        let exact = [[0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [0.3, 0.3, 0.3]];
        let none = CloudPipeline {
            to_base: None,
            ..pipeline
        };
        assert_eq!(
            none.process(&exact).unwrap(),
            exact.to_vec(),
            "N points keep their order"
        );
    }
}
