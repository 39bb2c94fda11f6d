//! The audio-only diagnostic controllers: every decision comes from the wire's audio features.
//! Pouring: tilt until the stream is heard, keep tilting slowly, track the air column's
//! resonance and stop when it says the container is full (assuming the training cup's radius
//! for the end correction). Cabinet: push slowly until the latch's click is heard.

use nalgebra::Vector3;

use crate::actors::actor::{approach, Actor};
use crate::actors::expert::approach_vec;
use crate::actors::primitives::{
    ending_step, lip_and_tilt, lip_path, pour_point, pour_target, CabinetBelief, Ending, OpenClose,
    PUSH_LIMIT,
};
use crate::sim::acoustics::air_column_for_hz;
use crate::sim::audio_features::{
    band_level_db, band_rise_db, high_band_rise_db, mean_db, quarter_wave_fundamental,
};
use crate::sim::container::ContainerId;
use crate::sim::pose::Pose;
use crate::sim::pouring::{onset_tilt, source, CUP_NOMINAL};
use crate::sim::rng::SimRng;
use crate::sim::task::Privileged;
use crate::sim::world::{Observation, StepAudio};

const DT: f64 = 0.1;

/// Air column (m) the audio-only pourer aims at.
pub const AUDIO_TARGET_AIR: f64 = 0.010;
/// Rise over the quiet baseline (dB) that counts as "the stream is running".
const STREAM_DB: f32 = 8.0;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Approach(usize),
    PreTilt,
    Search,
    Pour,
    Stop(usize),
    Retract(usize),
    Done,
}

/// Pouring by ear.
pub struct PourAudio {
    approach_steps: usize,
    search_rate: f64,
    pour_rate: f64,
    phase: Phase,
    lip_from: Vector3<f64>,
    lip: Vector3<f64>,
    target_lip: Vector3<f64>,
    tilt: f64,
    baseline: Vec<f32>,
    heard: usize,
    /// (time, air column estimate) of recent steps.
    estimates: Vec<(f64, f64)>,
}

impl PourAudio {
    /// An audio-only pourer with timing jitter from `seed`.
    pub fn new(seed: u64) -> Self {
        let mut r = SimRng::fork(seed, 300);
        Self {
            approach_steps: r.range(14.0, 18.0) as usize,
            search_rate: r.range(3.0, 4.0f64).to_radians() * DT,
            pour_rate: r.range(1.3, 1.7f64).to_radians() * DT,
            phase: Phase::Approach(0),
            lip_from: Vector3::zeros(),
            lip: Vector3::zeros(),
            target_lip: Vector3::zeros(),
            tilt: 0.0,
            baseline: Vec::new(),
            heard: 0,
            estimates: Vec::new(),
        }
    }

    fn loudness(audio: &StepAudio) -> f32 {
        band_level_db(&mean_db(&audio.mel_q), 400.0, 6000.0)
    }

    fn baseline_db(&self) -> f32 {
        if self.baseline.is_empty() {
            return -80.0;
        }
        self.baseline.iter().sum::<f32>() / self.baseline.len() as f32
    }

    /// Air column heard in this step, if the resonance stands out (training-cup radius).
    fn hear_air_column(audio: &StepAudio) -> Option<f64> {
        let spec = mean_db(&audio.mel_q);
        let f = quarter_wave_fundamental(&spec, 450.0, 4500.0, 4.0)?;
        Some(air_column_for_hz(f, ContainerId::I.spec().r_top))
    }

    /// The tracked air column: the median of the last five estimates (a splash or a harmonic
    /// now and then does not move it), and its trend (m/s) over about a second.
    fn smoothed(&self) -> Option<(f64, f64)> {
        let median_at = |end: usize| -> Option<(f64, f64)> {
            if end < 5 {
                return None;
            }
            let mut w: Vec<f64> = self.estimates[end - 5..end].iter().map(|e| e.1).collect();
            w.sort_by(f64::total_cmp);
            Some((self.estimates[end - 1].0, w[2]))
        };
        let n = self.estimates.len();
        let (t1, l1) = median_at(n)?;
        let slope =
            median_at(n.saturating_sub(8)).map_or(0.0, |(t0, l0)| (l1 - l0) / (t1 - t0).max(1e-3));
        Some((l1, slope))
    }

    fn pour_step(&mut self, obs: &Observation) {
        let loud = Self::loudness(&obs.audio) - self.baseline_db();
        // Keep the stream at a steady loudness: tilt on while it fades as the source empties.
        let gain = ((STREAM_DB + 10.0 - loud) / 6.0 + 1.0).clamp(0.0, 2.0) as f64;
        self.tilt += self.pour_rate * gain;
        let heard = Self::hear_air_column(&obs.audio);
        tracing::debug!(step = obs.step, loud, heard = ?heard, tilt = self.tilt.to_degrees(), "audio-only pour");
        if let Some(l) = heard {
            self.estimates.push((obs.time_s, l));
        }
        if let Some((l, slope)) = self.smoothed() {
            let lead = (-slope).max(0.0) * 0.35;
            if l - lead <= AUDIO_TARGET_AIR {
                self.phase = Phase::Stop(0);
            }
        }
        if self.tilt > 2.4 || obs.time_s > 45.0 {
            self.phase = Phase::Stop(0);
        }
    }
}

