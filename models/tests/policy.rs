//! The policy networks, diffusion, training, checkpoints and the inference API, on tiny
//! configurations (each test takes a few seconds on 2 cores).
use avp_dataset::{Episode, EpisodeMeta, ReplayBufferWriter, Step};
use avp_models::checkpoint::{self, MANIFEST_FILE, WEIGHTS_FILE};
use avp_models::config::{FusionKind, PolicyConfig};
use avp_models::ddim::Ddim;
use avp_models::native::{
    Bf16Rule, NativeAudioEncoder, NativeFusion, NativePointEncoder, NativeUnet,
};
use avp_models::normaliser::LimitsNormaliser;
use avp_models::policy::{Observation, Policy};
use avp_models::policy_net::{parameter_count, ObsTensors, PolicyNet};
use avp_models::train::{self, SequenceSampler, StepBatch, TrainData, TrainOptions, Trainer};
use avp_models::{CheckpointError, Engine, ModelError, ObservationError, Precision};
use std::path::Path;
use tch::{nn, nn::Module, Device, Kind, Tensor};

/// One libtorch thread per test: the test runner already runs one test per core, and OpenMP
/// threads spinning against each other on a shared 2-core machine cost 10× in wall time.
/// One test at a time: weight initialisation and `Tensor::randn` draw from libtorch's
/// process-wide generator, so a test running beside a seeded training run would change the
/// weights that run starts from (and the resume test's two runs would differ).
fn init() -> std::sync::MutexGuard<'static, ()> {
    static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let guard = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    tch::set_num_threads(1);
    guard
}

fn obs_tensors(cfg: &PolicyConfig, b: i64, audio: bool) -> ObsTensors {
    let n = cfg.n_obs as i64;
    ObsTensors {
        mel: audio.then(|| {
            Tensor::randn(
                [b, n, cfg.audio_frames as i64, cfg.n_mels as i64],
                (Kind::Float, Device::Cpu),
            )
        }),
        points: Tensor::randn([b, n, cfg.n_points as i64, 3], (Kind::Float, Device::Cpu)),
        state: Tensor::randn([b, n, cfg.state_dim as i64], (Kind::Float, Device::Cpu)),
    }
}

#[test]
fn every_variant_has_the_right_shapes() {
    let _serial = init();
    tch::manual_seed(0);
    let cfg = PolicyConfig::tiny();
    let ddim = Ddim::new(cfg.train_steps, cfg.inference_steps);
    for fusion in FusionKind::ALL {
        let vs = nn::VarStore::new(Device::Cpu);
        let net = PolicyNet::new(&vs.root(), &cfg, fusion);
        let obs = obs_tensors(&cfg, 3, fusion.uses_audio());
        let (a, p, s) = net.encode_modalities(&obs);
        for x in [&a, &p, &s] {
            assert_eq!(
                x.size(),
                vec![3, cfg.n_obs as i64, cfg.d as i64],
                "{fusion}"
            );
        }
        let z = net.encode(&obs);
        assert_eq!(z.size(), vec![3, cfg.fused_dim(fusion) as i64], "{fusion}");
        let noise = Tensor::randn(
            [3, cfg.horizon as i64, cfg.action_dim as i64],
            (Kind::Float, Device::Cpu),
        );
        let t = Tensor::from_slice(&[0i64, 50, 99]);
        assert_eq!(
            net.unet.forward(&noise, &t, &z).size(),
            noise.size(),
            "{fusion}"
        );
        let x = tch::no_grad(|| net.sample_reference(&z, &noise, &ddim));
        assert_eq!(x.size(), noise.size());
        assert!(
            x.abs().max().double_value(&[]) <= 1.0 + 1e-6,
            "DDIM output is clipped to [-1, 1]"
        );
        // The audio must matter for every variant that uses it, and not exist for pc_state.
        if fusion.uses_audio() {
            let mut other = obs_tensors(&cfg, 3, true);
            other.points = obs.points.shallow_clone();
            other.state = obs.state.shallow_clone();
            let dz = (net.encode(&other) - &z).abs().max().double_value(&[]);
            assert!(dz > 1e-6, "{fusion}: audio has no effect on z");
        } else {
            assert!(net.audio.is_none());
        }
    }
}

/// Parameter counts equal those of the PyTorch reference (models/bench/torch_policy.py --count).
#[test]
fn parameter_counts_match_the_reference_network() {
    let _serial = init();
    let expected_cpu = [
        (FusionKind::PcState, 13_224_010),
        (FusionKind::Concat, 14_120_714),
        (FusionKind::Maniwav, 14_245_194),
        (FusionKind::Hierarchical, 14_234_058),
        (FusionKind::BbfmOnly, 14_183_754),
        (FusionKind::ImmOnly, 14_171_402),
    ];
    for (fusion, n) in expected_cpu {
        let vs = nn::VarStore::new(Device::Cpu);
        let _net = PolicyNet::new(&vs.root(), &PolicyConfig::cpu(), fusion);
        assert_eq!(parameter_count(&vs), n, "cpu/{fusion}");
    }
    let vs = nn::VarStore::new(Device::Cpu);
    let _net = PolicyNet::new(&vs.root(), &PolicyConfig::dp3(), FusionKind::Hierarchical);
    assert_eq!(parameter_count(&vs), 259_053_514, "dp3/hierarchical");
}

