//! `avp bench policy`: milliseconds per action chunk at batch 1 (encoders + fusion + all DDIM
//! steps, host observation in, robot-unit actions out) and training samples per second, on
//! random weights and inputs of the chosen configuration.
use std::time::Instant;

use serde::Serialize;
use tch::{nn, Device, Kind, Tensor};

use crate::checkpoint::Manifest;
use crate::config::{FusionKind, PolicyConfig};
use crate::engine::{Engine, Precision};
use crate::error::ModelError;
use crate::normaliser::LimitsNormaliser;
use crate::policy::{Observation, Policy};
use crate::policy_net::{parameter_count, PolicyNet};
use crate::rng::SplitMix64;
use crate::train::{BatchSource, StepTimes, TrainData, Trainer};
use avp_dataset::{ACTION_DIM, FRAMES_PER_STEP, N_MELS};

#[derive(Debug, Clone)]
pub struct BenchOptions {
    pub config: PolicyConfig,
    pub fusion: FusionKind,
    pub device: Device,
    /// libtorch intra-op threads (None: libtorch's default).
    pub threads: Option<usize>,
    /// Sampling path (None: the fastest for the device).
    pub precision: Option<Precision>,
    /// Engine of a fast path (None: the faster for the configuration and device).
    pub engine: Option<Engine>,
    /// Timed chunks (after two warm-up chunks).
    pub iters: usize,
    /// Also time the f32 reference path and report the fast path's deviation from it.
    pub compare_reference: bool,
    /// Also time each stage of a native U-Net step (see [`BenchReport::unet_stages`]).
    pub profile: bool,
    /// Training batch size and timed optimisation steps (0 steps: skip training).
    pub train_batch: usize,
    pub train_steps: usize,
}

