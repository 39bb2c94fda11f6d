//! Training: `avp train` (the diffusion policy, end to end) and the audio-encoder pre-training of
//! Section IV-A.
//!
//! Samples are Diffusion Policy's: every window of H steps that starts at most N_o − 1 steps before
//! an episode and ends at most N_a − 1 steps after it, padded by repeating the episode's edge
//! rows; the observation is the window's first N_o steps, the target its H actions. The audio
//! window of a step is the T frames that end with that step's last wire frame (frames before the
//! episode repeat its first frame): [`crate::window`] cuts it, as it does at run time.
//!
//! Each optimisation step draws its batch, diffusion steps and noise from a generator seeded by
//! (seed, step), and checkpoints hold the raw weights, EMA weights and AdamW moments, so a resumed
//! run continues exactly where the interrupted one was.
use std::collections::HashMap;
use std::io::IsTerminal;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use tch::{nn, nn::Module, Device, Tensor};

use crate::attention::Mlp2;
use crate::audio_encoder::{dequantise_db, AudioEncoder, DB_FLOOR};
use crate::checkpoint::{self, Manifest};
use crate::config::{FusionKind, PolicyConfig};
use crate::ddim::Ddim;
use crate::ema;
use crate::engine::Precision;
use crate::error::{CheckpointError, ModelError};
use crate::multi_tensor::{self, AdamWStep};
use crate::normaliser::LimitsNormaliser;
use crate::policy::{Observation, ObservationShape, Policy};
use crate::policy_net::{parameter_count, ObsTensors, PolicyNet};
use crate::rng::SplitMix64;
use crate::state_encoder::StateEncoder;
use crate::window::{ObservationWindow, WindowStep};
use avp_dataset::{ReplayBuffer, ACTION_DIM, FRAMES_PER_STEP, N_MELS};

/// A replay buffer held in memory, ready for sampling.
#[derive(Debug, Clone)]
pub struct TrainData {
    pub n_points: usize,
    pub point_cloud: Vec<f32>,
    /// Values per row of `state` (the policy's [`StateInput`]: measured, or measured and
    /// commanded).
    pub state_dim: usize,
    pub state: Vec<f32>,
    pub action: Vec<f32>,
    /// Quantised wire frames, steps × FRAMES_PER_STEP × N_MELS (empty when not loaded).
    pub audio_mel: Vec<u8>,
    pub episodes: Vec<Range<usize>>,
    pub fingerprint: String,
    pub path: String,
}

impl TrainData {
    /// Read whole stores, one after the other (a DAgger store beside the expert's, say).
    /// Audio is read only when `with_audio`. The fingerprint of several stores joins theirs.
    pub fn load(
        paths: &[PathBuf],
        cfg: &PolicyConfig,
        with_audio: bool,
    ) -> Result<Self, ModelError> {
        let (first, rest) = paths
            .split_first()
            .ok_or_else(|| ModelError::BadConfig("no replay buffer to train on".into()))?;
        let mut data = Self::load_one(first, cfg, with_audio)?;
        for path in rest {
            data.append(Self::load_one(path, cfg, with_audio)?);
        }
        Ok(data)
    }

    /// Appends `other`'s episodes after these.
    fn append(&mut self, other: Self) {
        let offset = self.n_steps();
        self.episodes.extend(
            other
                .episodes
                .into_iter()
                .map(|r| r.start + offset..r.end + offset),
        );
        self.point_cloud.extend(other.point_cloud);
        self.state.extend(other.state);
        self.action.extend(other.action);
        self.audio_mel.extend(other.audio_mel);
        self.fingerprint = format!("{}+{}", self.fingerprint, other.fingerprint);
        self.path = format!("{}, {}", self.path, other.path);
    }

    fn load_one(path: &Path, cfg: &PolicyConfig, with_audio: bool) -> Result<Self, ModelError> {
        let buf = ReplayBuffer::open(path)?;
        if buf.n_points() != cfg.n_points {
            return Err(ModelError::BadConfig(format!(
                "{} has {} points per cloud, configuration `{}` needs {}",
                path.display(),
                buf.n_points(),
                cfg.name,
                cfg.n_points
            )));
        }
        let input = cfg.state_input()?;
        if cfg.action_dim != ACTION_DIM || (with_audio && cfg.n_mels != N_MELS) {
            return Err(ModelError::BadConfig(
                "action/mel widths differ from the dataset layout".into(),
            ));
        }
        let rows = 0..buf.n_steps();
        let episodes: Vec<Range<usize>> = (0..buf.n_episodes())
            .filter_map(|i| buf.episode_range(i))
            .collect();
        let action = buf.read_action(rows.clone())?;
        let state = input.rows(&buf.read_state(rows.clone())?, &action, &episodes);
        Ok(Self {
            n_points: buf.n_points(),
            point_cloud: buf.read_point_cloud(rows.clone())?,
            state_dim: input.width(),
            state,
            action,
            audio_mel: if with_audio {
                buf.read_audio_mel(rows)?
            } else {
                Vec::new()
            },
            episodes,
            fingerprint: buf.fingerprint(),
            path: path.display().to_string(),
        })
    }

    pub fn n_steps(&self) -> usize {
        self.action.len() / ACTION_DIM
    }
}

/// Diffusion Policy's `SequenceSampler` index: (episode, window start relative to the episode).
/// Each window's observation is cut by [`ObservationWindow`], as at run time.
#[derive(Debug, Clone)]
pub struct SequenceSampler {
    windows: Vec<(usize, isize)>,
    horizon: usize,
    n_obs: usize,
    audio_frames: usize,
}