#[test]
fn ddim_recovers_the_clean_sample_from_a_perfect_model() {
    let _serial = init();
    let ddim = Ddim::new(100, 10);
    assert_eq!(
        ddim.timesteps(),
        vec![90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    );
    let acp = ddim.alphas_cumprod();
    // diffusers' squaredcos_cap_v2 betas for 100 steps.
    assert!((acp[0] - 0.999_369).abs() < 1e-5, "{}", acp[0]);
    assert!(acp[99] < 1e-3 && acp.windows(2).all(|w| w[1] < w[0]));
    let x0 = Tensor::from_slice(&[0.3f32, -0.8, 0.95, 0.0]).view([1, 2, 2]);
    let mut x = Tensor::randn([1, 2, 2], (Kind::Float, Device::Cpu)) * 3.0;
    for step in ddim.steps() {
        x = Ddim::step(&step, &x, &x0);
    }
    assert!((x - &x0).abs().max().double_value(&[]) < 1e-6);
}

#[test]
fn normaliser_maps_to_unit_range_and_keeps_constant_dims() {
    let _serial = init();
    let values = [0.0f32, 5.0, 2.0, 5.0, 4.0, 5.0];
    let n = LimitsNormaliser::fit(&values, 2);
    let x = Tensor::from_slice(&values).view([3, 2]);
    let y = n.normalise(&x);
    let y0: Vec<f32> = Vec::try_from(y.select(1, 0)).unwrap();
    assert_eq!(y0, vec![-1.0, 0.0, 1.0]);
    let y1: Vec<f32> = Vec::try_from(y.select(1, 1)).unwrap();
    assert_eq!(y1, vec![0.0, 0.0, 0.0], "a constant dimension maps to 0");
    let back = n.unnormalise(&y);
    assert!((back - x).abs().max().double_value(&[]) < 1e-6);
}

#[test]
fn one_batch_is_overfitted_to_near_zero_loss() {
    let _serial = init();
    let cfg = PolicyConfig::tiny();
    let mut trainer = Trainer::new(&cfg, FusionKind::Hierarchical, Device::Cpu, 1).unwrap();
    let obs = obs_tensors(&cfg, 4, true);
    let action = Tensor::rand(
        [4, cfg.horizon as i64, cfg.action_dim as i64],
        (Kind::Float, Device::Cpu),
    ) * 2.0
        - 1.0;
    let noise = Tensor::randn(action.size(), (Kind::Float, Device::Cpu));
    let batch = StepBatch {
        obs,
        action,
        t: vec![3, 30, 60, 95],
        noise,
    };
    let first = trainer.step_on(&batch, 1e-3).unwrap();
    let mut last = first;
    for _ in 0..100 {
        last = trainer.step_on(&batch, 1e-3).unwrap();
    }
    // Measured: 0.37 → 3.6e-4 after 100 steps, 6e-7 after 225.
    assert!(last < 0.01 * first && last < 2e-3, "loss {first} -> {last}");
}

/// A 1-D bimodal toy: with no information in the observation, half the demonstrations go to −0.5,
/// half to +0.5. A correct diffusion samples both modes, and little in between (a regressor
/// would answer 0).
#[test]
fn bimodal_toy_recovers_both_modes() {
    let _serial = init();
    let mut cfg = PolicyConfig::tiny();
    cfg.action_dim = 1;
    cfg.horizon = 4;
    cfg.n_action_exec = 2;
    cfg.down_dims = vec![32, 64];
    let mut trainer = Trainer::new(&cfg, FusionKind::PcState, Device::Cpu, 3).unwrap();
    let b = 32i64;
    let no_information = |b: i64| ObsTensors {
        mel: None,
        points: Tensor::zeros([b, 2, cfg.n_points as i64, 3], (Kind::Float, Device::Cpu)),
        state: Tensor::zeros([b, 2, cfg.state_dim as i64], (Kind::Float, Device::Cpu)),
    };
    let mut rng = avp_models::rng::SplitMix64::new(9);
    for step in 0..250u64 {
        let signs: Vec<f32> = (0..b)
            .map(|_| if rng.uniform() < 0.5 { -0.5 } else { 0.5 })
            .collect();
        let action = Tensor::from_slice(&signs)
            .view([b, 1, 1])
            .expand([b, cfg.horizon as i64, 1], false)
            .contiguous();
        let t: Vec<i64> = (0..b).map(|_| rng.below(100) as i64).collect();
        let noise = Tensor::from_slice(&rng.normals((b as usize) * cfg.horizon)).view([
            b,
            cfg.horizon as i64,
            1,
        ]);
        let lr = train::learning_rate(3e-3, step, 20, 250);
        let batch = StepBatch {
            obs: no_information(b),
            action,
            t,
            noise,
        };
        trainer.step_on(&batch, lr).unwrap();
    }
    let n = 200i64;
    let obs = no_information(n);
    let noise = Tensor::from_slice(&rng.normals((n as usize) * cfg.horizon)).view([
        n,
        cfg.horizon as i64,
        1,
    ]);
    let ddim = Ddim::new(cfg.train_steps, cfg.inference_steps);
    let x = tch::no_grad(|| {
        let z = trainer.net.encode(&obs);
        trainer.net.sample_reference(&z, &noise, &ddim)
    });
    let means: Vec<f32> = Vec::try_from(x.mean_dim(&[1i64, 2][..], false, Kind::Float)).unwrap();
    let hi = means.iter().filter(|&&m| (m - 0.5).abs() < 0.15).count();
    let lo = means.iter().filter(|&&m| (m + 0.5).abs() < 0.15).count();
    println!(
        "bimodal: {lo} near -0.5, {hi} near +0.5, {} elsewhere",
        n as usize - lo - hi
    );
    assert!(
        lo >= 40 && hi >= 40,
        "both modes must be sampled: {lo} / {hi}"
    );
    assert!(
        lo + hi >= 170,
        "samples must sit on the modes, not between: {lo} + {hi} of {n}"
    );
}

// ---------- training on a store, checkpoints, inference API ----------

fn write_store(path: &Path, cfg: &PolicyConfig, episodes: &[usize]) {
    let mut w = ReplayBufferWriter::create(path, cfg.n_points).unwrap();
    for (e, &len) in episodes.iter().enumerate() {
        let mut ep = Episode::new(cfg.n_points);
        for t in 0..len {
            let phase = t as f32 / len as f32;
            let cloud: Vec<f32> = (0..cfg.n_points * 3)
                .map(|i| ((i * 7 + t) % 13) as f32 * 0.01)
                .collect();
            let mut state = [0.0f32; 10];
            state[0] = 0.4 + 0.1 * phase;
            state[2] = 0.3 - 0.05 * phase + 0.01 * e as f32;
            state[3] = 1.0;
            state[7] = 1.0;
            state[9] = phase;
            let mut action = state;
            action[0] += 0.01;
            let mel: Vec<u8> = (0..640).map(|i| ((i + 3 * t) % 200) as u8).collect();
            ep.push(&Step {
                point_cloud: &cloud,
                state: &state,
                action: &action,
                audio_mel: &mel,
                onset: &[0; 10],
                onset_strength: &[0.0; 10],
            })
            .unwrap();
        }
        w.append_episode(
            &ep,
            &EpisodeMeta {
                task: "pour".into(),
                container: "cup_i".into(),
                seed: e as u64,
                outcome: 0.02,
            },
        )
        .unwrap();
    }
    w.finish().unwrap();
}

fn tiny_options(data: &Path, out: &Path, steps: u64) -> TrainOptions {
    let mut o = TrainOptions::new(
        vec![data.to_path_buf()],
        PolicyConfig::tiny(),
        FusionKind::Hierarchical,
        out,
    );
    o.steps = steps;
    o.batch_size = 4;
    o.warmup_steps = 2;
    o.checkpoint_every = 3;
    o.progress = false;
    o.lr = 1e-3;
    o
}

fn observation(policy: &Policy, k: f32) -> Observation {
    let s = policy.observation_shape();
    Observation {
        mel_db: (0..s.mel_len())
            .map(|i| -80.0 + (i % 50) as f32 + k)
            .collect(),
        point_cloud: (0..s.points_len())
            .map(|i| (i % 17) as f32 * 0.01)
            .collect(),
        state: (0..s.state_len())
            .map(|i| [0.42, 0.0, 0.28, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.5][i % 10])
            .collect(),
    }
}

#[test]
fn several_stores_train_as_one_after_the_other() {
    let _serial = init();
    let dir = tempfile::tempdir().unwrap();
    let cfg = PolicyConfig::tiny();
    let (a, b) = (dir.path().join("a.zarr"), dir.path().join("b.zarr"));
    write_store(&a, &cfg, &[10, 12]);
    write_store(&b, &cfg, &[9]);
    let one = TrainData::load(std::slice::from_ref(&a), &cfg, true).unwrap();
    let both = TrainData::load(&[a, b.clone()], &cfg, true).unwrap();
    assert_eq!(both.episodes, vec![0..10, 10..22, 22..31]);
    assert_eq!(both.n_steps(), 31);
    assert_eq!(&both.action[..one.action.len()], &one.action[..]);
    assert_eq!(both.audio_mel.len(), 31 * one.audio_mel.len() / 22);
    // The fingerprint, which a resumed training is held to, names both stores.
    let b_alone = TrainData::load(std::slice::from_ref(&b), &cfg, true).unwrap();
    assert_eq!(
        both.fingerprint,
        format!("{}+{}", one.fingerprint, b_alone.fingerprint)
    );
    assert!(TrainData::load(&[], &cfg, true).is_err());
}

#[test]
fn sampler_pads_by_repeating_episode_edges() {
    let _serial = init();
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d.zarr");
    let cfg = PolicyConfig::tiny();
    write_store(&data, &cfg, &[10, 12]);
    let d = TrainData::load(std::slice::from_ref(&data), &cfg, true).unwrap();
    let sampler = SequenceSampler::new(&d, &cfg);
    // starts from -(N_o-1) to L - H + N_a - 1: 10 - 8 + 3 + 1 + 1 = 7 and 9 windows.
    assert_eq!(sampler.len(), 7 + 9);
    let an = LimitsNormaliser::fit(&d.action, 10);
    let sn = LimitsNormaliser::fit(&d.state, 10);
    let (obs, action) = sampler.batch(&d, &[0, 7 + 8], &sn, &an, true);
    let state = obs.state.select(0, 0);
    // The first window starts one step before the episode: obs 0 repeats row 0.
    assert_eq!(
        state.get(0).sum(Kind::Float).double_value(&[]),
        state.get(1).sum(Kind::Float).double_value(&[])
    );
    // The last window of episode 1 runs past its end: its last actions repeat the last row.
    let a = action.select(0, 1);
    let last = a.get(cfg.horizon as i64 - 1);
    assert!(
        (a.get(cfg.horizon as i64 - 2) - &last)
            .abs()
            .max()
            .double_value(&[])
            == 0.0
    );
    assert_eq!(
        obs.mel.as_ref().unwrap().size(),
        vec![2, 2, cfg.audio_frames as i64, 64]
    );
    // Audio before the episode's first frame repeats it: window of row 0 is all frame 0.
    let mel0 = obs.mel.as_ref().unwrap().get(0).get(1);
    assert!(
        (mel0.get(0) - mel0.get(cfg.audio_frames as i64 - 10))
            .abs()
            .max()
            .double_value(&[])
            == 0.0
    );
}

#[test]
fn trained_checkpoint_reloads_to_identical_actions() {
    let _serial = init();
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d.zarr");
    write_store(&data, &PolicyConfig::tiny(), &[12, 15]);
    let out = dir.path().join("run");
    let report = train::train(&tiny_options(&data, &out, 6)).unwrap();
    assert_eq!(report.steps_done, 6);
    assert!(report.final_loss.is_finite());
    let a = Policy::load_with(&out, Device::Cpu, Precision::Reference).unwrap();
    let b = Policy::load_with(&out, Device::Cpu, Precision::Reference).unwrap();
    let obs = observation(&a, 0.0);
    let ca = a.act(&obs, 7).unwrap();
    assert_eq!(
        ca,
        b.act(&obs, 7).unwrap(),
        "same checkpoint, same seed → same chunk"
    );
    assert_eq!(ca, a.act(&obs, 7).unwrap(), "deterministic across calls");
    assert_ne!(ca, a.act(&obs, 8).unwrap(), "the seed matters");
    assert_eq!(ca.actions.len(), 8 * 10);
    assert_eq!(ca.executed().count(), 4);
    // Robot units: the actions live near the data (x ≈ 0.41..0.51), not in [-1, 1] units.
    let x: Vec<f32> = (0..8).map(|i| ca.action(i).unwrap()[0]).collect();
    assert!(x.iter().all(|v| (0.2..0.8).contains(v)), "{x:?}");
    let m = a.manifest();
    assert_eq!(m.step, 6);
    assert_eq!(m.fusion, FusionKind::Hierarchical);
    assert_eq!(m.dataset_fingerprint.len(), 32);
}

#[test]
fn resumed_training_matches_an_uninterrupted_run() {
    let _serial = init();
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d.zarr");
    write_store(&data, &PolicyConfig::tiny(), &[12, 15]);
    let straight = dir.path().join("straight");
    train::train(&tiny_options(&data, &straight, 6)).unwrap();
    let split = dir.path().join("split");
    let mut first_half = tiny_options(&data, &split, 6);
    first_half.stop_after = Some(4); // interrupted after a checkpoint-less step (checkpoints every 3)
    train::train(&first_half).unwrap();
    let mut resume = tiny_options(&data, &split, 6);
    resume.resume = true;
    let report = train::train(&resume).unwrap();
    assert_eq!(report.resumed_from, Some(4));
    assert_eq!(report.steps_done, 2);
    let a = Policy::load_with(&straight, Device::Cpu, Precision::Reference).unwrap();
    let b = Policy::load_with(&split, Device::Cpu, Precision::Reference).unwrap();
    let obs = observation(&a, 1.0);
    let (ca, cb) = (a.act(&obs, 1).unwrap(), b.act(&obs, 1).unwrap());
    let diff = ca
        .actions
        .iter()
        .zip(&cb.actions)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(diff < 1e-5, "resumed run differs by {diff}");
    // Bit for bit: the step-6 checkpoint's EMA weights, raw weights, AdamW moments and step
    // count (the fused AdamW kernel, the EMA lerp and each step's batch, all functions of the
    // saved state and (seed, step)).
    let at_6 = |out: &Path| checkpoint::checkpoints_dir(out).join("step_00000006");
    for file in [WEIGHTS_FILE, checkpoint::TRAIN_STATE_FILE] {
        let read = |out: &Path| {
            let mut t = Tensor::read_safetensors(at_6(out).join(file)).unwrap();
            t.sort_by(|a, b| a.0.cmp(&b.0));
            t
        };
        let (a, b) = (read(&straight), read(&split));
        let names = |t: &[(String, Tensor)]| t.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
        assert_eq!(names(&a), names(&b), "{file}");
        assert!(a.iter().any(|(n, _)| n.starts_with("adam_m/")) || file == WEIGHTS_FILE);
        for ((name, x), (_, y)) in a.iter().zip(&b) {
            assert!(x.equal(y), "{file}: `{name}` differs after resuming");
        }
    }
}

#[test]
fn fine_tuning_starts_from_the_policy_and_keeps_its_normalisers() {
    let _serial = init();
    let dir = tempfile::tempdir().unwrap();
    let (first, second) = (dir.path().join("a.zarr"), dir.path().join("b.zarr"));
    let cfg = PolicyConfig::tiny();
    write_store(&first, &cfg, &[12, 15]);
    write_store(&second, &cfg, &[20, 9, 14]); // other limits: episode 2 sits 2 cm lower
    let base = dir.path().join("base");
    train::train(&tiny_options(&first, &base, 3)).unwrap();
    // With a zero learning rate a fine-tuning step changes nothing: the weights must be the
    // starting policy's exactly, and its normalisers too, not the new store's.
    let tuned = dir.path().join("tuned");
    let mut opts = tiny_options(&second, &tuned, 1);
    opts.lr = 0.0;
    opts.init_from = Some(base.join("policy"));
    train::train(&opts).unwrap();
    let fresh = dir.path().join("fresh");
    let mut fresh_opts = tiny_options(&second, &fresh, 1);
    fresh_opts.lr = 0.0;
    train::train(&fresh_opts).unwrap();
    let load = |out: &Path| Policy::load_with(out, Device::Cpu, Precision::Reference).unwrap();
    let (a, b, c) = (load(&base), load(&tuned), load(&fresh));
    let obs = observation(&a, 0.5);
    assert_eq!(a.act(&obs, 3).unwrap(), b.act(&obs, 3).unwrap());
    assert_ne!(a.act(&obs, 3).unwrap(), c.act(&obs, 3).unwrap());
    assert_eq!(b.manifest().state_normaliser, a.manifest().state_normaliser);
    assert_ne!(c.manifest().state_normaliser, a.manifest().state_normaliser);
    assert!(b
        .manifest()
        .init_from
        .as_deref()
        .unwrap()
        .ends_with("policy"));
    // A policy of another fusion cannot be the starting point.
    let mut other = tiny_options(&second, &dir.path().join("other"), 1);
    other.fusion = FusionKind::Concat;
    other.init_from = Some(base.join("policy"));
    let err = train::train(&other).unwrap_err().to_string();
    assert!(err.contains("not tiny / concat"), "{err}");
}

fn trained_policy_dir(dir: &Path) -> std::path::PathBuf {
    let data = dir.join("d.zarr");
    write_store(&data, &PolicyConfig::tiny(), &[12]);
    let out = dir.join("run");
    train::train(&tiny_options(&data, &out, 1)).unwrap();
    out.join("policy")
}

#[test]
fn bad_checkpoints_are_typed_errors() {
    let _serial = init();
    let dir = tempfile::tempdir().unwrap();
    let policy = trained_policy_dir(dir.path());
    let load = |p: &Path| Policy::load(p, Device::Cpu);
    assert!(load(&policy).is_ok());
    let copy = |name: &str| {
        let to = dir.path().join(name);
        std::fs::create_dir_all(&to).unwrap();
        for f in [MANIFEST_FILE, WEIGHTS_FILE] {
            std::fs::copy(policy.join(f), to.join(f)).unwrap();
        }
        to
    };
    let edit = |p: &Path, f: &dyn Fn(&mut serde_json::Value)| {
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(p.join(MANIFEST_FILE)).unwrap()).unwrap();
        f(&mut v);
        std::fs::write(p.join(MANIFEST_FILE), v.to_string()).unwrap();
    };

    assert!(matches!(
        load(&dir.path().join("nowhere")),
        Err(ModelError::Checkpoint(CheckpointError::NotFound(_)))
    ));

    let v = copy("version");
    edit(&v, &|m| m["format_version"] = 999.into());
    assert!(matches!(
        load(&v),
        Err(ModelError::Checkpoint(CheckpointError::Mismatch { .. }))
    ));

    let d = copy("width");
    edit(&d, &|m| m["config"]["d"] = 32.into());
    let err = load(&d).unwrap_err();
    assert!(
        matches!(
            err,
            ModelError::Checkpoint(CheckpointError::Mismatch { .. })
        ),
        "{err}"
    );

    let f = copy("fusion");
    edit(&f, &|m| m["fusion"] = "concat".into());
    assert!(matches!(
        load(&f),
        Err(ModelError::Checkpoint(CheckpointError::Mismatch { .. }))
    ));

    let g = copy("garbage");
    std::fs::write(g.join(MANIFEST_FILE), "{ not json").unwrap();
    assert!(matches!(
        load(&g),
        Err(ModelError::Checkpoint(CheckpointError::BadManifest { .. }))
    ));

    let c = copy("flipped");
    let mut bytes = std::fs::read(c.join(WEIGHTS_FILE)).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x55;
    std::fs::write(c.join(WEIGHTS_FILE), &bytes).unwrap();
    assert!(matches!(
        load(&c),
        Err(ModelError::Checkpoint(CheckpointError::Corrupt { .. }))
    ));

    // Truncated, with a manifest that vouches for the damaged file: safetensors itself refuses.
    let t = copy("truncated");
    let bytes = std::fs::read(t.join(WEIGHTS_FILE)).unwrap();
    std::fs::write(t.join(WEIGHTS_FILE), &bytes[..bytes.len() / 3]).unwrap();
    let sha = checkpoint::sha256_file(&t.join(WEIGHTS_FILE)).unwrap();
    edit(&t, &|m| m["weights_sha256"] = sha.clone().into());
    assert!(matches!(
        load(&t),
        Err(ModelError::Checkpoint(CheckpointError::Corrupt { .. }))
    ));
}