impl BenchOptions {
    pub fn new(config: PolicyConfig, fusion: FusionKind) -> Self {
        Self {
            config,
            fusion,
            device: Device::Cpu,
            threads: None,
            precision: None,
            engine: None,
            iters: 20,
            compare_reference: true,
            profile: false,
            train_batch: 16,
            train_steps: 3,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub config: String,
    pub fusion: String,
    pub device: String,
    pub threads: i32,
    pub precision: String,
    /// `native` or `libtorch` (absent on the reference path).
    pub engine: Option<String>,
    pub parameters: i64,
    pub chunks_timed: usize,
    pub ms_per_chunk_median: f64,
    pub ms_per_chunk_p90: f64,
    /// Process CPU time (all threads) per chunk, median: on a machine shared with other work this
    /// tracks what the wall time would be when idle (exactly so with one thread).
    pub cpu_ms_per_chunk_median: f64,
    /// Encoders + fusion alone (observation tensors → z), median ms: the rest of a chunk is the
    /// U-Net's DDIM steps.
    pub encode_ms_median: f64,
    /// Native engine with `profile`: each stage of one U-Net step on one thread with its weights
    /// hot in cache (median µs), in order; empty otherwise.
    pub unet_stages: Vec<StageTime>,
    /// The f32 reference path (the plain U-Net forward) on the same inputs.
    pub reference_ms_per_chunk_median: Option<f64>,
    /// Largest |fast − reference| over the chunk, normalised action units, same noise.
    pub max_abs_diff_vs_reference: Option<f64>,
    pub train_batch: usize,
    pub train_samples_per_s: f64,
    /// Where a training step's time goes (absent when training was not timed).
    pub train_ms_per_step: Option<TrainPhases>,
}

/// Mean milliseconds per training step, in total and by phase (see
/// [`crate::train::StepTimes`]); `batch` is assembling the step's batch on the CPU.
#[derive(Debug, Clone, Serialize)]
pub struct TrainPhases {
    pub total: f64,
    /// Process CPU time (all threads) per step: on a shared machine this tracks the idle wall
    /// time on one thread.
    pub cpu: f64,
    pub batch: f64,
    pub forward: f64,
    pub backward: f64,
    pub optimiser: f64,
    pub ema: f64,
    /// Minor page faults per step (not ms): memory the allocator had to take from the kernel
    /// again (see [`crate::reuse_freed_memory`]).
    pub page_faults: f64,
}

/// One stage of a native U-Net step.
#[derive(Debug, Clone, Serialize)]
pub struct StageTime {
    pub stage: String,
    pub us: f64,
}

impl BenchReport {
    /// One line of JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"))
    }
}

/// Median and 90th percentile (nearest rank) of `ms`.
pub fn percentiles(ms: &mut [f64]) -> (f64, f64) {
    if ms.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    ms.sort_by(|a, b| a.total_cmp(b));
    let rank = |q: f64| ms[(((q * ms.len() as f64).ceil() as usize).max(1) - 1).min(ms.len() - 1)];
    (rank(0.5), rank(0.9))
}

fn random_observation(policy: &Policy) -> Observation {
    let s = policy.observation_shape();
    let draw = |n: usize, scale: f64, offset: f64| -> Vec<f32> {
        let t = Tensor::randn([n as i64], (Kind::Float, Device::Cpu)) * scale + offset;
        Vec::<f32>::try_from(&t).unwrap_or_else(|_| vec![0.0; n])
    };
    Observation {
        mel_db: draw(s.mel_len(), 15.0, -60.0),
        point_cloud: draw(s.points_len(), 0.2, 0.3),
        state: draw(s.state_len(), 0.3, 0.0),
    }
}

/// This process's resource usage so far.
fn usage() -> Option<libc::rusage> {
    // SAFETY: getrusage only writes the struct we hand it.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    (unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut usage) } == 0).then_some(usage)
}

/// CPU time of this process (user + system, all threads), ms.
pub fn process_cpu_ms() -> f64 {
    let ms = |t: libc::timeval| t.tv_sec as f64 * 1e3 + t.tv_usec as f64 / 1e3;
    usage().map_or(f64::NAN, |u| ms(u.ru_utime) + ms(u.ru_stime))
}

/// Minor page faults of this process so far.
fn page_faults() -> f64 {
    usage().map_or(f64::NAN, |u| u.ru_minflt as f64)
}

/// Wall and CPU milliseconds of `iters` chunks (after two warm-up chunks).
fn time_chunks(
    policy: &Policy,
    obs: &Observation,
    iters: usize,
) -> Result<(Vec<f64>, Vec<f64>), ModelError> {
    for seed in 0..2 {
        policy.act(obs, seed)?;
    }
    let mut wall = Vec::with_capacity(iters);
    let mut cpu = Vec::with_capacity(iters);
    for seed in 0..iters as u64 {
        let (start, cpu0) = (Instant::now(), process_cpu_ms());
        policy.act(obs, seed)?;
        wall.push(start.elapsed().as_secs_f64() * 1e3);
        cpu.push(process_cpu_ms() - cpu0);
    }
    Ok((wall, cpu))
}

/// Median ms of the encoders + fusion alone.
fn time_encode(policy: &Policy, obs: &Observation, iters: usize) -> Result<f64, ModelError> {
    let inputs = policy.observation_tensors(obs)?;
    let mut ms: Vec<f64> = (0..iters.max(1) + 1)
        .map(|_| {
            let start = Instant::now();
            let _ = policy.encode(&inputs);
            start.elapsed().as_secs_f64() * 1e3
        })
        .skip(1)
        .collect();
    Ok(percentiles(&mut ms).0)
}

/// Per-stage µs of one native U-Net step (empty on other engines).
fn profile_stages(policy: &Policy, obs: &Observation) -> Result<Vec<StageTime>, ModelError> {
    let Some(unet) = policy.native_unet() else {
        return Ok(Vec::new());
    };
    let inputs = policy.observation_tensors(obs)?;
    let z = Vec::<f32>::try_from(&policy.encode(&inputs).flatten(0, -1))?;
    let noise = Vec::<f32>::try_from(&policy.noise(0).flatten(0, -1))?;
    Ok(unet
        .profile_stages(&z, &noise, 50)?
        .into_iter()
        .map(|(stage, us)| StageTime { stage, us })
        .collect())
}

fn max_deviation(
    policy: &mut Policy,
    obs: &Observation,
    fast: Precision,
    engine: Engine,
) -> Result<f64, ModelError> {
    let inputs = policy.observation_tensors(obs)?;
    let mut worst: f64 = 0.0;
    for seed in 0..2 {
        let noise = policy.noise(seed);
        policy.set_precision(Precision::Reference);
        let reference = policy.sample_normalised(&inputs, &noise);
        policy.set_engine(fast, engine)?;
        let x = policy.sample_normalised(&inputs, &noise);
        worst = worst.max((x - reference).abs().max().double_value(&[]));
    }
    Ok(worst)
}

/// Episodes of random steps shaped for `cfg`, held in memory: what the training figure draws
/// its batches from, as `avp train` does from a replay buffer.
fn synthetic_data(cfg: &PolicyConfig, episodes: usize, steps_per_episode: usize) -> TrainData {
    let steps = episodes * steps_per_episode;
    let mut r = SplitMix64::new(7);
    let mut uniform = |n: usize, lo: f64, hi: f64| -> Vec<f32> {
        (0..n)
            .map(|_| (lo + (hi - lo) * r.uniform()) as f32)
            .collect()
    };
    let point_cloud = uniform(steps * cfg.n_points * 3, -0.5, 0.5);
    let state = uniform(steps * cfg.state_dim, -1.0, 1.0);
    let action = uniform(steps * ACTION_DIM, -1.0, 1.0);
    let audio_mel = uniform(steps * FRAMES_PER_STEP * N_MELS, 0.0, 192.0)
        .into_iter()
        .map(|q| q as u8)
        .collect();
    TrainData {
        n_points: cfg.n_points,
        point_cloud,
        state_dim: cfg.state_dim,
        state,
        action,
        audio_mel,
        episodes: (0..episodes)
            .map(|e| e * steps_per_episode..(e + 1) * steps_per_episode)
            .collect(),
        fingerprint: String::new(),
        path: "(synthetic)".into(),
    }
}

/// Training steps as `avp train` runs them (batches assembled from an in-memory replay buffer,
/// the diffusion loss, AdamW, EMA), after one warm-up step.
fn train_throughput(opts: &BenchOptions) -> Result<Option<TrainBench>, ModelError> {
    if opts.train_steps == 0 || opts.train_batch == 0 {
        return Ok(None);
    }
    let cfg = &opts.config;
    crate::reuse_freed_memory();
    let data = synthetic_data(cfg, 4, 100);
    let source = BatchSource::new(&data, cfg, opts.fusion.uses_audio(), opts.train_batch, 1)?;
    let mut trainer = Trainer::new(cfg, opts.fusion, opts.device, 1)?;
    trainer.step_on(&source.batch(0), 1e-4)?;
    let steps = opts.train_steps as u64;
    let (mut total, mut batch_s) = (StepTimes::default(), 0.0);
    let (start, cpu0, faults0) = (Instant::now(), process_cpu_ms(), page_faults());
    for step in 1..steps + 1 {
        let assembling = Instant::now();
        let batch = source.batch(step);
        batch_s += assembling.elapsed().as_secs_f64();
        total += trainer.timed_step_on(&batch, 1e-4)?.1;
    }
    let elapsed = start.elapsed().as_secs_f64();
    let ms = |s: f64| s * 1e3 / steps as f64;
    Ok(Some(TrainBench {
        samples_per_s: (opts.train_steps * opts.train_batch) as f64 / elapsed,
        ms_per_step: TrainPhases {
            total: ms(elapsed),
            cpu: (process_cpu_ms() - cpu0) / steps as f64,
            batch: ms(batch_s),
            forward: ms(total.forward),
            backward: ms(total.backward),
            optimiser: ms(total.optimiser),
            ema: ms(total.ema),
            page_faults: (page_faults() - faults0) / steps as f64,
        },
    }))
}

struct TrainBench {
    samples_per_s: f64,
    ms_per_step: TrainPhases,
}

/// Run the benchmark.
pub fn bench_policy(opts: &BenchOptions) -> Result<BenchReport, ModelError> {
    opts.config.validate()?;
    if let Some(n) = opts.threads {
        crate::set_num_threads(n);
    }
    tch::manual_seed(0);
    let cfg = &opts.config;
    let precision = opts
        .precision
        .unwrap_or_else(|| Precision::fastest_for(opts.device));
    let vs = nn::VarStore::new(opts.device);
    let net = PolicyNet::new(&vs.root(), cfg, opts.fusion);
    let parameters = parameter_count(&vs);
    let unit = |d: usize| LimitsNormaliser {
        min: vec![-1.0; d],
        max: vec![1.0; d],
    };
    let manifest = Manifest::new(cfg, opts.fusion, unit(cfg.action_dim), unit(cfg.state_dim));
    let mut policy = Policy::from_parts(vs, net, manifest, precision);
    if let Some(engine) = opts.engine {
        policy.set_engine(precision, engine)?;
    }
    let engine = policy.engine();
    let obs = random_observation(&policy);
    let (mut wall, mut cpu) = time_chunks(&policy, &obs, opts.iters)?;
    let (median, p90) = percentiles(&mut wall);
    let (cpu_median, _) = percentiles(&mut cpu);
    let encode_ms_median = time_encode(&policy, &obs, opts.iters)?;
    let unet_stages = if opts.profile {
        profile_stages(&policy, &obs)?
    } else {
        Vec::new()
    };
    let (reference, deviation) = match engine.filter(|_| opts.compare_reference) {
        Some(engine) => {
            let deviation = max_deviation(&mut policy, &obs, precision, engine)?;
            policy.set_precision(Precision::Reference);
            let (m, _) =
                percentiles(&mut time_chunks(&policy, &obs, opts.iters.div_ceil(2).max(1))?.0);
            (Some(m), Some(deviation))
        }
        None => (None, None),
    };
    drop(policy);
    let train = train_throughput(opts)?;
    Ok(BenchReport {
        config: cfg.name.clone(),
        fusion: opts.fusion.name().into(),
        device: format!("{:?}", opts.device),
        threads: tch::get_num_threads(),
        precision: precision.name().into(),
        engine: engine.map(|e| e.name().into()),
        parameters,
        chunks_timed: opts.iters,
        ms_per_chunk_median: median,
        ms_per_chunk_p90: p90,
        cpu_ms_per_chunk_median: cpu_median,
        encode_ms_median,
        unet_stages,
        reference_ms_per_chunk_median: reference,
        max_abs_diff_vs_reference: deviation,
        train_batch: opts.train_batch,
        train_samples_per_s: train.as_ref().map_or(0.0, |t| t.samples_per_s),
        train_ms_per_step: train.map(|t| t.ms_per_step),
    })
}
