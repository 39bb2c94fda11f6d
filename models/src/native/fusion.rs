//! The six fusion variants ([`crate::fusion::Fusion`]) without libtorch, term for term: the
//! attention blocks, MLPs and FiLM on the N_o step tokens of one observation.
//!
//! They are ~1 M multiply-adds per chunk for `cpu` / hierarchical, but ~60 libtorch calls, each
//! dearer than its arithmetic; here they are a few plain loops over rows.
use tch::Tensor;

use super::linear::{LayerNorm, Linear};
use super::weights::values;
use crate::attention::{AttnBlock, Mlp2};
use crate::config::FusionKind;
use crate::error::ModelError;
use crate::fusion::{Bbfm, Fusion, Imm, Maniwav};

/// Token rows: n rows of `width` values each, row-major.
type Rows = Vec<f32>;

/// Per-row concatenation of `parts` (each n rows of its own width).
fn concat_features(parts: &[(&[f32], usize)], n: usize) -> Rows {
    let mut out = Vec::with_capacity(parts.iter().map(|(v, _)| v.len()).sum());
    for i in 0..n {
        for (v, w) in parts {
            out.extend_from_slice(&v[i * w..(i + 1) * w]);
        }
    }
    out
}

fn relu(mut x: Rows) -> Rows {
    x.iter_mut().for_each(|v| *v = v.max(0.0));
    x
}

/// Linear → ReLU → Linear.
#[derive(Debug)]
struct NativeMlp2 {
    l1: Linear,
    l2: Linear,
}

impl NativeMlp2 {
    fn new(m: &Mlp2) -> Result<Self, ModelError> {
        Ok(Self {
            l1: Linear::new(&m.l1)?,
            l2: Linear::new(&m.l2)?,
        })
    }

    fn forward(&self, x: &[f32]) -> Rows {
        self.l2.forward(&relu(self.l1.forward(x)))
    }
}

/// `LayerNorm(query + MultiHeadAttention(query, context))`.
#[derive(Debug)]
struct NativeAttnBlock {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    heads: usize,
    norm: LayerNorm,
}

impl NativeAttnBlock {
    fn new(b: &AttnBlock) -> Result<Self, ModelError> {
        let a = &b.attn;
        Ok(Self {
            q: Linear::new(&a.q)?,
            k: Linear::new(&a.k)?,
            v: Linear::new(&a.v)?,
            o: Linear::new(&a.o)?,
            heads: a.heads as usize,
            norm: LayerNorm::new(&b.norm)?,
        })
    }

    fn forward(&self, query: &[f32], context: &[f32]) -> Rows {
        let d = self.q.out_dim();
        let (q, k, v) = (
            self.q.forward(query),
            self.k.forward(context),
            self.v.forward(context),
        );
        let (nq, nk, dh) = (q.len() / d, k.len() / d, d / self.heads);
        let scale = 1.0 / (dh as f32).sqrt();
        let mut mixed = vec![0f32; nq * d];
        let mut p = vec![0f32; nk];
        for h in 0..self.heads {
            let cols = h * dh..(h + 1) * dh;
            for i in 0..nq {
                let qi = &q[i * d..][cols.clone()];
                for (j, pj) in p.iter_mut().enumerate() {
                    let kj = &k[j * d..][cols.clone()];
                    *pj = qi.iter().zip(kj).map(|(a, b)| a * b).sum::<f32>() * scale;
                }
                let max = p.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                p.iter_mut().for_each(|x| *x = (*x - max).exp());
                let total: f32 = p.iter().sum();
                p.iter_mut().for_each(|x| *x /= total);
                let out = &mut mixed[i * d..][cols.clone()];
                for (j, &pj) in p.iter().enumerate() {
                    let vj = &v[j * d..][cols.clone()];
                    for (o, &x) in out.iter_mut().zip(vj) {
                        *o += pj * x;
                    }
                }
            }
        }
        let mut y = self.o.forward(&mixed);
        y.iter_mut().zip(query).for_each(|(y, x)| *y += x);
        self.norm.apply(&mut y);
        y
    }
}

#[derive(Debug)]
struct NativeBbfm {
    sa_p: NativeAttnBlock,
    sa_s: NativeAttnBlock,
    a2p: NativeMlp2,
    a2s: NativeMlp2,
    p2s: NativeMlp2,
}

impl NativeBbfm {
    fn new(b: &Bbfm) -> Result<Self, ModelError> {
        Ok(Self {
            sa_p: NativeAttnBlock::new(&b.sa_p)?,
            sa_s: NativeAttnBlock::new(&b.sa_s)?,
            a2p: NativeMlp2::new(&b.a2p)?,
            a2s: NativeMlp2::new(&b.a2s)?,
            p2s: NativeMlp2::new(&b.p2s)?,
        })
    }

    /// (h_p, ĥ_s): audio-modulated self-attention per branch, then FiLM of the state branch.
    fn forward(&self, a: &[f32], p: &[f32], s: &[f32], d: usize) -> (Rows, Rows) {
        let hadamard = |x: Rows, m: Rows| x.iter().zip(&m).map(|(x, m)| x * m).collect::<Rows>();
        let hp = hadamard(self.sa_p.forward(p, p), self.a2p.forward(a));
        let hs = hadamard(self.sa_s.forward(s, s), self.a2s.forward(a));
        let film = self.p2s.forward(&hp);
        let hs = hs
            .iter()
            .enumerate()
            .map(|(k, &x)| {
                let (row, c) = (k / d, k % d);
                let (gamma, beta) = (film[row * 2 * d + c], film[row * 2 * d + d + c]);
                (gamma + 1.0) * x + beta
            })
            .collect();
        (hp, hs)
    }
}