impl SequenceSampler {
    pub fn new(data: &TrainData, cfg: &PolicyConfig) -> Self {
        let pad_before = cfg.n_obs as isize - 1;
        let pad_after = cfg.n_action_exec as isize - 1;
        let mut windows = Vec::new();
        for (e, ep) in data.episodes.iter().enumerate() {
            let len = ep.len() as isize;
            for start in -pad_before..=(len - cfg.horizon as isize + pad_after) {
                windows.push((e, start));
            }
        }
        Self {
            windows,
            horizon: cfg.horizon,
            n_obs: cfg.n_obs,
            audio_frames: cfg.audio_frames,
        }
    }

    pub fn len(&self) -> usize {
        self.windows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.windows.is_empty()
    }

    /// The dataset row of window position `k` (edge rows repeat).
    fn row(data: &TrainData, episode: usize, start: isize, k: usize) -> usize {
        let ep = &data.episodes[episode];
        let offset = (start + k as isize).clamp(0, ep.len() as isize - 1) as usize;
        ep.start + offset
    }

    /// The observation window of `data`'s policy inputs.
    fn window(&self, data: &TrainData, with_audio: bool) -> ObservationWindow {
        ObservationWindow::new(ObservationShape {
            n_obs: self.n_obs,
            audio_frames: self.audio_frames,
            n_mels: N_MELS,
            n_points: data.n_points,
            state_dim: data.state_dim,
            uses_audio: with_audio,
        })
    }

    /// Appends the observation of window `(episode, start)` (its first N_o rows, audio in dB,
    /// states in robot units) to `out`.
    fn append_observation(
        window: &ObservationWindow,
        data: &TrainData,
        (episode, start): (usize, isize),
        out: &mut Observation,
    ) {
        let ep = &data.episodes[episode];
        let newest = ep.start as isize + start + window.shape().n_obs as isize - 1;
        let rows = window.steps(newest, ep.start..=ep.end.saturating_sub(1));
        let cloud = data.n_points * 3;
        let steps = rows.map(|r| WindowStep {
            state: &data.state[r * data.state_dim..(r + 1) * data.state_dim],
            point_cloud: &data.point_cloud[r * cloud..(r + 1) * cloud],
            newest_frame: r * FRAMES_PER_STEP + FRAMES_PER_STEP - 1,
        });
        let frame_db = |f: usize| {
            data.audio_mel[f * N_MELS..(f + 1) * N_MELS]
                .iter()
                .map(|&q| dequantise_db(q))
        };
        window.append(steps, ep.start * FRAMES_PER_STEP, frame_db, out);
    }

    /// The observation of window `pick` as the policy is handed one at run time
    /// ([`crate::policy::Policy::act`]): audio in dB, states in robot units.
    pub fn observation(&self, data: &TrainData, pick: usize, with_audio: bool) -> Observation {
        let window = self.window(data, with_audio);
        let mut out = Observation {
            mel_db: Vec::new(),
            point_cloud: Vec::new(),
            state: Vec::new(),
        };
        let w = self.windows[pick % self.windows.len()];
        Self::append_observation(&window, data, w, &mut out);
        out
    }

    /// Assemble a batch of windows on the CPU: (observation tensors, normalised actions (B, H, A)).
    pub fn batch(
        &self,
        data: &TrainData,
        picks: &[usize],
        state_norm: &LimitsNormaliser,
        action_norm: &LimitsNormaliser,
        with_audio: bool,
    ) -> (ObsTensors, Tensor) {
        let b = picks.len() as i64;
        let (n_obs, h) = (self.n_obs, self.horizon);
        let window = self.window(data, with_audio);
        let shape = *window.shape();
        let mut obs = Observation {
            mel_db: Vec::with_capacity(if with_audio {
                picks.len() * shape.mel_len()
            } else {
                0
            }),
            point_cloud: Vec::with_capacity(picks.len() * shape.points_len()),
            state: Vec::with_capacity(picks.len() * shape.state_len()),
        };
        let mut action = Vec::with_capacity(picks.len() * h * ACTION_DIM);
        for &pick in picks {
            let (e, start) = self.windows[pick % self.windows.len()];
            Self::append_observation(&window, data, (e, start), &mut obs);
            for k in 0..h {
                let r = Self::row(data, e, start, k);
                action.extend_from_slice(&data.action[r * ACTION_DIM..(r + 1) * ACTION_DIM]);
            }
        }
        let Observation {
            mut mel_db,
            point_cloud: points,
            mut state,
        } = obs;
        state_norm.normalise_slice(&mut state);
        // The encoder's fixed affine to [-1, 1] (see audio_encoder), in f64: the dB values are
        // exact, so this is the wire value's own.
        for v in &mut mel_db {
            *v = ((f64::from(*v) - DB_FLOOR / 2.0) / (-DB_FLOOR / 2.0)) as f32;
        }
        action_norm.normalise_slice(&mut action);
        let n = n_obs as i64;
        let obs = ObsTensors {
            mel: with_audio.then(|| {
                Tensor::from_slice(&mel_db).view([b, n, self.audio_frames as i64, N_MELS as i64])
            }),
            points: Tensor::from_slice(&points).view([b, n, data.n_points as i64, 3]),
            state: Tensor::from_slice(&state).view([b, n, data.state_dim as i64]),
        };
        (
            obs,
            Tensor::from_slice(&action).view([b, h as i64, ACTION_DIM as i64]),
        )
    }
}

/// AdamW (decoupled weight decay) as libtorch's fused kernel runs it
/// (`torch.optim.AdamW(fused=True)`), with its moments kept as named tensors so they can be saved.
pub struct AdamW {
    pub lr: f64,
    pub betas: (f64, f64),
    pub eps: f64,
    pub weight_decay: f64,
    names: Vec<String>,
    params: Vec<Tensor>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    t: u64,
}