#[test]
fn bad_observations_are_typed_errors() {
    let _serial = init();
    let dir = tempfile::tempdir().unwrap();
    let policy = Policy::load(trained_policy_dir(dir.path()), Device::Cpu).unwrap();
    let good = observation(&policy, 0.0);
    assert!(policy.act(&good, 0).is_ok());
    let mut short = good.clone();
    short.state.pop();
    assert!(matches!(
        policy.act(&short, 0),
        Err(ModelError::Observation(ObservationError::Length {
            field: "state",
            ..
        }))
    ));
    let mut nan = good.clone();
    nan.point_cloud[5] = f32::NAN;
    assert!(matches!(
        policy.act(&nan, 0),
        Err(ModelError::Observation(ObservationError::NonFinite {
            field: "point_cloud",
            index: 5
        }))
    ));
    let mut inf = good.clone();
    inf.mel_db[0] = f32::INFINITY;
    assert!(matches!(
        policy.act(&inf, 0),
        Err(ModelError::Observation(ObservationError::NonFinite {
            field: "mel_db",
            ..
        }))
    ));
    let mut no_audio = good;
    no_audio.mel_db.clear();
    assert!(matches!(
        policy.act(&no_audio, 0),
        Err(ModelError::Observation(ObservationError::Length {
            field: "mel_db",
            ..
        }))
    ));
    assert!(avp_models::policy::parse_device("tpu").is_err());
}

