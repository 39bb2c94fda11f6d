"""PyTorch eager reference of the avp policy (the same network as avp_models in tch).

Builds the encoders, the fusion variant and DP3's ConditionalUnet1D exactly as the Rust code
does (same parameter names, so a Rust safetensors checkpoint loads here), and times one action
chunk (encoders + fusion + 10 DDIM steps) at batch 1, fp32, eager; or, with --train, training
steps as `avp bench policy` times them (the diffusion loss, AdamW with DP3's settings, EMA).

    python models/bench/torch_policy.py --config dp3 --fusion hierarchical --threads 2 [--json]
    python models/bench/torch_policy.py --config cpu --train --batch-size 16 [--optim fused] [--ema]
    python models/bench/torch_policy.py --count   # parameter counts of every variant
"""
import argparse
import copy
import json
import math
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

SHARED = dict(d=64, n_obs=2, horizon=16, action_dim=10, state_dim=10, n_points=1024,
              audio_frames=100, n_mels=64, audio_channels=64, audio_spectral="mean_max", heads=4,
              kernel=5, groups=8, step_embed=128)
# PolicyConfig::cpu(), dp3() and small() of models/src/config.rs.
CONFIGS = {
    "cpu": dict(SHARED, down_dims=[128, 256, 384]),
    "dp3": dict(SHARED, down_dims=[512, 1024, 2048]),
    "small": dict(SHARED, down_dims=[48, 96], d=32, audio_channels=32, audio_spectral="positional",
                  step_embed=32, n_points=256),
}
FUSIONS = ["pc_state", "concat", "maniwav", "hierarchical", "bbfm_only", "imm_only"]


def fused_dim(fusion, d, n_obs):
    return n_obs * (2 * d if fusion == "pc_state" else 3 * d)


class AudioEncoder(nn.Module):
    """Dual path: temporal convs across frames (mels as channels) and spectral convs across mel
    bins (frames as channels), the temporal one pooled by mean and max, the spectral one the same
    way ("mean_max") or flattened, every mel position kept ("positional"); concatenated,
    projected to D (SpectralPooling in models/src/config.rs)."""

    def __init__(self, frames, mels, d, c=64, spectral="mean_max"):
        super().__init__()
        self.spectral = spectral
        self.t1 = nn.Conv1d(mels, c, 5, 2, 2)
        self.t2 = nn.Conv1d(c, c, 5, 2, 2)
        self.f1 = nn.Conv1d(frames, c, 5, 2, 2)
        self.f2 = nn.Conv1d(c, c, 5, 2, 2)
        # The strided convolutions' output length (k 5, stride 2, padding 2), twice.
        spectral_width = 2 * c if spectral == "mean_max" else c * (((mels + 1) // 2 + 1) // 2)
        self.proj = nn.Linear(2 * c + spectral_width, d)
        self.norm = nn.LayerNorm(d)

    def forward(self, mel):  # (B, T, M), normalised
        t = F.relu(self.t2(F.relu(self.t1(mel.transpose(1, 2)))))
        f = F.relu(self.f2(F.relu(self.f1(mel))))
        spectral = [f.mean(-1), f.amax(-1)] if self.spectral == "mean_max" else [f.flatten(1)]
        feats = torch.cat([t.mean(-1), t.amax(-1)] + spectral, -1)
        return self.norm(self.proj(feats))


class PointEncoder(nn.Module):
    def __init__(self, d):
        super().__init__()
        dims = [3, 64, 128, 256]
        self.lin = nn.ModuleList([nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:])])
        self.ln = nn.ModuleList([nn.LayerNorm(b) for b in dims[1:]])
        self.proj = nn.Linear(256, d)
        self.proj_norm = nn.LayerNorm(d)

    def forward(self, pts):  # (B, N, 3)
        x = pts
        for lin, ln in zip(self.lin, self.ln):
            x = F.relu(ln(lin(x)))
        return self.proj_norm(self.proj(x.amax(1)))