impl AdamW {
    /// DP3's settings: lr 1e-4, betas (0.95, 0.999), weight decay 1e-6.
    pub fn new(vs: &nn::VarStore) -> Self {
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let m = vars.iter().map(|(_, p)| p.zeros_like()).collect();
        let v = vars.iter().map(|(_, p)| p.zeros_like()).collect();
        let (names, params) = vars.into_iter().unzip();
        Self {
            lr: 1e-4,
            betas: (0.95, 0.999),
            eps: 1e-8,
            weight_decay: 1e-6,
            names,
            params,
            m,
            v,
            t: 0,
        }
    }

    /// Drop the gradients (PyTorch's `zero_grad(set_to_none=True)`): back-propagation then
    /// writes fresh ones instead of zero-filling the old and adding into them.
    pub fn zero_grad(&mut self) -> Result<(), ModelError> {
        multi_tensor::clear_grads(&self.params)?;
        Ok(())
    }

    /// One update with learning rate `lr` of every parameter that has a gradient.
    pub fn step(&mut self, lr: f64) -> Result<(), ModelError> {
        self.t += 1;
        let step = AdamWStep {
            lr,
            betas: self.betas,
            eps: self.eps,
            weight_decay: self.weight_decay,
            step: self.t,
        };
        multi_tensor::fused_adamw(&self.params, &self.m, &self.v, step)?;
        Ok(())
    }

    /// Moments and step count as named tensors.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.names.len() + 1);
        for ((n, m), v) in self.names.iter().zip(&self.m).zip(&self.v) {
            out.push((format!("adam_m/{n}"), m.shallow_clone()));
            out.push((format!("adam_v/{n}"), v.shallow_clone()));
        }
        out.push(("adam_t".into(), Tensor::from_slice(&[self.t as i64])));
        out
    }

    pub fn load_state(
        &mut self,
        tensors: &HashMap<String, Tensor>,
        path: &Path,
    ) -> Result<(), CheckpointError> {
        let missing = |n: &str| CheckpointError::Mismatch {
            path: path.to_path_buf(),
            message: format!("training state lacks `{n}`"),
        };
        tch::no_grad(|| {
            for ((n, m), v) in self.names.iter().zip(&mut self.m).zip(&mut self.v) {
                let (km, kv) = (format!("adam_m/{n}"), format!("adam_v/{n}"));
                let sm = tensors.get(&km).ok_or_else(|| missing(&km))?;
                let sv = tensors.get(&kv).ok_or_else(|| missing(&kv))?;
                if sm.size() != m.size() || sv.size() != v.size() {
                    return Err(missing(&km));
                }
                m.copy_(sm);
                v.copy_(sv);
            }
            Ok(())
        })?;
        let t = tensors.get("adam_t").ok_or_else(|| missing("adam_t"))?;
        self.t = t.int64_value(&[0]).max(0) as u64;
        Ok(())
    }
}

/// diffusers' cosine schedule with linear warm-up.
pub fn learning_rate(base: f64, step: u64, warmup: u64, total: u64) -> f64 {
    if step < warmup {
        return base * (step + 1) as f64 / warmup.max(1) as f64;
    }
    let progress = (step - warmup) as f64 / (total.saturating_sub(warmup)).max(1) as f64;
    base * 0.5 * (1.0 + (std::f64::consts::PI * progress.min(1.0)).cos())
}

/// Everything `avp train` takes.
#[derive(Debug, Clone)]
pub struct TrainOptions {
    /// The replay buffers, read one after the other.
    pub data: Vec<PathBuf>,
    pub config: PolicyConfig,
    pub fusion: FusionKind,
    pub out: PathBuf,
    pub device: Device,
    pub steps: u64,
    pub seed: u64,
    pub resume: bool,
    pub batch_size: usize,
    pub lr: f64,
    pub warmup_steps: u64,
    pub checkpoint_every: u64,
    /// Audio (and proprioception) encoder weights from [`pretrain_audio`].
    pub audio_pretrained: Option<PathBuf>,
    /// A trained policy folder to start from (fine-tuning): its weights (f16 ones widened) and
    /// its normalisers, so the weights keep their meaning on data whose limits differ. The
    /// optimiser starts afresh, on this run's schedule.
    pub init_from: Option<PathBuf>,
    pub progress: bool,
    /// Stop (with a checkpoint) after this many steps of this invocation, e.g. to time-box a run;
    /// `--resume` continues it on the same schedule.
    pub stop_after: Option<u64>,
}