/// Largest |fast − reference| over 2 seeds' chunks (normalised units, same noise) for a fast
/// `precision` on `engine`.
fn max_diff_vs_reference(
    policy: &mut Policy,
    obs: &ObsTensors,
    precision: Precision,
    engine: Engine,
) -> f64 {
    (0..2)
        .map(|seed| {
            let noise = policy.noise(seed);
            policy.set_precision(Precision::Reference);
            let reference = policy.sample_normalised(obs, &noise);
            policy.set_engine(precision, engine).unwrap();
            assert_eq!(policy.engine(), Some(engine));
            (policy.sample_normalised(obs, &noise) - reference)
                .abs()
                .max()
                .double_value(&[])
        })
        .fold(0.0, f64::max)
}

fn unit_manifest(cfg: &PolicyConfig, fusion: FusionKind) -> checkpoint::Manifest {
    let norm = LimitsNormaliser {
        min: vec![-1.0; 10],
        max: vec![1.0; 10],
    };
    checkpoint::Manifest::new(cfg, fusion, norm.clone(), norm)
}

/// The fast sampling paths against the f32 reference on the same noise, for the `cpu`
/// configuration (random weights: every layer contributes), on both engines.
#[test]
fn fast_paths_match_the_reference() {
    let _serial = init();
    tch::manual_seed(5);
    // Widths that put layers on all three libtorch paths: native f32 (64-channel level), bf16
    // GEMM (1024→64, 327 k weights) and bf16 GEMM with the split activation (512→512, 1.3 M
    // weights).
    let mut cfg = PolicyConfig::cpu();
    cfg.down_dims = vec![64, 512];
    let vs = nn::VarStore::new(Device::Cpu);
    let net = PolicyNet::new(&vs.root(), &cfg, FusionKind::Hierarchical);
    let manifest = unit_manifest(&cfg, FusionKind::Hierarchical);
    let mut policy = Policy::from_parts(vs, net, manifest, Precision::Reference);
    let obs = policy
        .observation_tensors(&observation(&policy, 2.0))
        .unwrap();
    for engine in [Engine::Libtorch, Engine::Native] {
        let f32_diff = max_diff_vs_reference(&mut policy, &obs, Precision::F32, engine);
        assert!(
            f32_diff < 1e-4,
            "{engine:?} f32 fast path differs by {f32_diff}"
        );
        let bf16_diff = max_diff_vs_reference(&mut policy, &obs, Precision::Bf16, engine);
        // int8 on the native engine needs AVX2 (libtorch runs it as f32).
        let int8_diff = (engine == Engine::Libtorch || NativeUnet::has_int8_weights())
            .then(|| max_diff_vs_reference(&mut policy, &obs, Precision::Int8, engine));
        let int8 = int8_diff.map_or("skipped (no AVX2)".into(), |d| format!("{d:.2e}"));
        println!(
            "{engine:?} fast f32: {f32_diff:.2e}, bf16: {bf16_diff:.2e}, int8: {int8} \
             (normalised units)"
        );
        assert!(
            bf16_diff <= 1e-2,
            "{engine:?} bf16 fast path differs by {bf16_diff}"
        );
        if let Some(d) = int8_diff {
            assert!(d <= 1e-2, "{engine:?} int8 fast path differs by {d}");
        }
    }
    // Policy::load / from_parts pick the native engine on an AVX-512 CPU for this width.
    policy.set_precision(Precision::fastest_for(Device::Cpu));
    assert_eq!(
        policy.engine(),
        Some(Engine::default_for(Device::Cpu, &cfg))
    );
}

