//! The fusion function F (paper Eq. 2) in its six variants, selected by [`FusionKind`].
//!
//! Inputs are the per-step encoder outputs x_a, x_p, x_s, each (B, N_o, D); the output is the
//! flattened fused embedding (B, N_o·k·D) that conditions the U-Net (k = 2 for `pc_state`, else 3).
//! Attention runs over the N_o step tokens; a learnt (modality, step) position embedding is added
//! first so that attention can tell the steps and, for the concatenated key/value sets, the
//! modalities apart.
use tch::{nn, nn::Module, Kind, Tensor};

use crate::attention::{AttnBlock, Mlp2};
use crate::config::{FusionKind, PolicyConfig};

/// B-BFM (Section IV-B): audio-modulated self-attention per branch, then FiLM of the state
/// branch by the audio-modulated point features.
#[derive(Debug)]
pub(crate) struct Bbfm {
    pub(crate) sa_p: AttnBlock,
    pub(crate) sa_s: AttnBlock,
    pub(crate) a2p: Mlp2,
    pub(crate) a2s: Mlp2,
    pub(crate) p2s: Mlp2,
}

impl Bbfm {
    fn new(p: &nn::Path, d: usize, heads: usize) -> Self {
        Self {
            sa_p: AttnBlock::new(&(p / "sa_p"), d, heads),
            sa_s: AttnBlock::new(&(p / "sa_s"), d, heads),
            a2p: Mlp2::new(&(p / "a2p"), d, d, d),
            a2s: Mlp2::new(&(p / "a2s"), d, d, d),
            p2s: Mlp2::new(&(p / "p2s"), d, d, 2 * d),
        }
    }

    /// Returns (h_p, ĥ_s).
    fn forward(&self, a: &Tensor, p: &Tensor, s: &Tensor) -> (Tensor, Tensor) {
        let hp = self.sa_p.forward(p, p) * self.a2p.forward(a);
        let hs = self.sa_s.forward(s, s) * self.a2s.forward(a);
        let film = self.p2s.forward(&hp).chunk(2, -1);
        let hs = (&film[0] + 1.0) * hs + &film[1];
        (hp, hs)
    }
}

/// IMM (Section IV-C): each modality queries the other two concatenated along the step axis,
/// with residual and LayerNorm; the three results are concatenated feature-wise.
#[derive(Debug)]
pub(crate) struct Imm {
    pub(crate) ca_a: AttnBlock,
    pub(crate) ca_p: AttnBlock,
    pub(crate) ca_s: AttnBlock,
}

impl Imm {
    fn new(p: &nn::Path, d: usize, heads: usize) -> Self {
        Self {
            ca_a: AttnBlock::new(&(p / "ca_a"), d, heads),
            ca_p: AttnBlock::new(&(p / "ca_p"), d, heads),
            ca_s: AttnBlock::new(&(p / "ca_s"), d, heads),
        }
    }

    fn forward(&self, a: &Tensor, p: &Tensor, s: &Tensor) -> Tensor {
        let za = self.ca_a.forward(a, &Tensor::cat(&[p, s], 1));
        let zp = self.ca_p.forward(p, &Tensor::cat(&[a, s], 1));
        let zs = self.ca_s.forward(s, &Tensor::cat(&[a, p], 1));
        Tensor::cat(&[za, zp, zs], -1)
    }
}

/// ManiWAV-style implicit fusion: one Transformer encoder layer over audio and point tokens,
/// then per step [a' ‖ p' ‖ s] through an MLP.
#[derive(Debug)]
pub(crate) struct Maniwav {
    pub(crate) tf1: AttnBlock,
    pub(crate) ff1: Mlp2,
    pub(crate) ff1_norm: nn::LayerNorm,
    pub(crate) mlp: Mlp2,
}

impl Maniwav {
    fn new(p: &nn::Path, d: usize, heads: usize) -> Self {
        Self {
            tf1: AttnBlock::new(&(p / "tf1"), d, heads),
            ff1: Mlp2::new(&(p / "ff1"), d, 4 * d, d),
            ff1_norm: nn::layer_norm(p / "ff1_norm", vec![d as i64], Default::default()),
            mlp: Mlp2::new(&(p / "mlp"), 3 * d, 3 * d, 3 * d),
        }
    }

    fn forward(&self, a: &Tensor, p: &Tensor, s: &Tensor) -> Tensor {
        let n = a.size()[1];
        let tokens = Tensor::cat(&[a, p], 1);
        let tokens = self.tf1.forward(&tokens, &tokens);
        let tokens = self
            .ff1_norm
            .forward(&(&tokens + self.ff1.forward(&tokens)));
        let per_step = Tensor::cat(
            &[
                tokens.narrow(1, 0, n),
                tokens.narrow(1, n, n),
                s.shallow_clone(),
            ],
            -1,
        );
        self.mlp.forward(&per_step)
    }
}

/// One fusion variant with its parameters.
#[derive(Debug)]
pub struct Fusion {
    pub(crate) kind: FusionKind,
    pub(crate) pos: Option<Tensor>,
    pub(crate) bbfm: Option<Bbfm>,
    pub(crate) imm: Option<Imm>,
    pub(crate) maniwav: Option<Maniwav>,
}

impl Fusion {
    pub fn new(p: &nn::Path, cfg: &PolicyConfig, kind: FusionKind) -> Self {
        use FusionKind::*;
        let (d, h) = (cfg.d, cfg.heads);
        let attends = !matches!(kind, PcState | Concat);
        Self {
            kind,
            pos: attends.then(|| {
                p.var(
                    "pos",
                    &[3, cfg.n_obs as i64, d as i64],
                    nn::Init::Const(0.0),
                )
            }),
            bbfm: matches!(kind, Hierarchical | BbfmOnly).then(|| Bbfm::new(&(p / "bbfm"), d, h)),
            imm: matches!(kind, Hierarchical | ImmOnly).then(|| Imm::new(&(p / "imm"), d, h)),
            maniwav: (kind == Maniwav).then(|| self::Maniwav::new(&(p / "maniwav"), d, h)),
        }
    }

    pub fn kind(&self) -> FusionKind {
        self.kind
    }

    /// x_a, x_p, x_s: (B, N_o, D) each → (B, fused_dim).
    pub fn forward(&self, a: &Tensor, p: &Tensor, s: &Tensor) -> Tensor {
        let b = p.size()[0];
        let per_step = self.per_step(a, p, s);
        per_step.reshape([b, -1]).to_kind(Kind::Float)
    }

    fn per_step(&self, a: &Tensor, p: &Tensor, s: &Tensor) -> Tensor {
        use FusionKind::*;
        if self.kind == PcState {
            return Tensor::cat(&[p, s], -1);
        }
        if self.kind == Concat {
            return Tensor::cat(&[a, p, s], -1);
        }
        let (a, p, s) = match &self.pos {
            Some(pos) => (a + pos.get(0), p + pos.get(1), s + pos.get(2)),
            None => (a.shallow_clone(), p.shallow_clone(), s.shallow_clone()),
        };
        if let Some(m) = &self.maniwav {
            return m.forward(&a, &p, &s);
        }
        let (p, s) = match &self.bbfm {
            Some(bbfm) => bbfm.forward(&a, &p, &s),
            None => (p, s),
        };
        match &self.imm {
            Some(imm) => imm.forward(&a, &p, &s),
            // B-BFM alone: its two branch outputs, with the audio embedding alongside so that
            // every audio variant hands the U-Net the same width.
            None => Tensor::cat(&[a, p, s], -1),
        }
    }
}