impl TrainOptions {
    /// Defaults for the given stores, configuration, fusion and output folder.
    pub fn new(
        data: Vec<PathBuf>,
        config: PolicyConfig,
        fusion: FusionKind,
        out: impl Into<PathBuf>,
    ) -> Self {
        Self {
            data,
            config,
            fusion,
            out: out.into(),
            device: Device::Cpu,
            steps: 3000,
            seed: 0,
            resume: false,
            batch_size: 64,
            lr: 1e-4,
            warmup_steps: 500,
            checkpoint_every: 500,
            audio_pretrained: None,
            init_from: None,
            progress: true,
            stop_after: None,
        }
    }
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct TrainReport {
    pub steps_done: u64,
    pub resumed_from: Option<u64>,
    pub final_loss: f64,
    pub samples_per_s: f64,
    pub policy_dir: PathBuf,
    pub parameters: i64,
}

fn progress_bar(total: u64, start: u64, enabled: bool) -> indicatif::ProgressBar {
    if !enabled {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(total);
    let style = indicatif::ProgressStyle::with_template(
        "{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} {msg} ETA {eta}",
    )
    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
    bar.set_style(style);
    bar.set_position(start);
    bar
}

/// Where a run stands: step, loss, learning rate and the time left at `per_step_s`.
fn progress_line(done: u64, total: u64, loss: f64, lr: f64, per_step_s: f64) -> String {
    let left = Duration::from_secs_f64(per_step_s * total.saturating_sub(done) as f64);
    format!(
        "step {done}/{total} loss {loss:.5} lr {lr:.2e} ETA {}",
        indicatif::HumanDuration(left)
    )
}

/// Per-step generator: the same (seed, step) always draws the same batch, t and noise.
fn step_rng(seed: u64, step: u64) -> SplitMix64 {
    let mut r = SplitMix64::new(seed ^ step.wrapping_mul(0xD1B5_4A32_D192_ED03));
    r.next_u64();
    r
}

/// One optimisation step's inputs: a batch of windows, its diffusion steps and noise.
#[derive(Debug)]
pub struct StepBatch {
    pub obs: ObsTensors,
    /// Normalised actions (B, H, A).
    pub action: Tensor,
    pub t: Vec<i64>,
    /// (B, H, A).
    pub noise: Tensor,
}

/// What every step's batch is drawn from: a step's batch depends on (seed, step) alone, so a
/// resumed run draws what an uninterrupted one would.
pub struct BatchSource<'a> {
    data: &'a TrainData,
    sampler: SequenceSampler,
    state_norm: LimitsNormaliser,
    action_norm: LimitsNormaliser,
    cfg: PolicyConfig,
    with_audio: bool,
    batch_size: usize,
    seed: u64,
}

impl<'a> BatchSource<'a> {
    /// Windows of `data` for `cfg`, with limits normalisers fitted on the whole of it.
    pub fn new(
        data: &'a TrainData,
        cfg: &PolicyConfig,
        with_audio: bool,
        batch_size: usize,
        seed: u64,
    ) -> Result<Self, ModelError> {
        let sampler = SequenceSampler::new(data, cfg);
        if sampler.is_empty() {
            return Err(ModelError::Training(format!(
                "{} has no episode long enough for a window",
                data.path
            )));
        }
        Ok(Self {
            data,
            sampler,
            state_norm: LimitsNormaliser::fit(&data.state, data.state_dim),
            action_norm: LimitsNormaliser::fit(&data.action, ACTION_DIM),
            cfg: cfg.clone(),
            with_audio,
            batch_size,
            seed,
        })
    }

    /// Normalise with these limits instead of the data's own (a fine-tuned policy keeps its
    /// starting point's).
    pub fn with_normalisers(mut self, state: LimitsNormaliser, action: LimitsNormaliser) -> Self {
        self.state_norm = state;
        self.action_norm = action;
        self
    }

    pub fn state_norm(&self) -> &LimitsNormaliser {
        &self.state_norm
    }

    pub fn action_norm(&self) -> &LimitsNormaliser {
        &self.action_norm
    }

    /// The batch of optimisation step `step`.
    pub fn batch(&self, step: u64) -> StepBatch {
        let (cfg, b) = (&self.cfg, self.batch_size);
        let mut r = step_rng(self.seed, step);
        let picks: Vec<usize> = (0..b).map(|_| r.below(self.sampler.len())).collect();
        let t = (0..b).map(|_| r.below(cfg.train_steps) as i64).collect();
        let noise = Tensor::from_slice(&r.normals(b * cfg.horizon * cfg.action_dim)).view([
            b as i64,
            cfg.horizon as i64,
            cfg.action_dim as i64,
        ]);
        let (obs, action) = self.sampler.batch(
            self.data,
            &picks,
            &self.state_norm,
            &self.action_norm,
            self.with_audio,
        );
        StepBatch {
            obs,
            action,
            t,
            noise,
        }
    }
}

/// Seconds one training step spent in each phase. On the CPU libtorch runs each op before it
/// returns, so the phases add up to the step; on CUDA they would time the launches only.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepTimes {
    /// Encoders, fusion, U-Net and loss (to its value).
    pub forward: f64,
    /// Clearing the gradients and back-propagation.
    pub backward: f64,
    pub optimiser: f64,
    pub ema: f64,
}

impl std::ops::AddAssign for StepTimes {
    fn add_assign(&mut self, o: Self) {
        self.forward += o.forward;
        self.backward += o.backward;
        self.optimiser += o.optimiser;
        self.ema += o.ema;
    }
}

/// Seconds since the last lap.
struct Laps(Instant);

impl Laps {
    fn lap(&mut self) -> f64 {
        let now = Instant::now();
        let s = now.duration_since(self.0).as_secs_f64();
        self.0 = now;
        s
    }
}

/// The model being trained: raw weights, EMA weights and optimiser.
pub struct Trainer {
    pub cfg: PolicyConfig,
    pub fusion: FusionKind,
    pub vs: nn::VarStore,
    pub net: PolicyNet,
    pub ema_vs: nn::VarStore,
    pub ema_net: PolicyNet,
    pub opt: AdamW,
    pub ddim: Ddim,
    pub step: u64,
    ema: ema::EmaPairs,
}

