//! `avp-hil probe`: does a policy's audio embedding hear the task's hidden state? A linear
//! read-out (ridge regression) from the frozen audio encoder's output to the decisive privileged
//! state — the air column when pouring, whether the door is latched for the cabinet — fitted on
//! the steps of some expert episodes and scored by R² on the steps of *other* episodes.
//!
//! Two sets of steps are scored: every step, and for pouring the steps *while liquid lands*
//! (the air column changes), the only time the sound carries the level: before the stream
//! starts and after it stops the cup is silent whatever its level.
//!
//! Beside the policy's embedding the same read-out is fitted on the input itself (the mean
//! log-Mel spectrum of the newest control step, 64 dB values) as a reference: a learned encoder
//! should keep at least what a linear map of its input gives.
//!
//! The audio windows are the policy's own ([`replay_observations`]: T frames
//! ending with the step's last wire frame), so the probe sees exactly what the policy sees.

use std::fmt;
use std::path::PathBuf;

use avp_models::audio_encoder::normalise_db;
use avp_models::policy::Policy;
use nalgebra::{DMatrix, DVector};
use tch::{nn::Module, Tensor};

use crate::actors::actor::ScriptedActor;
use crate::actors::policy_actor::replay_observations;
use crate::error::HilError;
use crate::eval::policy_eval::{load_policy, model_error, settings_for};
use crate::loops::episode::{run_episode, StepRecord};
use crate::loops::parallel::{default_threads, episode_seed, ordered_map};
use crate::sim::container::ContainerId;
use crate::sim::task::TaskKind;
use crate::sim::world::EpisodeSpec;

/// Ridge penalty, relative to the mean diagonal of XᵀX (keeps the fit defined when features
/// are collinear, as ReLU-and-LayerNorm embeddings often are).
const RIDGE: f64 = 1e-4;

/// Arguments of `avp-hil probe`.
#[derive(Debug, Clone, clap::Args)]
pub struct ProbeArgs {
    /// Checkpoint folder (or training output folder) whose audio encoder is probed.
    #[arg(long)]
    pub policy: PathBuf,
    /// Task: pour (target: air column) or cabinet (target: latched).
    #[arg(long, default_value = "pour")]
    pub task: TaskKind,
    /// Target container for pouring.
    #[arg(long, default_value = "i")]
    pub container: ContainerId,
    /// Expert episodes to fit on; as many again (the next seeds) are held out.
    #[arg(long, default_value_t = 20)]
    pub episodes: usize,
    /// Seed of the episodes (use one the policy was not trained on).
    #[arg(long, default_value_t = 200)]
    pub seed: u64,
    /// Worker threads for the simulation (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
}

/// A read-out's fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fit {
    /// R² on the episodes it was fitted on.
    pub r2_train: f64,
    /// R² on the held-out episodes.
    pub r2_heldout: f64,
    /// Steps fitted on and held out.
    pub train_steps: usize,
    pub heldout_steps: usize,
}

/// One row of the report: a set of features on a set of steps.
#[derive(Debug, Clone, PartialEq)]
pub struct ProbeRow {
    pub features: &'static str,
    pub steps: &'static str,
    pub fit: Fit,
}

/// What `avp-hil probe` measured.
#[derive(Debug, Clone, PartialEq)]
pub struct ProbeReport {
    pub task: TaskKind,
    /// Name of the target.
    pub target: &'static str,
    pub rows: Vec<ProbeRow>,
    /// Expert episodes fitted on (as many again held out).
    pub episodes: usize,
}

impl ProbeReport {
    /// The held-out R² of the policy's embedding on `steps`.
    pub fn heldout_r2(&self, steps: &str) -> Option<f64> {
        self.rows
            .iter()
            .find(|r| r.features == EMBEDDING && r.steps == steps)
            .map(|r| r.fit.r2_heldout)
    }
}

impl fmt::Display for ProbeReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "linear probe of {} ({}): fitted on {} expert episodes, scored on {} others",
            self.target, self.task, self.episodes, self.episodes
        )?;
        writeln!(
            f,
            "| features | steps | R² fitted | R² held out | steps fitted / held out |\n|---|---|---|---|---|"
        )?;
        for r in &self.rows {
            writeln!(
                f,
                "| {} | {} | {:.3} | {:.3} | {} / {} |",
                r.features,
                r.steps,
                r.fit.r2_train,
                r.fit.r2_heldout,
                r.fit.train_steps,
                r.fit.heldout_steps
            )?;
        }
        Ok(())
    }
}

/// The policy's frozen audio embedding, as the report names it.
pub const EMBEDDING: &str = "policy's audio embedding (frozen)";
/// Every step of the episodes.
pub const ALL_STEPS: &str = "all";
/// Pouring: the steps while liquid lands.
pub const POURING_STEPS: &str = "while pouring";

/// One probed step: the two feature vectors and the target.
struct Sample {
    embedding: Vec<f64>,
    spectrum: Vec<f64>,
    target: f64,
    /// The decisive state changed at this step (liquid landed, the door moved).
    changing: bool,
}

