//! The whole policy network: encoders f_a, f_p, f_s → fusion F → conditional U-Net, in one
//! VarStore (paths `audio`, `point`, `state`, `fusion`, `unet`, matching the PyTorch reference in
//! `models/bench/torch_policy.py`), plus the diffusion loss and the reference sampler.
use tch::{nn, nn::Module, Device, Kind, Tensor};

use crate::audio_encoder::AudioEncoder;
use crate::config::{FusionKind, PolicyConfig};
use crate::ddim::Ddim;
use crate::fusion::Fusion;
use crate::point_encoder::PointEncoder;
use crate::state_encoder::StateEncoder;
use crate::unet::Unet;

/// Network inputs, already normalised, batch first.
#[derive(Debug)]
pub struct ObsTensors {
    /// (B, N_o, T, M) normalised mel (see [`crate::audio_encoder::normalise_db`]); None when the
    /// fusion does not use audio.
    pub mel: Option<Tensor>,
    /// (B, N_o, N, 3) points in metres.
    pub points: Tensor,
    /// (B, N_o, S) normalised state.
    pub state: Tensor,
}

impl ObsTensors {
    pub fn to_device(&self, device: Device) -> Self {
        Self {
            mel: self.mel.as_ref().map(|m| m.to_device(device)),
            points: self.points.to_device(device),
            state: self.state.to_device(device),
        }
    }
}

#[derive(Debug)]
pub struct PolicyNet {
    pub cfg: PolicyConfig,
    pub fusion_kind: FusionKind,
    pub audio: Option<AudioEncoder>,
    pub point: PointEncoder,
    pub state: StateEncoder,
    pub fusion: Fusion,
    pub unet: Unet,
}

impl PolicyNet {
    pub fn new(root: &nn::Path, cfg: &PolicyConfig, fusion: FusionKind) -> Self {
        let d = cfg.d;
        Self {
            cfg: cfg.clone(),
            fusion_kind: fusion,
            audio: fusion
                .uses_audio()
                .then(|| AudioEncoder::new(&(root / "audio"), cfg)),
            point: PointEncoder::new(&(root / "point"), d),
            state: StateEncoder::new(&(root / "state"), cfg.state_dim, d),
            fusion: Fusion::new(&(root / "fusion"), cfg, fusion),
            unet: Unet::new(&(root / "unet"), cfg, cfg.fused_dim(fusion)),
        }
    }

    /// The per-step encoder outputs x_a, x_p, x_s, each (B, N_o, D).
    pub fn encode_modalities(&self, obs: &ObsTensors) -> (Tensor, Tensor, Tensor) {
        self.encode_modalities_with(
            obs,
            |points| self.point.forward(points),
            |enc, mel| enc.forward(mel),
        )
    }

    /// As [`encode_modalities`](Self::encode_modalities) with the point and audio encoders
    /// given (the native inference path brings its own): `point` maps (B·N_o, N, 3) points to
    /// (B·N_o, D), `audio` this net's audio encoder and (B·N_o, T, M) mel to (B·N_o, D).
    pub fn encode_modalities_with(
        &self,
        obs: &ObsTensors,
        point: impl FnOnce(&Tensor) -> Tensor,
        audio: impl FnOnce(&AudioEncoder, &Tensor) -> Tensor,
    ) -> (Tensor, Tensor, Tensor) {
        let size = obs.state.size();
        let (b, n) = (size[0], size[1]);
        let per_step = |x: Tensor| x.view([b, n, -1]);
        let p = per_step(point(&obs.points.flatten(0, 1)));
        let s = per_step(self.state.forward(&obs.state.flatten(0, 1)));
        let a = match (&self.audio, &obs.mel) {
            (Some(enc), Some(mel)) => per_step(audio(enc, &mel.flatten(0, 1))),
            // Only `pc_state` has no audio encoder, and its fusion ignores this argument.
            _ => Tensor::zeros_like(&p),
        };
        (a, p, s)
    }

    /// The fused latent z_t (B, fused_dim).
    pub fn encode(&self, obs: &ObsTensors) -> Tensor {
        let (a, p, s) = self.encode_modalities(obs);
        self.fusion.forward(&a, &p, &s)
    }

    /// The behaviour-cloning loss of Eq. (loss): MSE between the clean action chunk and the
    /// U-Net's sample prediction from its noised version at random steps `t`.
    pub fn loss(
        &self,
        obs: &ObsTensors,
        action: &Tensor,
        ddim: &Ddim,
        t: &[i64],
        noise: &Tensor,
    ) -> Tensor {
        let z = self.encode(obs);
        let noisy = ddim.add_noise(action, noise, t);
        let t = Tensor::from_slice(t).to_device(action.device());
        let pred = self.unet.forward(&noisy, &t, &z);
        pred.mse_loss(action, tch::Reduction::Mean)
    }

    /// Reference DDIM sampling (fp32, the plain U-Net forward): `noise` (B, H, A) → normalised
    /// action chunk (B, H, A).
    pub fn sample_reference(&self, z: &Tensor, noise: &Tensor, ddim: &Ddim) -> Tensor {
        let b = noise.size()[0];
        let mut x = noise.shallow_clone();
        for step in ddim.steps() {
            let t = Tensor::full([b], step.t, (Kind::Int64, noise.device()));
            let x0 = self.unet.forward(&x, &t, z);
            x = Ddim::step(&step, &x, &x0);
        }
        x
    }
}

/// Parameter count of a VarStore.
pub fn parameter_count(vs: &nn::VarStore) -> i64 {
    vs.trainable_variables()
        .iter()
        .map(|t| t.numel() as i64)
        .sum()
}