impl Trainer {
    /// Seeds libtorch's process-wide generator and initialises from it: the same `seed` gives
    /// the same weights as long as no other thread draws from that generator meanwhile.
    pub fn new(
        cfg: &PolicyConfig,
        fusion: FusionKind,
        device: Device,
        seed: u64,
    ) -> Result<Self, ModelError> {
        cfg.validate()?;
        tch::manual_seed(seed as i64);
        let vs = nn::VarStore::new(device);
        let net = PolicyNet::new(&vs.root(), cfg, fusion);
        let ema_vs = nn::VarStore::new(device);
        let ema_net = PolicyNet::new(&ema_vs.root(), cfg, fusion);
        ema::copy(&ema_vs, &vs)?;
        let ema = ema::EmaPairs::new(&ema_vs, &vs)?;
        let opt = AdamW::new(&vs);
        Ok(Self {
            cfg: cfg.clone(),
            fusion,
            vs,
            net,
            ema_vs,
            ema_net,
            opt,
            ddim: Ddim::new(cfg.train_steps, cfg.inference_steps),
            step: 0,
            ema,
        })
    }

    /// One optimisation step on `batch`; returns the loss.
    pub fn step_on(&mut self, batch: &StepBatch, lr: f64) -> Result<f64, ModelError> {
        Ok(self.timed_step_on(batch, lr)?.0)
    }

    /// [`step_on`](Self::step_on), also returning the time of each phase.
    pub fn timed_step_on(
        &mut self,
        batch: &StepBatch,
        lr: f64,
    ) -> Result<(f64, StepTimes), ModelError> {
        let mut laps = Laps(Instant::now());
        let device = self.vs.device();
        let loss = self.net.loss(
            &batch.obs.to_device(device),
            &batch.action.to_device(device),
            &self.ddim,
            &batch.t,
            &batch.noise.to_device(device),
        );
        let value = loss.double_value(&[]);
        if !value.is_finite() {
            return Err(ModelError::Training(format!(
                "loss became {value} at step {}",
                self.step
            )));
        }
        let forward = laps.lap();
        self.opt.zero_grad()?;
        loss.backward();
        let backward = laps.lap();
        self.opt.step(lr)?;
        let optimiser = laps.lap();
        self.ema.update(self.step)?;
        let ema = laps.lap();
        self.step += 1;
        Ok((
            value,
            StepTimes {
                forward,
                backward,
                optimiser,
                ema,
            },
        ))
    }

    fn train_state(&self) -> Vec<(String, Tensor)> {
        let mut out: Vec<(String, Tensor)> = self
            .vs
            .variables()
            .into_iter()
            .map(|(n, t)| (format!("model/{n}"), t))
            .collect();
        out.extend(self.opt.state());
        out
    }

    /// Restore from a training checkpoint folder.
    fn restore(&mut self, dir: &Path, manifest: &Manifest) -> Result<(), ModelError> {
        let weights = dir.join(checkpoint::WEIGHTS_FILE);
        let ema_tensors = checkpoint::read_tensors(&weights, Some(&manifest.weights_sha256))?;
        checkpoint::load_into(&self.ema_vs, &ema_tensors, &weights)?;
        let state_path = dir.join(checkpoint::TRAIN_STATE_FILE);
        let state = checkpoint::read_tensors(&state_path, None)?;
        let model: HashMap<String, Tensor> = state
            .iter()
            .filter_map(|(k, v)| {
                k.strip_prefix("model/")
                    .map(|n| (n.to_string(), v.shallow_clone()))
            })
            .collect();
        checkpoint::load_into(&self.vs, &model, &state_path)?;
        self.opt.load_state(&state, &state_path)?;
        self.step = manifest.step;
        Ok(())
    }

    /// Load pre-trained `audio.*` and `state.*` encoder weights into both stores.
    pub fn load_pretrained_encoders(&mut self, path: &Path) -> Result<usize, ModelError> {
        let tensors = checkpoint::read_tensors(path, None)?;
        let vars = self.vs.variables();
        let mut loaded = 0;
        tch::no_grad(|| {
            for (name, src) in &tensors {
                if !(name.starts_with("audio.") || name.starts_with("state.")) {
                    continue;
                }
                let var = vars.get(name).ok_or_else(|| CheckpointError::Mismatch {
                    path: path.to_path_buf(),
                    message: format!("`{name}` is not in the policy (a fusion without audio?)"),
                })?;
                if var.size() != src.size() {
                    return Err(CheckpointError::Mismatch {
                        path: path.to_path_buf(),
                        message: format!(
                            "`{name}` has shape {:?}, the policy needs {:?}",
                            src.size(),
                            var.size()
                        ),
                    });
                }
                var.shallow_clone().copy_(src);
                loaded += 1;
            }
            Ok(())
        })?;
        if loaded == 0 {
            return Err(CheckpointError::Mismatch {
                path: path.to_path_buf(),
                message: "no audio./state. tensors in the file".into(),
            }
            .into());
        }
        ema::copy(&self.ema_vs, &self.vs)?;
        Ok(loaded)
    }

    /// Start both stores from a trained policy folder's (EMA) weights; its manifest must be for
    /// this configuration and fusion.
    fn load_initial(&mut self, dir: &Path, manifest: &Manifest) -> Result<(), ModelError> {
        let weights = dir.join(checkpoint::WEIGHTS_FILE);
        let tensors = checkpoint::read_tensors(&weights, Some(&manifest.weights_sha256))?;
        checkpoint::load_into(&self.vs, &tensors, &weights)?;
        ema::copy(&self.ema_vs, &self.vs)?;
        Ok(())
    }
}