/// The native engine (U-Net and point encoder) against the reference for every fusion variant
/// at the tiny configuration: f32 to summation order, bf16 within 1e-2 (with every convolution
/// in bf16, so that the bf16 kernels run), on 1 and 2 threads. The audio fusions alternate
/// between the two spectral summaries.
#[test]
fn native_engine_matches_the_reference_for_every_fusion() {
    let _serial = init();
    let base = PolicyConfig::tiny();
    let ddim = Ddim::new(base.train_steps, base.inference_steps);
    for (i, fusion) in FusionKind::ALL.into_iter().enumerate() {
        let cfg = PolicyConfig {
            audio_spectral: if i % 2 == 0 {
                avp_models::SpectralPooling::Positional
            } else {
                avp_models::SpectralPooling::MeanMax
            },
            ..base.clone()
        };
        tch::manual_seed(10 + i as i64);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = PolicyNet::new(&vs.root(), &cfg, fusion);
        // Position embeddings start at zero; random ones make the comparisons see them.
        tch::no_grad(|| {
            for (name, mut t) in vs.variables() {
                if name.ends_with("fusion.pos") {
                    t.copy_(&Tensor::randn_like(&t));
                }
            }
        });
        let mut policy =
            Policy::from_parts(vs, net, unit_manifest(&cfg, fusion), Precision::Reference);
        let obs = policy
            .observation_tensors(&observation(&policy, i as f32))
            .unwrap();
        let f32_diff = max_diff_vs_reference(&mut policy, &obs, Precision::F32, Engine::Native);
        assert!(
            f32_diff < 1e-4,
            "{fusion}: native f32 differs by {f32_diff}"
        );
        let bf16_diff = max_diff_vs_reference(&mut policy, &obs, Precision::Bf16, Engine::Native);
        assert!(
            bf16_diff <= 1e-2,
            "{fusion}: native bf16 differs by {bf16_diff}"
        );
        let int8_diff = if NativeUnet::has_int8_weights() {
            let d = max_diff_vs_reference(&mut policy, &obs, Precision::Int8, Engine::Native);
            assert!(d <= 1e-2, "{fusion}: native int8 differs by {d}");
            d
        } else {
            f64::NAN
        };
        let net = policy.net();
        let z = tch::no_grad(|| net.encode(&obs));
        let noise = policy.noise(3);
        let reference = tch::no_grad(|| net.sample_reference(&z, &noise, &ddim));
        let mut all_bf16 = 0.0f64;
        for precision in [Precision::F32, Precision::Bf16] {
            let unet =
                NativeUnet::with_rule(&net.unet, &cfg, &ddim, precision, Bf16Rule::all()).unwrap();
            for threads in [1, 2] {
                let x = unet.sample_tensor(&z, &noise, threads).unwrap();
                let d = (x - &reference).abs().max().double_value(&[]);
                let tol = if precision == Precision::F32 {
                    1e-4
                } else {
                    1e-2
                };
                assert!(
                    d <= tol,
                    "{fusion}: {precision:?} on {threads} threads: {d}"
                );
                if precision == Precision::Bf16 {
                    all_bf16 = all_bf16.max(d);
                }
            }
        }
        let points = obs.points.flatten(0, 1);
        let native_points = NativePointEncoder::new(&net.point).unwrap();
        let p_ref = tch::no_grad(|| net.point.forward(&points));
        for threads in [1, 2] {
            let p = native_points.forward(&points, threads).unwrap();
            let d = (p - &p_ref).abs().max().double_value(&[]);
            assert!(d < 1e-4, "{fusion}: native point encoder differs by {d}");
        }
        if let (Some(audio), Some(mel)) = (&net.audio, &obs.mel) {
            let mel = mel.flatten(0, 1);
            let native_audio = NativeAudioEncoder::new(audio).unwrap();
            let a_ref = tch::no_grad(|| audio.forward(&mel));
            for threads in [1, 2] {
                let a = native_audio.forward(&mel, threads).unwrap();
                assert_eq!(a.size(), a_ref.size());
                let d = (a - &a_ref).abs().max().double_value(&[]);
                assert!(d < 1e-4, "{fusion}: native audio encoder differs by {d}");
            }
            let wrong = mel.narrow(1, 0, mel.size()[1] - 1);
            assert!(native_audio.forward(&wrong, 1).is_err(), "a short window");
        }
        // The fusion on a batch of two observations (the second scaled, so rows differ).
        let (a, p, s) = tch::no_grad(|| net.encode_modalities(&obs));
        let two = |x: &Tensor| Tensor::cat(&[x.shallow_clone(), x * 0.5], 0);
        let (a, p, s) = (two(&a), two(&p), two(&s));
        let z_ref = tch::no_grad(|| net.fusion.forward(&a, &p, &s));
        let z = NativeFusion::new(&net.fusion)
            .unwrap()
            .forward(&a, &p, &s)
            .unwrap();
        assert_eq!(z.size(), z_ref.size());
        let d = (z - &z_ref).abs().max().double_value(&[]);
        assert!(d < 1e-4, "{fusion}: native fusion differs by {d}");
        println!(
            "{fusion}: native f32 {f32_diff:.1e}, bf16 {bf16_diff:.1e}, all-bf16 {all_bf16:.1e}, \
             int8 {int8_diff:.1e}"
        );
    }
}

