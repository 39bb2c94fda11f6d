//! The [`EpisodeTrace`] of a realtime episode (`avp-hil eval --realtime --plot DIR`), the same
//! picture as the virtual-time loop's: the bench samples the world at 10 Hz of episode time
//! (the decisive privileged state, the commanded pose — the last setpoint the emulated NUC
//! applied — and the measured pose), and `avp run`'s run log says what the host received and
//! did: every wire frame (`[log] frames = true`), its holds and its refused chunks.
//!
//! Run-log times are `avp run`'s host time. They are mapped onto episode time in two steps:
//! onto our host time by the clock offset (from the setpoints' stamps), then onto episode time
//! by the samples, each of which pairs our host time with the world's. The world's clock falls
//! behind the wall clock when the bench is descheduled (it drops lag rather than catch up in
//! a burst), so the latest sample before a time anchors it rather than the episode's start.
//!
//! Frames are placed by when they arrived, not by their stamps: the live microphone stamps hops
//! by its sample clock, which is the world's, and once the world has lagged the host reads
//! those stamps as old (a 60 s episode on a loaded 2-core box lost 1.1 s). A frame arrives as
//! soon as its window is complete, so its arrival on the episode's clock, less the window, is
//! when it began; the frames' own 10 ms grid does the rest ([`frame_grid`]).

use avp_host::figure::HOP_S;
use avp_host::run::log::{frame_grid, Record};
use avp_protocol::host_time;

use crate::eval::episode_trace::EpisodeTrace;
use crate::sim::pose::Pose;
use crate::sim::task::Privileged;
use crate::sim::world::EpisodeSpec;

/// Frames kept from before the episode's start (s): the audio history of its first observation.
const FRAMES_BEFORE_S: f64 = 1.0;
/// A frame is complete, and sent, this long after its first sample (s): the hops its window
/// spans.
const FRAME_DELAY_S: f64 = avp_edge::FRAME_LEN.div_ceil(avp_edge::HOP_LEN) as f64 * HOP_S;

/// A trace being recorded during a realtime episode.
pub struct TraceRecorder {
    trace: EpisodeTrace,
    /// (our host time µs, episode time s) of each sample.
    clock: Vec<(u64, f64)>,
}

impl TraceRecorder {
    /// An empty trace for `spec`.
    pub fn new(spec: &EpisodeSpec) -> Self {
        Self {
            trace: EpisodeTrace::new(spec),
            clock: Vec::new(),
        }
    }

    /// Records the world at episode time `t_s`, which is now.
    pub fn sample(&mut self, t_s: f64, commanded: &Pose, measured: &Pose, privileged: &Privileged) {
        self.clock.push((host_time::now_us(), t_s));
        self.trace.step(t_s, commanded, measured, privileged);
    }

    /// Episode time (s) of `avp run`'s host time `t` (s), given our host time minus its
    /// (`offset_us`).
    fn episode_s(&self, t: f64, offset_us: i64) -> f64 {
        let ours_us = t * 1e6 + offset_us as f64;
        let anchor = self
            .clock
            .iter()
            .rev()
            .find(|(us, _)| (*us as f64) <= ours_us)
            .or(self.clock.first());
        anchor.map_or(f64::NAN, |&(us, t_s)| t_s + (ours_us - us as f64) * 1e-6)
    }