/// The manifest in `dir` (a checkpoint to resume, a policy to start from: `what`), refused
/// unless it is for this run's configuration (state input included) and fusion.
fn manifest_for_this_run(
    dir: &Path,
    what: &str,
    opts: &TrainOptions,
) -> Result<Manifest, ModelError> {
    let m = checkpoint::read_manifest(dir)?;
    if m.config != opts.config || m.fusion != opts.fusion {
        return Err(ModelError::Training(format!(
            "{}: {what} is for {} / {}, not {} / {}",
            dir.display(),
            m.config.name,
            m.fusion,
            opts.config.name,
            opts.fusion
        )));
    }
    Ok(m)
}

fn manifest_for(
    opts: &TrainOptions,
    data: &TrainData,
    action: &LimitsNormaliser,
    state: &LimitsNormaliser,
    step: u64,
    params: i64,
) -> Manifest {
    let mut m = Manifest::new(&opts.config, opts.fusion, action.clone(), state.clone());
    m.dataset_fingerprint = data.fingerprint.clone();
    m.dataset_path = data.path.clone();
    m.step = step;
    m.parameters = params;
    m.audio_pretrained = opts
        .audio_pretrained
        .as_ref()
        .map(|p| p.display().to_string());
    m.init_from = opts.init_from.as_ref().map(|p| p.display().to_string());
    m
}

/// `avp train`: train a policy on a replay buffer; the result is `OUT/policy/` (EMA weights),
/// with periodic checkpoints under `OUT/checkpoints/`.
pub fn train(opts: &TrainOptions) -> Result<TrainReport, ModelError> {
    let cfg = &opts.config;
    cfg.validate()?;
    crate::reuse_freed_memory();
    let with_audio = opts.fusion.uses_audio();
    let data = TrainData::load(&opts.data, cfg, with_audio)?;
    let mut source = BatchSource::new(&data, cfg, with_audio, opts.batch_size, opts.seed)?;
    let mut trainer = Trainer::new(cfg, opts.fusion, opts.device, opts.seed)?;
    trainer.opt.lr = opts.lr;
    if let Some(dir) = &opts.init_from {
        let m = manifest_for_this_run(dir, "the policy to start from", opts)?;
        trainer.load_initial(dir, &m)?;
        source = source.with_normalisers(m.state_normaliser, m.action_normaliser);
    }
    if let Some(p) = &opts.audio_pretrained {
        trainer.load_pretrained_encoders(p)?;
    }
    let (action_norm, state_norm) = (source.action_norm(), source.state_norm());
    let params = parameter_count(&trainer.vs);
    let mut resumed_from = None;
    if opts.resume {
        if let Some(dir) = checkpoint::latest_checkpoint(&opts.out) {
            let m = manifest_for_this_run(&dir, "checkpoint", opts)?;
            if m.dataset_fingerprint != data.fingerprint {
                return Err(ModelError::Training(format!(
                    "{}: checkpoint was trained on other data ({})",
                    dir.display(),
                    m.dataset_path
                )));
            }
            trainer.restore(&dir, &m)?;
            resumed_from = Some(m.step);
        }
    }
    std::fs::create_dir_all(checkpoint::checkpoints_dir(&opts.out)).map_err(|e| {
        CheckpointError::Io {
            path: opts.out.clone(),
            message: e.to_string(),
        }
    })?;
    let bar = progress_bar(opts.steps, trainer.step, opts.progress);
    // The bar draws nothing when stderr is not a terminal (a log file, a batch job): then each
    // checkpoint writes a line instead.
    let log_lines = opts.progress && !std::io::stderr().is_terminal();
    let warmup = opts.warmup_steps.min(opts.steps / 10);
    let started = Instant::now();
    let first_step = trainer.step;
    let mut last_loss = f64::NAN;
    let last = opts
        .steps
        .min(first_step.saturating_add(opts.stop_after.unwrap_or(u64::MAX)));
    for step in first_step..last {
        let lr = learning_rate(opts.lr, step, warmup, opts.steps);
        last_loss = trainer.step_on(&source.batch(step), lr)?;
        bar.set_message(format!("loss {last_loss:.4} lr {lr:.2e}"));
        bar.inc(1);
        let done = trainer.step;
        if done % opts.checkpoint_every.max(1) == 0 || done == last {
            let manifest = manifest_for(opts, &data, action_norm, state_norm, done, params);
            let dir = checkpoint::checkpoints_dir(&opts.out).join(format!("step_{done:08}"));
            checkpoint::save(
                &dir,
                &manifest,
                &trainer.ema_vs,
                &[(checkpoint::TRAIN_STATE_FILE, trainer.train_state())],
            )?;
            checkpoint::prune(&opts.out, 2);
            if log_lines {
                let per_step = started.elapsed().as_secs_f64() / (done - first_step) as f64;
                eprintln!(
                    "{}",
                    progress_line(done, opts.steps, last_loss, lr, per_step)
                );
            }
        }
    }
    bar.finish_and_clear();
    let elapsed = started.elapsed().as_secs_f64();
    let trained = trainer.step - first_step;
    let manifest = manifest_for(opts, &data, action_norm, state_norm, trainer.step, params);
    let policy_dir = opts.out.join("policy");
    checkpoint::save(&policy_dir, &manifest, &trainer.ema_vs, &[])?;
    Ok(TrainReport {
        steps_done: trained,
        resumed_from,
        final_loss: last_loss,
        samples_per_s: if elapsed > 0.0 {
            (trained as usize * opts.batch_size) as f64 / elapsed
        } else {
            0.0
        },
        policy_dir,
        parameters: params,
    })
}

/// Load the trained policy of a finished run for evaluation.
pub fn load_trained(
    out: &Path,
    device: Device,
    precision: Precision,
) -> Result<Policy, ModelError> {
    Policy::load_with(out.join("policy"), device, precision)
}

