//! The inference API the host runs: load a checkpoint, hand it an observation history, get an
//! action chunk in robot units.
//!
//! ```no_run
//! use avp_models::policy::{Observation, Policy};
//! # fn main() -> Result<(), avp_models::ModelError> {
//! let policy = Policy::load("runs/pour/policy", avp_models::policy::parse_device("cpu")?)?;
//! let shape = policy.observation_shape();
//! let obs = Observation {
//!     mel_db: vec![-60.0; shape.mel_len()],      // N_o × T × M, dB, oldest step first
//!     point_cloud: vec![0.0; shape.points_len()], // N_o × N × 3, metres, base frame
//!     state: vec![0.0; shape.state_len()],        // N_o × 10, robot units
//! };
//! let chunk = policy.act(&obs, 42)?;               // deterministic for a seed
//! for action in chunk.executed() { let _ = action; } // the N_a actions to run now
//! # Ok(()) }
//! ```
use std::path::Path;

use tch::{nn::Module, nn::VarStore, Device, Kind, Tensor};

use crate::audio_encoder::normalise_db;
use crate::checkpoint::{self, Manifest, WEIGHTS_FILE};
use crate::config::{FusionKind, PolicyConfig};
use crate::ddim::Ddim;
use crate::engine::{Engine, Precision};
use crate::error::{ModelError, ObservationError};
use crate::fast_unet::FastUnet;
use crate::native::{NativeAudioEncoder, NativeFusion, NativePointEncoder, NativeUnet};
use crate::policy_net::{ObsTensors, PolicyNet};
use crate::rng::SplitMix64;

/// `cpu`, `cuda` or `cuda:N`; CUDA must be present (see [`crate::cuda`] for why it may not be).
pub fn parse_device(name: &str) -> Result<Device, ModelError> {
    let cuda = |i: usize| {
        crate::cuda::device(i).map_err(|problem| ModelError::Device {
            name: name.into(),
            problem,
        })
    };
    match name {
        "cpu" => Ok(Device::Cpu),
        "cuda" => cuda(0),
        other => match other.strip_prefix("cuda:").and_then(|i| i.parse().ok()) {
            Some(i) => cuda(i),
            None => Err(ModelError::UnknownName {
                what: "device",
                name: other.into(),
                known: "cpu, cuda, cuda:N".into(),
            }),
        },
    }
}

/// The shapes an [`Observation`] must have (row-major, oldest observation step first).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ObservationShape {
    pub n_obs: usize,
    pub audio_frames: usize,
    pub n_mels: usize,
    pub n_points: usize,
    pub state_dim: usize,
    pub uses_audio: bool,
}

impl ObservationShape {
    pub fn mel_len(&self) -> usize {
        self.n_obs * self.audio_frames * self.n_mels
    }
    pub fn points_len(&self) -> usize {
        self.n_obs * self.n_points * 3
    }
    pub fn state_len(&self) -> usize {
        self.n_obs * self.state_dim
    }
}

/// An observation history of N_o steps, oldest first, in robot units.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// N_o × T × M log-Mel values in dB (the caller dequantises wire frames with
    /// [`crate::audio_encoder::dequantise_db`]); the window of step k ends at that step's last
    /// frame. May be empty for a fusion without audio (`pc_state`).
    pub mel_db: Vec<f32>,
    /// N_o × N × 3 points, metres, robot base frame.
    pub point_cloud: Vec<f32>,
    /// N_o × state_dim robot states (position, 6-D rotation, gripper).
    pub state: Vec<f32>,
}

/// H actions in robot units; index 0 is aligned with the oldest observation step (as in
/// Diffusion Policy), so the actions to execute now are [`executed`](Self::executed).
#[derive(Debug, Clone, PartialEq)]
pub struct ActionChunk {
    pub actions: Vec<f32>,
    pub horizon: usize,
    pub action_dim: usize,
    /// First executed index (N_o − 1).
    pub exec_start: usize,
    /// N_a.
    pub n_exec: usize,
}

impl ActionChunk {
    /// Action `i` of the chunk.
    pub fn action(&self, i: usize) -> Option<&[f32]> {
        self.actions
            .get(i * self.action_dim..(i + 1) * self.action_dim)
    }