    /// The trace, with the frames, holds and refused chunks of the run log `records` that
    /// fall within the episode (frames from [`FRAMES_BEFORE_S`] before it).
    pub fn finish(mut self, records: &[Record], offset_us: i64) -> EpisodeTrace {
        let end_s = self.trace.steps.last().map_or(0.0, |s| s.t_s);
        let within = |t: f64| (0.0..=end_s).contains(&t);
        let frames = records.iter().filter_map(|r| match r {
            Record::Frame(f) => Some(f),
            _ => None,
        });
        let (t0, grid) = frame_grid(frames, |f| self.episode_s(f.t, offset_us) - FRAME_DELAY_S);
        // The frames from FRAMES_BEFORE_S before the start to the end.
        let at = |t: f64| ((t - t0) / HOP_S).max(0.0);
        // (A microsecond of slack: a frame exactly at a bound is kept.)
        let last = ((at(end_s) + 1e-4).floor() as usize + 1).min(grid.len());
        let first = ((at(-FRAMES_BEFORE_S) - 1e-4).ceil() as usize).min(last);
        self.trace.frames_t0_s = t0 + first as f64 * HOP_S;
        self.trace.frames = grid[first..last].to_vec();
        for r in records {
            match r {
                Record::Hold { t, reason } => {
                    let t = self.episode_s(*t, offset_us);
                    if within(t) {
                        self.trace.holds.push((t, reason.clone()));
                    }
                }
                Record::Chunk {
                    t_obs,
                    accepted: false,
                    error,
                    ..
                } => {
                    let t = self.episode_s(*t_obs, offset_us);
                    if within(t) {
                        let why = error.clone().unwrap_or_default();
                        self.trace.refused.push((t, why));
                    }
                }
                _ => {}
            }
        }
        self.trace
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::container::ContainerId;
    use crate::sim::task::TaskKind;
    use crate::sim::world::World;
    use avp_host::run::log::{FrameLine, RunLog};

    #[test]
    fn run_log_times_land_on_the_episode_clock() {
        let spec = EpisodeSpec {
            task: TaskKind::Pour,
            container: ContainerId::I,
            seed: 3,
        };
        let mut world = World::new(spec, 32);
        let mut rec = TraceRecorder::new(&spec);
        let pose = world.measured_state();
        // Two samples 100 ms of episode time apart, but 300 ms of wall time (a stall).
        rec.clock = vec![(5_000_000, 0.0), (5_300_000, 0.1)];
        rec.trace.step(0.0, &pose, &pose, &world.privileged());
        rec.trace.step(0.1, &pose, &pose, &world.privileged());
        // avp run's clock is 2 s behind ours.
        let offset = 2_000_000;
        assert!((rec.episode_s(3.05, offset) - 0.05).abs() < 1e-9);
        assert!((rec.episode_s(3.31, offset) - 0.11).abs() < 1e-9);
        assert!(
            (rec.episode_s(2.5, offset) + 0.5).abs() < 1e-9,
            "before the start"
        );
        let frame = |seq: u32, frame_t: f64| {
            Record::Frame(FrameLine {
                t: frame_t + FRAME_DELAY_S,
                frame_t,
                seq,
                mel: vec![7; avp_edge::N_MELS],
            })
        };
        // Frames every 10 ms from 1.2 s before the start to its end.
        let mut records: Vec<Record> = (0..=130)
            .map(|k| frame(k, 1.8 + f64::from(k) * 0.01))
            .collect();
        records.extend([
            Record::Hold {
                t: 3.02,
                reason: "audio stale for 210 ms".into(),
            },
            Record::Chunk {
                t: 3.04,
                id: 7,
                t_obs: 3.01,
                latency_s: 0.03,
                late: false,
                accepted: false,
                dropped_stale: 0,
                error: Some("not finite".into()),
                actions: vec![[Some(3.11), None, None, None, None]],
            },
            Record::Hold {
                t: 9.0,
                reason: "stop".into(),
            },
        ]);
        // Through the run log's writer and reader, as the bench gets them.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("run.jsonl");
        let mut log = RunLog::create(&path).unwrap();
        for r in &records {
            log.record(r.clone());
        }
        drop(log);
        let read = avp_host::run::log::read(&path).unwrap();
        assert_eq!((read.records.len(), read.cut_off), (records.len(), None));
        let trace = rec.finish(&read.records, offset);
        assert_eq!(
            trace.frames.len(),
            111,
            "the frames from 1 s before the start"
        );
        assert!(
            (trace.frames_t0_s + 1.0).abs() < 1e-9,
            "{}",
            trace.frames_t0_s
        );
        assert_eq!(
            trace.holds.len(),
            1,
            "the stop after the episode is not its hold"
        );
        assert!((trace.holds[0].0 - 0.02).abs() < 1e-9);
        assert_eq!(trace.refused.len(), 1);
        assert!((trace.refused[0].0 - 0.01).abs() < 1e-9);
        assert_eq!(trace.refused[0].1, "not finite");
    }
}