/// The audio/proprioception auto-encoder of Section IV-A: f_a and f_s encode a step's audio
/// window and state, a decoder reconstructs both from [x_a ‖ x_s].
pub struct AudioAutoencoder {
    pub audio: AudioEncoder,
    pub state: StateEncoder,
    pub decoder: Mlp2,
    frames: usize,
}

impl AudioAutoencoder {
    pub fn new(root: &nn::Path, cfg: &PolicyConfig) -> Self {
        Self {
            audio: AudioEncoder::new(&(root / "audio"), cfg),
            state: StateEncoder::new(&(root / "state"), cfg.state_dim, cfg.d),
            decoder: Mlp2::new(
                &(root / "decoder"),
                2 * cfg.d,
                256,
                cfg.audio_frames * cfg.n_mels + cfg.state_dim,
            ),
            frames: cfg.audio_frames,
        }
    }

    /// Reconstruction loss for mel (B, T, M) and state (B, S), both normalised.
    pub fn loss(&self, mel: &Tensor, state: &Tensor) -> Tensor {
        let b = mel.size()[0];
        let code = Tensor::cat(&[self.audio.forward(mel), self.state.forward(state)], -1);
        let rec = self.decoder.forward(&code);
        let n_mel = (self.frames * N_MELS) as i64;
        let mel_rec = rec.narrow(1, 0, n_mel);
        let state_rec = rec.narrow(1, n_mel, rec.size()[1] - n_mel);
        mel_rec.mse_loss(&mel.view([b, -1]), tch::Reduction::Mean)
            + state_rec.mse_loss(state, tch::Reduction::Mean)
    }
}

/// Options of the audio pre-training.
#[derive(Debug, Clone)]
pub struct PretrainOptions {
    pub data: Vec<PathBuf>,
    pub config: PolicyConfig,
    pub out_file: PathBuf,
    pub device: Device,
    pub steps: u64,
    pub seed: u64,
    pub batch_size: usize,
    pub progress: bool,
}