    /// The N_a actions to execute, starting at the newest observation step.
    pub fn executed(&self) -> impl Iterator<Item = &[f32]> {
        (self.exec_start..self.exec_start + self.n_exec).filter_map(|i| self.action(i))
    }
}

fn check_values(
    field: &'static str,
    values: &[f32],
    expected: usize,
) -> Result<(), ObservationError> {
    if values.len() != expected {
        return Err(ObservationError::Length {
            field,
            got: values.len(),
            expected,
        });
    }
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(ObservationError::NonFinite { field, index }),
        None => Ok(()),
    }
}

/// How a policy samples its action chunks.
enum Sampler {
    Reference,
    Libtorch(Box<FastUnet>),
    Native(Box<NativeParts>),
}

/// The native engine: the U-Net, the point and audio encoders and the fusion (the state
/// encoder stays a small libtorch call on one thread).
struct NativeParts {
    unet: NativeUnet,
    points: NativePointEncoder,
    audio: Option<NativeAudioEncoder>,
    fusion: NativeFusion,
}

/// The native engine's threads: as many as libtorch is set to use
/// ([`crate::set_num_threads`]), which the engine then leaves to its own threads.
fn native_threads() -> usize {
    tch::get_num_threads().max(1) as usize
}

/// Runs libtorch on one intra-op thread until dropped. On the native engine what is left to
/// libtorch (the state encoder, tensor glue: a few small operators) gains nothing from
/// OpenMP, whose workers would then spin for milliseconds against the native threads on a
/// 2-core machine (measured: twice the time and CPU time of those operators).
struct OneLibtorchThread(i32);

impl OneLibtorchThread {
    fn new() -> Self {
        let before = tch::get_num_threads();
        if before != 1 {
            tch::set_num_threads(1);
        }
        Self(before)
    }
}

impl Drop for OneLibtorchThread {
    fn drop(&mut self) {
        if self.0 != 1 {
            tch::set_num_threads(self.0);
        }
    }
}

/// A loaded policy, ready to act.
pub struct Policy {
    vs: VarStore,
    net: PolicyNet,
    manifest: Manifest,
    ddim: Ddim,
    device: Device,
    sampler: Sampler,
}

impl std::fmt::Debug for Policy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Policy")
            .field("config", &self.manifest.config.name)
            .field("fusion", &self.manifest.fusion)
            .field("precision", &self.precision())
            .field("engine", &self.engine())
            .finish()
    }
}

impl Policy {
    /// Load a checkpoint folder (or a training output folder, whose `policy/` is used) with the
    /// fastest precision for `device`.
    pub fn load(dir: impl AsRef<Path>, device: Device) -> Result<Self, ModelError> {
        Self::load_with(dir, device, Precision::fastest_for(device))
    }

    pub fn load_with(
        dir: impl AsRef<Path>,
        device: Device,
        precision: Precision,
    ) -> Result<Self, ModelError> {
        let mut dir = dir.as_ref().to_path_buf();
        if !dir.join(checkpoint::MANIFEST_FILE).is_file()
            && dir.join("policy").join(checkpoint::MANIFEST_FILE).is_file()
        {
            dir = dir.join("policy");
        }
        let manifest = checkpoint::read_manifest(&dir)?;
        let weights = dir.join(WEIGHTS_FILE);
        let tensors = checkpoint::read_tensors(&weights, Some(&manifest.weights_sha256))?;
        let vs = VarStore::new(device);
        let net = PolicyNet::new(&vs.root(), &manifest.config, manifest.fusion);
        checkpoint::load_into(&vs, &tensors, &weights)?;
        Ok(Self::from_parts(vs, net, manifest, precision))
    }

    /// Wrap a network already holding its weights (training hands over its EMA network).
    pub fn from_parts(
        vs: VarStore,
        net: PolicyNet,
        manifest: Manifest,
        precision: Precision,
    ) -> Self {
        let device = vs.device();
        let cfg = &manifest.config;
        let ddim = Ddim::new(cfg.train_steps, cfg.inference_steps);
        let mut policy = Self {
            vs,
            net,
            manifest,
            ddim,
            device,
            sampler: Sampler::Reference,
        };
        policy.set_precision(precision);
        policy
    }