impl Actor for PourAudio {
    fn name(&self) -> &'static str {
        "audio-only"
    }

    fn act(&mut self, obs: &Observation, _privileged: &Privileged) -> Pose {
        if obs.step == 0 {
            self.lip_from = lip_and_tilt(&obs.state).0;
            self.lip = self.lip_from;
            // No vision: the training cup's nominal place and the tallest rim of any cup.
            self.target_lip = pour_point(CUP_NOMINAL, 0.12);
        }
        let start_tilt = onset_tilt(source::VOLUME_RANGE.1) - 2f64.to_radians();
        match self.phase {
            Phase::Approach(k) => {
                self.baseline.push(Self::loudness(&obs.audio));
                self.lip = lip_path(self.lip_from, self.target_lip, k + 1, self.approach_steps);
                self.phase = if k + 1 >= self.approach_steps {
                    Phase::PreTilt
                } else {
                    Phase::Approach(k + 1)
                };
            }
            Phase::PreTilt => {
                self.tilt = approach(self.tilt, start_tilt, 4.0 * self.search_rate);
                if (self.tilt - start_tilt).abs() < 1e-9 {
                    self.phase = Phase::Search;
                }
            }
            Phase::Search => {
                let loud = Self::loudness(&obs.audio) - self.baseline_db();
                self.heard = if loud > STREAM_DB { self.heard + 1 } else { 0 };
                if self.heard >= 2 {
                    self.phase = Phase::Pour;
                } else {
                    self.tilt += self.search_rate;
                }
                if self.tilt > 2.4 {
                    self.phase = Phase::Stop(0);
                }
            }
            Phase::Pour => self.pour_step(obs),
            Phase::Stop(k) => {
                if k == 0 {
                    self.tilt = (self.tilt - 25f64.to_radians()).max(0.0);
                }
                self.phase = if k >= 8 {
                    Phase::Retract(0)
                } else {
                    Phase::Stop(k + 1)
                };
            }
            Phase::Retract(k) => {
                self.tilt = approach(self.tilt, 0.0, 6.0 * self.search_rate);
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

/// Mean rise (dB) above 2.5 kHz that marks a latch click, and by how much it must exceed the
/// rise below 1 kHz.
pub const CLICK_RISE_DB: f32 = 12.0;
pub const CLICK_TILT_DB: f32 = 8.0;

/// True when a frame of the step (or its first frame against `previous`, the last frame of the
/// step before) rises sharply above 2.5 kHz: a latch's click. The onset flag of the edge front end
/// comes a frame or two after the rise (its peak picking), so the rise itself is the cue.
pub fn heard_click(audio: &StepAudio, previous: Option<&[u8; avp_edge::N_MELS]>) -> bool {
    let mut frames: Vec<[u8; avp_edge::N_MELS]> = previous.into_iter().copied().collect();
    frames.extend_from_slice(&audio.mel_q);
    (1..frames.len()).any(|j| {
        let high = high_band_rise_db(&frames, j, 2500.0);
        // A bump or a knock rises everywhere; a click mostly at the top.
        high > CLICK_RISE_DB && high - band_rise_db(&frames, j, 0.0, 1000.0) > CLICK_TILT_DB
    })
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum CabinetPhase {
    Stroke,
    Push,
    End(Ending),
}

/// Cabinet by ear: the blind controller's belief and motions, but the push stops at the click.
pub struct CabinetAudio {
    stroke: OpenClose,
    slow: f64,
    belief: Option<CabinetBelief>,
    push_theta: f64,
    phase: CabinetPhase,
    anchor: Pose,
    last_frame: Option<[u8; avp_edge::N_MELS]>,
}

impl CabinetAudio {
    /// An audio-only closer with jitter from `seed`.
    pub fn new(seed: u64) -> Self {
        let mut r = SimRng::fork(seed, 301);
        let open_to = r.range(55.0, 75.0f64).to_radians();
        let fast = r.range(20.0, 30.0f64).to_radians() * DT;
        let slow = r.range(3.0, 5.0f64).to_radians() * DT;
        let dwell = r.range(3.0, 8.0) as usize;
        Self {
            stroke: OpenClose::new(open_to, fast, dwell),
            slow,
            belief: None,
            push_theta: 0.0,
            phase: CabinetPhase::Stroke,
            anchor: Pose::from_vec10(&[0.0; 10]),
            last_frame: None,
        }
    }
}

impl Actor for CabinetAudio {
    fn name(&self) -> &'static str {
        "audio-only"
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
                    self.last_frame = obs.audio.mel_q.last().copied();
                }
                target
            }
            CabinetPhase::Push => {
                tracing::debug!(
                    step = obs.step,
                    onsets = ?obs.audio.onset,
                    rise = ?(1..10).map(|j| high_band_rise_db(&obs.audio.mel_q, j, 2500.0) as i32).collect::<Vec<_>>(),
                    "audio-only push"
                );
                let click = heard_click(&obs.audio, self.last_frame.as_ref());
                self.last_frame = obs.audio.mel_q.last().copied();
                if click || self.push_theta < PUSH_LIMIT {
                    self.anchor = measured;
                    self.phase = CabinetPhase::End(Ending::Relieve(0));
                    return measured;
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