/// Pre-train the audio encoder jointly with the proprioception encoder by auto-encoding; writes
/// their weights (`audio.*`, `state.*`, `decoder.*`) to `out_file` (safetensors) and returns the
/// first and last losses.
pub fn pretrain_audio(opts: &PretrainOptions) -> Result<(f64, f64), ModelError> {
    let cfg = &opts.config;
    cfg.validate()?;
    crate::reuse_freed_memory();
    let data = TrainData::load(&opts.data, cfg, true)?;
    let state_norm = LimitsNormaliser::fit(&data.state, data.state_dim);
    let action_norm = LimitsNormaliser::fit(&data.action, ACTION_DIM);
    let mut one_step = cfg.clone();
    one_step.n_obs = 1;
    let sampler = SequenceSampler::new(&data, &one_step);
    tch::manual_seed(opts.seed as i64);
    let vs = nn::VarStore::new(opts.device);
    let ae = AudioAutoencoder::new(&vs.root(), cfg);
    let mut opt = AdamW::new(&vs);
    let bar = progress_bar(opts.steps, 0, opts.progress);
    let (mut first, mut last) = (f64::NAN, f64::NAN);
    for step in 0..opts.steps {
        let mut r = step_rng(opts.seed ^ 0xA0D10, step);
        let picks: Vec<usize> = (0..opts.batch_size)
            .map(|_| r.below(sampler.len().max(1)))
            .collect();
        let (obs, _) = sampler.batch(&data, &picks, &state_norm, &action_norm, true);
        let b = picks.len() as i64;
        let mel = obs
            .mel
            .as_ref()
            .map(|m| m.view([b, cfg.audio_frames as i64, N_MELS as i64]))
            .ok_or_else(|| ModelError::Training("no audio in batch".into()))?;
        let loss = ae.loss(
            &mel.to_device(opts.device),
            &obs.state
                .view([b, data.state_dim as i64])
                .to_device(opts.device),
        );
        let value = loss.double_value(&[]);
        if !value.is_finite() {
            return Err(ModelError::Training(format!(
                "pre-training loss became {value} at step {step}"
            )));
        }
        opt.zero_grad()?;
        loss.backward();
        opt.step(1e-3 * learning_rate(1.0, step, opts.steps / 20, opts.steps))?;
        if step == 0 {
            first = value;
        }
        last = value;
        bar.set_message(format!("loss {value:.4}"));
        bar.inc(1);
    }
    bar.finish_and_clear();
    if let Some(parent) = opts.out_file.parent() {
        std::fs::create_dir_all(parent).map_err(|e| CheckpointError::Io {
            path: parent.to_path_buf(),
            message: e.to_string(),
        })?;
    }
    checkpoint::write_weights(&vs, &opts.out_file)?;
    Ok((first, last))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// AdamW as PyTorch documents it (torch.optim.AdamW), in f64, for one flat parameter.
    struct Reference {
        p: Vec<f64>,
        m: Vec<f64>,
        v: Vec<f64>,
    }

    impl Reference {
        fn step(&mut self, g: &[f64], lr: f64, opt: &AdamW, t: i32) {
            let (b1, b2) = opt.betas;
            let moments = self.m.iter_mut().zip(&mut self.v);
            for ((p, (m, v)), g) in self.p.iter_mut().zip(moments).zip(g) {
                *p *= 1.0 - lr * opt.weight_decay;
                *m = b1 * *m + (1.0 - b1) * g;
                *v = b2 * *v + (1.0 - b2) * g * g;
                let m_hat = *m / (1.0 - b1.powi(t));
                let v_hat = *v / (1.0 - b2.powi(t));
                *p -= lr * m_hat / (v_hat.sqrt() + opt.eps);
            }
        }
    }

    fn values(t: &Tensor) -> Vec<f64> {
        Vec::<f64>::try_from(t.to_kind(tch::Kind::Double).flatten(0, -1)).unwrap()
    }

    fn assert_close(got: &[f64], want: &[f64], what: &str) {
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!(
                (g - w).abs() <= 1e-6 * w.abs().max(1e-3),
                "{what}[{i}]: {g} against {w}"
            );
        }
    }

    #[test]
    fn adamw_matches_the_textbook_update_and_skips_unused_parameters() {
        let vs = nn::VarStore::new(Device::Cpu);
        let w0 = [0.5f32, -1.0, 2.0, 0.125, -0.75, 3.0];
        let w = vs.root().var_copy("w", &Tensor::from_slice(&w0));
        let unused = vs
            .root()
            .var_copy("unused", &Tensor::from_slice(&[1.0f32, 2.0]));
        let mut opt = AdamW::new(&vs);
        opt.weight_decay = 0.1;
        let c = [1.0, -2.0, 0.5, 3.0, 1.5, -0.25];
        let mut reference = Reference {
            p: w0.iter().map(|&x| x as f64).collect(),
            m: vec![0.0; 6],
            v: vec![0.0; 6],
        };
        for t in 1..=6 {
            let lr = 0.01 * t as f64;
            opt.zero_grad().unwrap();
            // loss = Σ c·w² + Σ w: gradient 2·c·w + 1, from the reference's own weights.
            let loss = (&w * &w * Tensor::from_slice(&c).to_kind(tch::Kind::Float)).sum(None)
                + w.sum(None);
            loss.backward();
            let g: Vec<f64> = reference
                .p
                .iter()
                .zip(&c)
                .map(|(p, c)| 2.0 * c * p + 1.0)
                .collect();
            opt.step(lr).unwrap();
            reference.step(&g, lr, &opt, t);
            assert_close(&values(&w), &reference.p, &format!("w after step {t}"));
        }
        let state: HashMap<String, Tensor> = opt.state().into_iter().collect();
        assert_close(&values(&state["adam_m/w"]), &reference.m, "m");
        assert_close(&values(&state["adam_v/w"]), &reference.v, "v");
        assert_eq!(state["adam_t"].int64_value(&[0]), 6);
        assert_eq!(values(&unused), vec![1.0, 2.0]);
        assert_eq!(values(&state["adam_m/unused"]), vec![0.0, 0.0]);
        opt.zero_grad().unwrap();
        assert!(
            !w.grad().defined(),
            "zero_grad leaves no gradient to add into"
        );
    }

    #[test]
    fn adamw_matches_libtorchs_own_adamw_on_several_tensors() {
        use tch::nn::OptimizerConfig;
        // tch's nn::AdamW is libtorch's C++ torch::optim::AdamW, the per-tensor implementation.
        let shapes: [&[i64]; 3] = [&[4, 3], &[7], &[2, 2, 5]];
        tch::manual_seed(11);
        let init: Vec<Tensor> = shapes
            .iter()
            .map(|s| Tensor::randn(*s, (tch::Kind::Float, Device::Cpu)))
            .collect();
        let (ours_vs, theirs_vs) = (
            nn::VarStore::new(Device::Cpu),
            nn::VarStore::new(Device::Cpu),
        );
        let vars = |vs: &nn::VarStore| -> Vec<Tensor> {
            init.iter()
                .enumerate()
                .map(|(i, t)| vs.root().var_copy(&format!("p{i}"), t))
                .collect()
        };
        let (ours, theirs) = (vars(&ours_vs), vars(&theirs_vs));
        let mut opt = AdamW::new(&ours_vs);
        opt.weight_decay = 0.05;
        let mut reference = nn::AdamW {
            beta1: opt.betas.0,
            beta2: opt.betas.1,
            wd: opt.weight_decay,
            eps: opt.eps,
            amsgrad: false,
        }
        .build(&theirs_vs, 0.0)
        .unwrap();
        // A loss whose gradient changes with the weights: Σ sin(p)·p² per tensor.
        let loss = |ps: &[Tensor]| {
            let parts: Vec<Tensor> = ps.iter().map(|p| (p.sin() * p * p).sum(None)).collect();
            Tensor::stack(&parts, 0).sum(None)
        };
        for step in 0..20 {
            let lr = learning_rate(3e-2, step, 5, 20);
            opt.zero_grad().unwrap();
            loss(&ours).backward();
            opt.step(lr).unwrap();
            reference.set_lr(lr);
            reference.zero_grad();
            loss(&theirs).backward();
            reference.step();
        }
        for (i, (a, b)) in ours.iter().zip(&theirs).enumerate() {
            let (a, b) = (values(a), values(b));
            // Both moved far from the start (lr 3e-2 for 20 steps), and agree to f32 rounding.
            assert!(a
                .iter()
                .zip(&values(&init[i]))
                .any(|(x, y)| (x - y).abs() > 0.05));
            for (j, (x, y)) in a.iter().zip(&b).enumerate() {
                assert!(
                    (x - y).abs() <= 1e-5 * y.abs().max(1.0),
                    "p{i}[{j}]: {x} against {y}"
                );
            }
        }
    }

    #[test]
    fn progress_line_reports_step_loss_rate_and_time_left() {
        let line = progress_line(1000, 16_000, 0.001234, 2.5e-4, 0.2);
        assert_eq!(
            line,
            "step 1000/16000 loss 0.00123 lr 2.50e-4 ETA 50 minutes"
        );
        assert!(progress_line(16_000, 16_000, 0.0, 0.0, 0.2).ends_with("ETA 0 seconds"));
    }
}