/// The full `cpu` configuration on the native engine, as `avp bench policy` runs it.
#[test]
fn native_engine_matches_the_reference_on_the_cpu_config() {
    let _serial = init();
    tch::manual_seed(7);
    let cfg = PolicyConfig::cpu();
    let vs = nn::VarStore::new(Device::Cpu);
    let net = PolicyNet::new(&vs.root(), &cfg, FusionKind::Hierarchical);
    let manifest = unit_manifest(&cfg, FusionKind::Hierarchical);
    let mut policy = Policy::from_parts(vs, net, manifest, Precision::Reference);
    let obs = policy
        .observation_tensors(&observation(&policy, 1.0))
        .unwrap();
    assert_reduced_precisions_within_tolerance(&mut policy, &obs, "cpu config", 1e-2);
}

/// bf16 and int8 on the native engine within `tolerance` (normalised units) of the f32
/// reference.
fn assert_reduced_precisions_within_tolerance(
    policy: &mut Policy,
    obs: &ObsTensors,
    what: &str,
    tolerance: f64,
) {
    for precision in [Precision::Bf16, Precision::Int8] {
        if precision == Precision::Int8 && !NativeUnet::has_int8_weights() {
            println!("{what}: int8 SKIPPED (no AVX2)");
            continue;
        }
        let diff = max_diff_vs_reference(policy, obs, precision, Engine::Native);
        println!("{what}, native {precision:?}: {diff:.2e} (normalised units)");
        assert!(
            diff <= tolerance,
            "{what}: native {precision:?} differs by {diff} (tolerance {tolerance})"
        );
    }
}