/// Runs the probe.
pub fn run(args: &ProbeArgs) -> Result<ProbeReport, HilError> {
    if args.episodes < 2 {
        return Err(HilError::BadInput("--episodes must be at least 2".into()));
    }
    let policy = load_policy(&args.policy, "cpu")?;
    if policy.net().audio.is_none() {
        return Err(HilError::BadInput(format!(
            "{}: a {} policy has no audio encoder to probe",
            args.policy.display(),
            policy.fusion()
        )));
    }
    let threads = args.threads.unwrap_or_else(default_threads).max(1);
    let specs: Vec<EpisodeSpec> = (0..2 * args.episodes)
        .map(|i| EpisodeSpec {
            task: args.task,
            container: args.container,
            seed: episode_seed(args.seed, i),
        })
        .collect();
    let n_points = policy.config().n_points;
    let mut episodes = Vec::with_capacity(specs.len());
    let simulate = |i: usize| run_episode(specs[i], ScriptedActor::Expert, n_points, true);
    ordered_map(
        specs.len(),
        threads,
        simulate,
        |_, r| -> Result<(), HilError> {
            episodes.push(r);
            Ok(())
        },
    )?;
    let mut sets = [Vec::new(), Vec::new()];
    for (i, r) in episodes.iter().enumerate() {
        let samples = probe_episode(&policy, r.spec, &r.steps)?;
        sets[usize::from(i >= args.episodes)].extend(samples);
    }
    let [train, heldout] = sets;
    let mut subsets = vec![(ALL_STEPS, train.iter().collect(), heldout.iter().collect())];
    if args.task == TaskKind::Pour {
        fn pouring(v: &[Sample]) -> Vec<&Sample> {
            v.iter().filter(|s| s.changing).collect()
        }
        subsets.push((POURING_STEPS, pouring(&train), pouring(&heldout)));
    }
    let features: [(&'static str, Feature); 2] = [
        (EMBEDDING, |s| &s.embedding),
        ("newest step's mean log-Mel (input)", |s| &s.spectrum),
    ];
    let mut rows = Vec::new();
    for (steps, train, heldout) in &subsets {
        for (name, f) in features {
            let w = ridge(train, &f)?;
            rows.push(ProbeRow {
                features: name,
                steps,
                fit: Fit {
                    r2_train: r_squared(train, &f, &w),
                    r2_heldout: r_squared(heldout, &f, &w),
                    train_steps: train.len(),
                    heldout_steps: heldout.len(),
                },
            });
        }
    }
    Ok(ProbeReport {
        task: args.task,
        target: target_name(args.task),
        rows,
        episodes: args.episodes,
    })
}

fn target_name(task: TaskKind) -> &'static str {
    match task {
        TaskKind::Pour => "the air column (cm)",
        TaskKind::Cabinet => "the latch (1 latched, 0 not)",
    }
}

/// A door angle at or below this (rad) is latched: a latched door rests within ~1.6e-3 rad of
/// flush against its seal, an unlatched one drifts open by 3° or more.
const LATCHED_RAD: f64 = 3e-3;

/// The probed value of a step: the air column in cm, or whether the door is latched (the
/// record keeps its angle).
fn target(task: TaskKind, trace: f64) -> f64 {
    match task {
        TaskKind::Pour => 100.0 * trace,
        TaskKind::Cabinet => f64::from(u8::from(trace <= LATCHED_RAD)),
    }
}

/// The samples of one recorded expert episode.
fn probe_episode(
    policy: &Policy,
    spec: EpisodeSpec,
    steps: &[StepRecord],
) -> Result<Vec<Sample>, HilError> {
    let observations =
        replay_observations(policy, settings_for(&spec, 1), steps).map_err(model_error)?;
    let shape = policy.observation_shape();
    let window = shape.audio_frames * shape.n_mels;
    let mut out = Vec::with_capacity(steps.len());
    let mut windows = Vec::with_capacity(steps.len() * window);
    let mut previous = steps.first().map_or(0.0, |s| s.trace);
    for (s, obs) in steps.iter().zip(&observations) {
        let changing = (s.trace - previous).abs() > 1e-6;
        previous = s.trace;
        // The newest observation step's window is the last one.
        windows.extend_from_slice(&obs.mel_db[obs.mel_db.len() - window..]);
        let spectrum = mean_spectrum(&s.audio.mel_q);
        out.push(Sample {
            embedding: Vec::new(),
            spectrum,
            target: target(spec.task, s.trace),
            changing,
        });
    }
    let embeddings = embed(policy, &windows, steps.len())?;
    for (sample, e) in out.iter_mut().zip(embeddings.chunks(policy.config().d)) {
        sample.embedding = e.iter().map(|&v| f64::from(v)).collect();
    }
    Ok(out)
}