class StateEncoder(nn.Module):
    def __init__(self, sdim, d):
        super().__init__()
        self.l1 = nn.Linear(sdim, d)
        self.l2 = nn.Linear(d, d)

    def forward(self, s):
        return self.l2(F.relu(self.l1(s)))


class Mlp2(nn.Module):
    def __init__(self, i, h, o):
        super().__init__()
        self.l1 = nn.Linear(i, h)
        self.l2 = nn.Linear(h, o)

    def forward(self, x):
        return self.l2(F.relu(self.l1(x)))


class Attention(nn.Module):
    def __init__(self, d, heads):
        super().__init__()
        self.q, self.k, self.v, self.o = (nn.Linear(d, d) for _ in range(4))
        self.heads = heads

    def forward(self, q, kv):
        b, nq, d = q.shape
        h = self.heads
        split = lambda x: x.view(b, -1, h, d // h).transpose(1, 2)
        qh, kh, vh = split(self.q(q)), split(self.k(kv)), split(self.v(kv))
        att = (qh @ kh.transpose(-1, -2) / math.sqrt(d // h)).softmax(-1)
        return self.o((att @ vh).transpose(1, 2).reshape(b, nq, d))


class AttnBlock(nn.Module):
    """LayerNorm(query + Attention(query, context))."""

    def __init__(self, d, heads):
        super().__init__()
        self.attn = Attention(d, heads)
        self.norm = nn.LayerNorm(d)

    def forward(self, q, kv):
        return self.norm(q + self.attn(q, kv))


class Fusion(nn.Module):
    def __init__(self, name, d, n_obs, heads):
        super().__init__()
        self.name = name
        if name not in ("pc_state", "concat"):
            self.pos = nn.Parameter(torch.zeros(3, n_obs, d))
        if name in ("hierarchical", "bbfm_only"):
            self.sa_p, self.sa_s = AttnBlock(d, heads), AttnBlock(d, heads)
            self.a2p, self.a2s = Mlp2(d, d, d), Mlp2(d, d, d)
            self.p2s = Mlp2(d, d, 2 * d)
        if name in ("hierarchical", "imm_only"):
            self.ca_a, self.ca_p, self.ca_s = (AttnBlock(d, heads) for _ in range(3))
        if name == "maniwav":
            self.tf1 = AttnBlock(d, heads)
            self.ff1 = Mlp2(d, 4 * d, d)
            self.ff1_norm = nn.LayerNorm(d)
            self.mlp = Mlp2(3 * d, 3 * d, 3 * d)

    def forward(self, a, p, s):  # each (B, N_o, D)
        b = p.shape[0]
        if self.name == "pc_state":
            return torch.cat([p, s], -1).reshape(b, -1)
        if self.name == "concat":
            return torch.cat([a, p, s], -1).reshape(b, -1)
        a, p, s = a + self.pos[0], p + self.pos[1], s + self.pos[2]
        if self.name == "maniwav":
            n = a.shape[1]
            tok = torch.cat([a, p], 1)
            tok = self.tf1(tok, tok)
            tok = self.ff1_norm(tok + self.ff1(tok))
            return self.mlp(torch.cat([tok[:, :n], tok[:, n:], s], -1)).reshape(b, -1)
        if self.name in ("hierarchical", "bbfm_only"):
            hp = self.sa_p(p, p) * self.a2p(a)
            hs = self.sa_s(s, s) * self.a2s(a)
            gamma, beta = self.p2s(hp).chunk(2, -1)
            hs = (1 + gamma) * hs + beta
            if self.name == "bbfm_only":
                return torch.cat([a, hp, hs], -1).reshape(b, -1)
            p, s = hp, hs
        za = self.ca_a(a, torch.cat([p, s], 1))
        zp = self.ca_p(p, torch.cat([a, s], 1))
        zs = self.ca_s(s, torch.cat([a, p], 1))
        return torch.cat([za, zp, zs], -1).reshape(b, -1)


class Conv1dBlock(nn.Module):
    def __init__(self, i, o, k, g):
        super().__init__()
        self.conv = nn.Conv1d(i, o, k, padding=k // 2)
        self.norm = nn.GroupNorm(g, o)

    def forward(self, x):
        return F.mish(self.norm(self.conv(x)))


class ResBlock(nn.Module):
    def __init__(self, i, o, cond, k, g):
        super().__init__()
        self.block0 = Conv1dBlock(i, o, k, g)
        self.block1 = Conv1dBlock(o, o, k, g)
        self.cond = nn.Linear(cond, 2 * o)
        self.residual = nn.Conv1d(i, o, 1) if i != o else None
        self.o = o

    def forward(self, x, c):
        out = self.block0(x)
        e = self.cond(F.mish(c)).view(-1, 2, self.o, 1)
        out = e[:, 0] * out + e[:, 1]
        out = self.block1(out)
        return out + (self.residual(x) if self.residual is not None else x)


class Unet(nn.Module):
    """DP3's ConditionalUnet1D (FiLM on [step embedding ‖ global condition])."""

    def __init__(self, input_dim, global_cond, down_dims, k, g, dsed):
        super().__init__()
        self.dsed = dsed
        self.step1 = nn.Linear(dsed, 4 * dsed)
        self.step2 = nn.Linear(4 * dsed, dsed)
        cond = dsed + global_cond
        dims = [input_dim] + down_dims
        in_out = list(zip(dims[:-1], dims[1:]))
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(in_out):
            last = i == len(in_out) - 1
            m = nn.Module()
            m.res0, m.res1 = ResBlock(a, b, cond, k, g), ResBlock(b, b, cond, k, g)
            m.sample = None if last else nn.Conv1d(b, b, 3, 2, 1)
            self.down.append(m)
        self.mid = nn.ModuleList([ResBlock(dims[-1], dims[-1], cond, k, g) for _ in range(2)])
        self.up = nn.ModuleList()
        for a, b in reversed(in_out[1:]):
            m = nn.Module()
            m.res0, m.res1 = ResBlock(2 * b, a, cond, k, g), ResBlock(a, a, cond, k, g)
            m.sample = nn.ConvTranspose1d(a, a, 4, 2, 1)
            self.up.append(m)
        self.final_block = Conv1dBlock(down_dims[0], down_dims[0], k, g)
        self.final_conv = nn.Conv1d(down_dims[0], input_dim, 1)

    def step_embedding(self, t):
        half = self.dsed // 2
        f = torch.exp(torch.arange(half, dtype=torch.float32) * -(math.log(10000) / (half - 1)))
        e = t.float()[:, None] * f[None]
        e = torch.cat([e.sin(), e.cos()], -1)
        return self.step2(F.mish(self.step1(e)))

    def forward(self, x, t, gcond):  # x (B, H, A)
        c = torch.cat([self.step_embedding(t), gcond], -1)
        x = x.transpose(1, 2)
        hs = []
        for m in self.down:
            x = m.res1(m.res0(x, c), c)
            hs.append(x)
            if m.sample is not None:
                x = m.sample(x)
        for m in self.mid:
            x = m(x, c)
        for m in self.up:
            x = torch.cat([x, hs.pop()], 1)
            x = m.sample(m.res1(m.res0(x, c), c))
        return self.final_conv(self.final_block(x)).transpose(1, 2)


class Policy(nn.Module):
    def __init__(self, config, fusion):
        super().__init__()
        s = CONFIGS[config]
        self.audio = (AudioEncoder(s["audio_frames"], s["n_mels"], s["d"], s["audio_channels"],
                                   s["audio_spectral"])
                      if fusion != "pc_state" else None)
        self.point = PointEncoder(s["d"])
        self.state = StateEncoder(s["state_dim"], s["d"])
        self.fusion = Fusion(fusion, s["d"], s["n_obs"], s["heads"])
        self.unet = Unet(s["action_dim"], fused_dim(fusion, s["d"], s["n_obs"]),
                         s["down_dims"], s["kernel"], s["groups"], s["step_embed"])

    def encode(self, mel, pts, state):  # (B, N_o, ...) each
        b, n = state.shape[:2]
        p = self.point(pts.flatten(0, 1)).view(b, n, -1)
        a = self.audio(mel.flatten(0, 1)).view(b, n, -1) if self.audio is not None else torch.zeros_like(p)
        s = self.state(state.flatten(0, 1)).view(b, n, -1)
        return self.fusion(a, p, s)


def ddim_tables(train_steps=100):
    ab = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
    betas = [min(1 - ab((i + 1) / train_steps) / ab(i / train_steps), 0.999) for i in range(train_steps)]
    acp, p = [], 1.0
    for b in betas:
        p *= 1 - b
        acp.append(p)
    return acp


def sample(policy, mel, pts, state, noise, steps=10, train_steps=100):
    acp = ddim_tables(train_steps)
    z = policy.encode(mel, pts, state)
    x = noise
    ratio = train_steps // steps
    for t in [i * ratio for i in reversed(range(steps))]:
        x0 = policy.unet(x, torch.full((x.shape[0],), t), z)
        a_t = acp[t]
        a_prev = acp[t - ratio] if t - ratio >= 0 else 1.0
        eps = (x - math.sqrt(a_t) * x0) / math.sqrt(1 - a_t)
        x = math.sqrt(a_prev) * x0.clamp(-1, 1) + math.sqrt(1 - a_prev) * eps
    return x


def ema_decay(step, power=0.75, max_decay=0.9999):
    """Diffusion Policy's EMAModel warm-up (models/src/ema.rs)."""
    return min(max(1 - (1 + step) ** -power, 0.0), max_decay)


def train(args):
    """Training samples/s on random inputs, as `avp bench policy` measures it: one warm-up step,
    then `--train-steps` timed steps of the diffusion loss, AdamW (DP3's settings) and, with
    --ema, Diffusion Policy's per-parameter EMA update; also seconds per phase."""
    s = CONFIGS[args.config]
    b, n = args.batch_size, s["n_obs"]
    policy = Policy(args.config, args.fusion).train()
    params = list(policy.parameters())
    ema = [p.detach().clone() for p in params] if args.ema else []
    kw = dict(fused=True) if args.optim == "fused" else dict(foreach=True) if args.optim == "foreach" else {}
    opt = torch.optim.AdamW(params, lr=1e-4, betas=(0.95, 0.999), eps=1e-8, weight_decay=1e-6, **kw)
    mel = torch.randn(b, n, s["audio_frames"], s["n_mels"])
    pts = torch.randn(b, n, s["n_points"], 3)
    st = torch.randn(b, n, s["state_dim"])
    action = torch.rand(b, s["horizon"], s["action_dim"]) * 2 - 1
    noise = torch.randn_like(action)
    t = (torch.arange(b) * 37) % 100
    a = torch.tensor(ddim_tables(), dtype=torch.float32)[t].view(-1, 1, 1)
    names = ["forward", "backward", "optimiser", "ema"]
    wall, cpu = dict.fromkeys(names, 0.0), dict.fromkeys(names, 0.0)

    def step(k):
        # (wall, process CPU) at the end of each phase: on a busy machine the CPU time is what
        # the wall time would be when idle (exactly so with one thread).
        marks = [(time.perf_counter(), time.process_time())]
        z = policy.encode(mel, pts, st)
        noisy = action * a.sqrt() + noise * (1 - a).sqrt()
        loss = F.mse_loss(policy.unet(noisy, t, z), action)
        loss.item()
        marks.append((time.perf_counter(), time.process_time()))
        opt.zero_grad()
        loss.backward()
        marks.append((time.perf_counter(), time.process_time()))
        opt.step()
        marks.append((time.perf_counter(), time.process_time()))
        with torch.no_grad():
            d = ema_decay(k)
            for e, p in zip(ema, params):
                e.mul_(d).add_(p, alpha=1 - d)
        marks.append((time.perf_counter(), time.process_time()))
        return zip(names, marks, marks[1:])

    step(0)
    start, cpu0 = time.perf_counter(), time.process_time()
    for k in range(args.train_steps):
        for name, (w0, c0), (w1, c1) in step(k + 1):
            wall[name] += (w1 - w0) * 1e3 / args.train_steps
            cpu[name] += (c1 - c0) * 1e3 / args.train_steps
    elapsed = time.perf_counter() - start
    total_cpu = time.process_time() - cpu0
    return dict(impl="pytorch-eager-fp32", torch=torch.__version__, config=args.config,
                fusion=args.fusion, threads=args.threads, params=count(policy), what="train",
                batch=b, optim=args.optim, ema=args.ema, steps=args.train_steps,
                samples_per_s=args.train_steps * b / elapsed,
                ms_per_step=dict(total=elapsed * 1e3 / args.train_steps,
                                 cpu=total_cpu * 1e3 / args.train_steps, **wall),
                cpu_ms_per_step=cpu)


def count(module):
    return sum(p.numel() for p in module.parameters())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="cpu", choices=CONFIGS)
    ap.add_argument("--fusion", default="hierarchical", choices=FUSIONS)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--count", action="store_true")
    ap.add_argument("--unet-step", action="store_true", help="time one U-Net call instead of a chunk")
    ap.add_argument("--train", action="store_true", help="time training steps instead of chunks")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--train-steps", type=int, default=10)
    ap.add_argument("--optim", default="default", choices=["default", "foreach", "fused"],
                    help="AdamW implementation (the default on CPU is the per-tensor loop)")
    ap.add_argument("--ema", action="store_true", help="also update an EMA copy of the weights")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if args.train:
        out = train(args)
        print(json.dumps(out) if args.json else out)
        return
    if args.count:
        for cfg in CONFIGS:
            for f in FUSIONS:
                m = Policy(cfg, f)
                print(json.dumps(dict(config=cfg, fusion=f, total=count(m), unet=count(m.unet),
                                      encoders=(count(m.audio) if m.audio else 0) + count(m.point) + count(m.state),
                                      fusion_params=count(m.fusion))))
        return
    s = CONFIGS[args.config]
    policy = Policy(args.config, args.fusion).eval()
    mel = torch.randn(1, s["n_obs"], s["audio_frames"], s["n_mels"])
    pts = torch.randn(1, s["n_obs"], s["n_points"], 3)
    st = torch.randn(1, s["n_obs"], s["state_dim"])
    noise = torch.randn(1, s["horizon"], s["action_dim"])
    times = []
    cpu = []  # process CPU time (all threads), as `avp bench` reports it: robust to a busy machine
    with torch.inference_mode():
        z = policy.encode(mel, pts, st)
        for i in range(args.iters + 2):
            t0, c0 = time.perf_counter(), time.process_time()
            if args.unet_step:
                policy.unet(noise, torch.tensor([50]), z)
            else:
                sample(policy, mel, pts, st, noise)
            if i >= 2:
                times.append((time.perf_counter() - t0) * 1e3)
                cpu.append((time.process_time() - c0) * 1e3)
    times.sort()
    cpu.sort()
    med = times[len(times) // 2]
    p90 = times[min(len(times) - 1, int(math.ceil(0.9 * len(times))) - 1)]
    out = dict(impl="pytorch-eager-fp32", torch=torch.__version__, config=args.config, fusion=args.fusion,
               threads=args.threads, params=count(policy), ms_median=med, ms_p90=p90,
               cpu_ms_median=cpu[len(cpu) // 2], what="unet_step" if args.unet_step else "chunk")
    print(json.dumps(out) if args.json else out)


if __name__ == "__main__":
    main()