    /// Switch the sampling path (rebuilds the packed weights) on the faster engine for this
    /// configuration and device ([`Engine::default_for`]).
    pub fn set_precision(&mut self, precision: Precision) {
        let engine = Engine::default_for(self.device, self.config());
        if self.set_engine(precision, engine).is_err() {
            // Only the native engine can refuse (unsupported widths); libtorch runs anything.
            self.sampler = Sampler::Libtorch(Box::new(FastUnet::new(
                &self.net.unet,
                &self.ddim,
                precision,
            )));
        }
    }

    /// Switch the sampling path on a given engine (`precision` Reference ignores `engine`).
    /// Errors when the native engine cannot run this configuration or device.
    pub fn set_engine(&mut self, precision: Precision, engine: Engine) -> Result<(), ModelError> {
        self.sampler = match (precision, engine) {
            (Precision::Reference, _) => Sampler::Reference,
            (p, Engine::Libtorch) => {
                Sampler::Libtorch(Box::new(FastUnet::new(&self.net.unet, &self.ddim, p)))
            }
            (p, Engine::Native) => {
                if !NativeUnet::supports(self.config(), self.device) {
                    return Err(ModelError::BadConfig(format!(
                        "the native engine cannot run config `{}` on {:?}",
                        self.config().name,
                        self.device
                    )));
                }
                Sampler::Native(Box::new(NativeParts {
                    unet: NativeUnet::new(&self.net.unet, self.config(), &self.ddim, p)?,
                    points: NativePointEncoder::new(&self.net.point)?,
                    audio: self
                        .net
                        .audio
                        .as_ref()
                        .map(NativeAudioEncoder::new)
                        .transpose()?,
                    fusion: NativeFusion::new(&self.net.fusion)?,
                }))
            }
        };
        Ok(())
    }

    pub fn precision(&self) -> Precision {
        match &self.sampler {
            Sampler::Reference => Precision::Reference,
            Sampler::Libtorch(f) => f.precision(),
            Sampler::Native(n) => n.unet.precision(),
        }
    }

