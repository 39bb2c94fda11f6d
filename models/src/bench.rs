//! `avp bench policy`: milliseconds per action chunk at batch 1 (encoders + fusion + all DDIM
//! steps, host observation in, robot-unit actions out) and training samples per second, on
//! random weights and inputs of the chosen configuration.
use std::time::Instant;

use serde::Serialize;
use tch::{nn, Device, Kind, Tensor};

use crate::checkpoint::Manifest;
use crate::config::{FusionKind, PolicyConfig};
use crate::error::ModelError;
use crate::fast_unet::{Engine, Precision};
use crate::normaliser::LimitsNormaliser;
use crate::policy::{Observation, Policy};
use crate::policy_net::{parameter_count, ObsTensors, PolicyNet};
use crate::train::Trainer;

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

/// CPU time of this process (user + system, all threads), ms.
pub fn process_cpu_ms() -> f64 {
    // SAFETY: getrusage only writes the struct we hand it.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut usage) } != 0 {
        return f64::NAN;
    }
    let ms = |t: libc::timeval| t.tv_sec as f64 * 1e3 + t.tv_usec as f64 / 1e3;
    ms(usage.ru_utime) + ms(usage.ru_stime)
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

fn train_throughput(opts: &BenchOptions) -> Result<f64, ModelError> {
    if opts.train_steps == 0 || opts.train_batch == 0 {
        return Ok(0.0);
    }
    let cfg = &opts.config;
    let mut trainer = Trainer::new(cfg, opts.fusion, opts.device, 1)?;
    let b = opts.train_batch as i64;
    let n = cfg.n_obs as i64;
    let obs = ObsTensors {
        mel: opts.fusion.uses_audio().then(|| {
            Tensor::randn(
                [b, n, cfg.audio_frames as i64, cfg.n_mels as i64],
                (Kind::Float, Device::Cpu),
            )
        }),
        points: Tensor::randn([b, n, cfg.n_points as i64, 3], (Kind::Float, Device::Cpu)),
        state: Tensor::randn([b, n, cfg.state_dim as i64], (Kind::Float, Device::Cpu)),
    };
    let action = Tensor::rand(
        [b, cfg.horizon as i64, cfg.action_dim as i64],
        (Kind::Float, Device::Cpu),
    ) * 2.0
        - 1.0;
    let noise = Tensor::randn(action.size(), (Kind::Float, Device::Cpu));
    let t: Vec<i64> = (0..b).map(|i| (i * 37) % cfg.train_steps as i64).collect();
    trainer.step_on(&obs, &action, &t, &noise, 1e-4)?;
    let start = Instant::now();
    for _ in 0..opts.train_steps {
        trainer.step_on(&obs, &action, &t, &noise, 1e-4)?;
    }
    Ok((opts.train_steps * opts.train_batch) as f64 / start.elapsed().as_secs_f64())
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
    let train_samples_per_s = train_throughput(opts)?;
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
        train_samples_per_s,
    })
}