#[derive(Debug)]
struct NativeImm {
    ca_a: NativeAttnBlock,
    ca_p: NativeAttnBlock,
    ca_s: NativeAttnBlock,
}

impl NativeImm {
    fn new(m: &Imm) -> Result<Self, ModelError> {
        Ok(Self {
            ca_a: NativeAttnBlock::new(&m.ca_a)?,
            ca_p: NativeAttnBlock::new(&m.ca_p)?,
            ca_s: NativeAttnBlock::new(&m.ca_s)?,
        })
    }

    /// Each modality queries the other two (their tokens one after the other).
    fn forward(&self, a: &[f32], p: &[f32], s: &[f32], d: usize, n: usize) -> Rows {
        let za = self.ca_a.forward(a, &[p, s].concat());
        let zp = self.ca_p.forward(p, &[a, s].concat());
        let zs = self.ca_s.forward(s, &[a, p].concat());
        concat_features(&[(&za, d), (&zp, d), (&zs, d)], n)
    }
}

#[derive(Debug)]
struct NativeManiwav {
    tf1: NativeAttnBlock,
    ff1: NativeMlp2,
    ff1_norm: LayerNorm,
    mlp: NativeMlp2,
}

impl NativeManiwav {
    fn new(m: &Maniwav) -> Result<Self, ModelError> {
        Ok(Self {
            tf1: NativeAttnBlock::new(&m.tf1)?,
            ff1: NativeMlp2::new(&m.ff1)?,
            ff1_norm: LayerNorm::new(&m.ff1_norm)?,
            mlp: NativeMlp2::new(&m.mlp)?,
        })
    }

    fn forward(&self, a: &[f32], p: &[f32], s: &[f32], d: usize, n: usize) -> Rows {
        let tokens = [a, p].concat();
        let tokens = self.tf1.forward(&tokens, &tokens);
        let mut ff: Rows = self.ff1.forward(&tokens);
        ff.iter_mut().zip(&tokens).for_each(|(f, t)| *f += t);
        self.ff1_norm.apply(&mut ff);
        let (ta, tp) = ff.split_at(n * d);
        self.mlp
            .forward(&concat_features(&[(ta, d), (tp, d), (s, d)], n))
    }
}

/// A fusion variant packed for native inference.
#[derive(Debug)]
pub struct NativeFusion {
    kind: FusionKind,
    /// (modality, step, D) position embedding.
    pos: Option<Vec<f32>>,
    bbfm: Option<NativeBbfm>,
    imm: Option<NativeImm>,
    maniwav: Option<NativeManiwav>,
}

impl NativeFusion {
    pub fn new(f: &Fusion) -> Result<Self, ModelError> {
        Ok(Self {
            kind: f.kind,
            pos: f.pos.as_ref().map(values).transpose()?,
            bbfm: f.bbfm.as_ref().map(NativeBbfm::new).transpose()?,
            imm: f.imm.as_ref().map(NativeImm::new).transpose()?,
            maniwav: f.maniwav.as_ref().map(NativeManiwav::new).transpose()?,
        })
    }

    /// x_a, x_p, x_s: (B, N_o, D) each → (B, fused_dim), as [`Fusion::forward`].
    pub fn forward(&self, a: &Tensor, p: &Tensor, s: &Tensor) -> Result<Tensor, ModelError> {
        let size = p.size();
        let (b, n, d) = match size.as_slice() {
            &[b, n, d] if a.size() == size && s.size() == size => {
                (b as usize, n as usize, d as usize)
            }
            _ => {
                return Err(ModelError::BadConfig(format!(
                "native fusion: inputs of shapes {:?}, {size:?}, {:?}, expected equal (B, N_o, D)",
                a.size(),
                s.size()
            )))
            }
        };
        let device = p.device();
        let (a, p, s) = (values(a)?, values(p)?, values(s)?);
        let step = n * d;
        let fused: Vec<f32> = (0..b)
            .flat_map(|i| {
                let at = i * step..(i + 1) * step;
                self.per_step(&a[at.clone()], &p[at.clone()], &s[at], d, n)
            })
            .collect();
        Ok(Tensor::from_slice(&fused)
            .view([b as i64, -1])
            .to_device(device))
    }

    fn per_step(&self, a: &[f32], p: &[f32], s: &[f32], d: usize, n: usize) -> Rows {
        match self.kind {
            FusionKind::PcState => return concat_features(&[(p, d), (s, d)], n),
            FusionKind::Concat => return concat_features(&[(a, d), (p, d), (s, d)], n),
            _ => {}
        }
        let plus = |x: &[f32], m: usize| -> Rows {
            match &self.pos {
                Some(pos) => x
                    .iter()
                    .zip(&pos[m * n * d..])
                    .map(|(x, e)| x + e)
                    .collect(),
                None => x.to_vec(),
            }
        };
        let (a, p, s) = (plus(a, 0), plus(p, 1), plus(s, 2));
        if let Some(m) = &self.maniwav {
            return m.forward(&a, &p, &s, d, n);
        }
        let (p, s) = match &self.bbfm {
            Some(bbfm) => bbfm.forward(&a, &p, &s, d),
            None => (p, s),
        };
        match &self.imm {
            Some(imm) => imm.forward(&a, &p, &s, d, n),
            None => concat_features(&[(&a, d), (&p, d), (&s, d)], n),
        }
    }
}