    /// The engine of a fast precision (None on the reference path).
    pub fn engine(&self) -> Option<Engine> {
        match &self.sampler {
            Sampler::Reference => None,
            Sampler::Libtorch(_) => Some(Engine::Libtorch),
            Sampler::Native(_) => Some(Engine::Native),
        }
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    pub fn config(&self) -> &PolicyConfig {
        &self.manifest.config
    }

    pub fn fusion(&self) -> FusionKind {
        self.manifest.fusion
    }

    pub fn device(&self) -> Device {
        self.device
    }

    pub fn net(&self) -> &PolicyNet {
        &self.net
    }

    pub fn var_store(&self) -> &VarStore {
        &self.vs
    }

    pub fn observation_shape(&self) -> ObservationShape {
        let c = self.config();
        ObservationShape {
            n_obs: c.n_obs,
            audio_frames: c.audio_frames,
            n_mels: c.n_mels,
            n_points: c.n_points,
            state_dim: c.state_dim,
            uses_audio: self.fusion().uses_audio(),
        }
    }

    /// Check an observation and turn it into normalised network inputs (batch 1) on the device.
    pub fn observation_tensors(&self, obs: &Observation) -> Result<ObsTensors, ObservationError> {
        let s = self.observation_shape();
        let c = self.config();
        let (n, t, m) = (s.n_obs as i64, s.audio_frames as i64, s.n_mels as i64);
        let mel = if s.uses_audio {
            check_values("mel_db", &obs.mel_db, s.mel_len())?;
            Some(
                normalise_db(&Tensor::from_slice(&obs.mel_db).view([1, n, t, m]))
                    .to_device(self.device),
            )
        } else {
            None
        };
        check_values("point_cloud", &obs.point_cloud, s.points_len())?;
        check_values("state", &obs.state, s.state_len())?;
        let points = Tensor::from_slice(&obs.point_cloud)
            .view([1, n, c.n_points as i64, 3])
            .to_device(self.device);
        let state = Tensor::from_slice(&obs.state)
            .view([1, n, c.state_dim as i64])
            .to_device(self.device);
        let state = self.manifest.state_normaliser.normalise(&state);
        Ok(ObsTensors { mel, points, state })
    }

    /// The diffusion's initial noise for `seed` (1, H, A), generated on the host so that a seed
    /// means the same chunk on every device.
    pub fn noise(&self, seed: u64) -> Tensor {
        let c = self.config();
        let values = SplitMix64::new(seed).normals(c.horizon * c.action_dim);
        Tensor::from_slice(&values)
            .view([1, c.horizon as i64, c.action_dim as i64])
            .to_device(self.device)
    }

    /// Normalised action chunk (1, H, A) from normalised inputs and given noise.
    pub fn sample_normalised(&self, obs: &ObsTensors, noise: &Tensor) -> Tensor {
        let z = self.encode(obs);
        tch::no_grad(|| match &self.sampler {
            Sampler::Reference => self.net.sample_reference(&z, noise, &self.ddim),
            Sampler::Libtorch(fast) => fast.sample(&z, noise),
            // It can only fail on a tensor conversion, which the reference forward then covers.
            Sampler::Native(native) => native
                .unet
                .sample_tensor(&z, noise, native_threads())
                .unwrap_or_else(|_| self.net.sample_reference(&z, noise, &self.ddim)),
        })
    }

    /// The fused latent z_t (B, fused_dim) of normalised inputs, through this policy's engine
    /// (the native engine brings its own point encoder; the same function up to summation
    /// order).
    pub fn encode(&self, obs: &ObsTensors) -> Tensor {
        tch::no_grad(|| match &self.sampler {
            Sampler::Native(native) => {
                let threads = native_threads();
                let _one = OneLibtorchThread::new();
                let (a, p, s) = self.net.encode_modalities_with(
                    obs,
                    |points| {
                        native
                            .points
                            .forward(points, threads)
                            .unwrap_or_else(|_| self.net.point.forward(points))
                    },
                    |enc, mel| match &native.audio {
                        Some(native) => native
                            .forward(mel, threads)
                            .unwrap_or_else(|_| enc.forward(mel)),
                        None => enc.forward(mel),
                    },
                );
                native
                    .fusion
                    .forward(&a, &p, &s)
                    .unwrap_or_else(|_| self.net.fusion.forward(&a, &p, &s))
            }
            _ => self.net.encode(obs),
        })
    }

    /// The native U-Net, when this policy samples on the native engine (for profiling).
    pub fn native_unet(&self) -> Option<&NativeUnet> {
        match &self.sampler {
            Sampler::Native(native) => Some(&native.unet),
            _ => None,
        }
    }

    /// The fused latent z_t (for analysis, e.g. mutual-information estimates).
    pub fn latent(&self, obs: &Observation) -> Result<Vec<f32>, ModelError> {
        let t = self.observation_tensors(obs)?;
        let z = tch::no_grad(|| self.net.encode(&t))
            .to_device(Device::Cpu)
            .to_kind(Kind::Float)
            .flatten(0, -1);
        Ok(Vec::<f32>::try_from(&z)?)
    }

    /// An action chunk in robot units for `obs`; the same `seed` gives the same chunk.
    pub fn act(&self, obs: &Observation, seed: u64) -> Result<ActionChunk, ModelError> {
        let inputs = self.observation_tensors(obs)?;
        let x = self.sample_normalised(&inputs, &self.noise(seed));
        let actions = self
            .manifest
            .action_normaliser
            .unnormalise(&x)
            .to_device(Device::Cpu)
            .flatten(0, -1);
        let actions = Vec::<f32>::try_from(&actions)?;
        if actions.iter().any(|v| !v.is_finite()) {
            return Err(ModelError::NonFiniteOutput);
        }
        let c = self.config();
        Ok(ActionChunk {
            actions,
            horizon: c.horizon,
            action_dim: c.action_dim,
            exec_start: c.n_obs - 1,
            n_exec: c.n_action_exec,
        })
    }
}