/// Trained weights (the committed pour policy) have wider ranges per channel than a fresh
/// initialisation, which is where int8 rounding would show.
#[test]
fn reduced_precisions_keep_the_trained_pour_policy_within_tolerance() {
    let _serial = init();
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/policy/pour_small");
    let mut policy = Policy::load_with(&dir, Device::Cpu, Precision::Reference).unwrap();
    let obs = policy
        .observation_tensors(&observation(&policy, 3.0))
        .unwrap();
    // Ten DDIM steps through trained weights compound the rounding: measured 1.4e-2 for bf16
    // and 3.2e-2 for int8 (the default on AVX2, with which this policy's closed-loop figures
    // in the README were measured). 4e-2 normalised is at most 3.6 mm of position over its
    // action ranges (11 and 18 cm wide); a wider gap would show as a regression here.
    assert_reduced_precisions_within_tolerance(&mut policy, &obs, "pour_small", 4e-2);
}

#[test]
fn audio_pretraining_learns_and_loads_into_the_policy() {
    let _serial = init();
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d.zarr");
    write_store(&data, &PolicyConfig::tiny(), &[20, 20]);
    let file = dir.path().join("audio.safetensors");
    let (first, last) = train::pretrain_audio(&train::PretrainOptions {
        data: vec![data.clone()],
        config: PolicyConfig::tiny(),
        out_file: file.clone(),
        device: Device::Cpu,
        steps: 60,
        seed: 0,
        batch_size: 8,
        progress: false,
    })
    .unwrap();
    assert!(last < 0.5 * first, "reconstruction loss {first} -> {last}");
    let mut trainer = Trainer::new(
        &PolicyConfig::tiny(),
        FusionKind::Hierarchical,
        Device::Cpu,
        0,
    )
    .unwrap();
    let n = trainer.load_pretrained_encoders(&file).unwrap();
    assert!(n >= 10, "{n} tensors loaded");
    let saved = Tensor::read_safetensors(&file).unwrap();
    let (name, t) = saved.iter().find(|(n, _)| n == "audio.t1.weight").unwrap();
    let got = &trainer.ema_vs.variables()[name];
    assert!((got - t).abs().max().double_value(&[]) == 0.0);
    let mut no_audio =
        Trainer::new(&PolicyConfig::tiny(), FusionKind::PcState, Device::Cpu, 0).unwrap();
    assert!(matches!(
        no_audio.load_pretrained_encoders(&file),
        Err(ModelError::Checkpoint(CheckpointError::Mismatch { .. }))
    ));
}