/// The frozen audio encoder on `n` windows of dB values.
fn embed(policy: &Policy, windows_db: &[f32], n: usize) -> Result<Vec<f32>, HilError> {
    let shape = policy.observation_shape();
    let encoder = policy
        .net()
        .audio
        .as_ref()
        .ok_or_else(|| HilError::Runtime("no audio encoder".into()))?;
    let mel = Tensor::from_slice(windows_db).view([
        n as i64,
        shape.audio_frames as i64,
        shape.n_mels as i64,
    ]);
    let z = tch::no_grad(|| encoder.forward(&normalise_db(&mel)))
        .to_kind(tch::Kind::Float)
        .flatten(0, -1);
    Vec::<f32>::try_from(&z).map_err(|e| HilError::Runtime(e.to_string()))
}

/// The mean dB per mel band over a step's wire frames.
fn mean_spectrum(frames: &[[u8; avp_edge::N_MELS]]) -> Vec<f64> {
    (0..avp_edge::N_MELS)
        .map(|m| {
            frames
                .iter()
                .map(|f| f64::from(avp_models::audio_encoder::dequantise_db(f[m])))
                .sum::<f64>()
                / frames.len() as f64
        })
        .collect()
}

/// Ridge regression with an intercept: the weights (last one the intercept).
fn ridge(
    samples: &[&Sample],
    features: &dyn Fn(&Sample) -> &[f64],
) -> Result<DVector<f64>, HilError> {
    if samples.is_empty() {
        return Err(HilError::Runtime("probe: no steps to fit on".into()));
    }
    let x = design(samples, features);
    let y = DVector::from_iterator(samples.len(), samples.iter().map(|s| s.target));
    let xtx = x.transpose() * &x;
    let scale = xtx.trace() / xtx.nrows() as f64;
    let mut a = xtx;
    // The intercept is not penalised.
    for i in 0..a.nrows() - 1 {
        a[(i, i)] += RIDGE * scale;
    }
    a.cholesky()
        .map(|c| c.solve(&(x.transpose() * y)))
        .ok_or_else(|| {
            HilError::Runtime("probe: the read-out's normal equations are singular".into())
        })
}

/// Which features of a sample a read-out uses.
type Feature = fn(&Sample) -> &[f64];

/// The features with a column of ones appended.
fn design(samples: &[&Sample], features: &dyn Fn(&Sample) -> &[f64]) -> DMatrix<f64> {
    let d = samples.first().map_or(0, |s| features(s).len());
    DMatrix::from_fn(samples.len(), d + 1, |r, c| {
        features(samples[r]).get(c).copied().unwrap_or(1.0)
    })
}

/// 1 − SS_res / SS_tot of the read-out `w` on `samples` (NaN when the target is constant).
fn r_squared(samples: &[&Sample], features: &dyn Fn(&Sample) -> &[f64], w: &DVector<f64>) -> f64 {
    let predicted = design(samples, features) * w;
    let n = samples.len() as f64;
    let mean = samples.iter().map(|s| s.target).sum::<f64>() / n;
    let (res, tot) = samples
        .iter()
        .zip(predicted.iter())
        .fold((0.0, 0.0), |(res, tot), (s, p)| {
            (
                res + (s.target - p).powi(2),
                tot + (s.target - mean).powi(2),
            )
        });
    1.0 - res / tot
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(x: &[f64], target: f64) -> Sample {
        Sample {
            embedding: x.to_vec(),
            spectrum: Vec::new(),
            target,
            changing: true,
        }
    }

    #[test]
    fn the_read_out_recovers_a_linear_target_and_scores_noise_near_zero() {
        let mut r = crate::sim::rng::SimRng::new(5);
        let make = |r: &mut crate::sim::rng::SimRng, linear: bool| -> Vec<Sample> {
            (0..400)
                .map(|_| {
                    let x = [r.normal(), r.normal(), r.normal()];
                    let y = if linear {
                        2.0 * x[0] - x[2] + 0.5 + 0.1 * r.normal()
                    } else {
                        r.normal()
                    };
                    sample(&x, y)
                })
                .collect()
        };
        fn f(s: &Sample) -> &[f64] {
            &s.embedding
        }
        fn refs(v: &[Sample]) -> Vec<&Sample> {
            v.iter().collect()
        }
        let (train, test) = (make(&mut r, true), make(&mut r, true));
        let (train, test) = (refs(&train), refs(&test));
        let w = ridge(&train, &f).unwrap();
        assert!(r_squared(&test, &f, &w) > 0.99);
        assert!((w[3] - 0.5).abs() < 0.05, "intercept {}", w[3]);
        // An unrelated target: fitted R² is small, held-out R² about zero or below.
        let (train, test) = (make(&mut r, false), make(&mut r, false));
        let (train, test) = (refs(&train), refs(&test));
        let w = ridge(&train, &f).unwrap();
        assert!(r_squared(&train, &f, &w) < 0.05);
        assert!(r_squared(&test, &f, &w) < 0.02);
    }
}
