//! `avp train`: train a policy on a replay buffer (and, optionally, pre-train its audio encoder
//! first, paper Section IV-A).
//!
//! ```text
//! avp train --data pour.zarr --fusion hierarchical --config cpu --out runs/pour \
//!           [--device cpu|cuda] [--steps N] [--seed S] [--resume] [--init-from POLICY]
//! ```
//! The trained policy is `OUT/policy/` (what `Policy::load` takes); periodic checkpoints, with the
//! optimiser state for `--resume`, are under `OUT/checkpoints/`.
use std::path::PathBuf;

use anyhow::Context;
use avp_models::train::{self, PretrainOptions, TrainOptions};
use avp_models::window::StateInput;
use avp_models::{FusionKind, PolicyConfig};

use crate::BadInput;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Replay buffer (Zarr v2, DP3 layout) to train on; repeat it to train on several, read
    /// one after the other (a DAgger store beside the expert's).
    #[arg(long, required = true)]
    pub data: Vec<PathBuf>,
    /// Fusion: pc_state, concat, maniwav, hierarchical, bbfm_only, imm_only.
    #[arg(long, default_value = "hierarchical")]
    pub fusion: String,
    /// Policy configuration: cpu, dp3 or small (tiny for smoke runs).
    #[arg(long, default_value = "cpu")]
    pub config: String,
    /// Override the configuration's audio spectral branch: mean_max or positional.
    #[arg(long)]
    pub audio_spectral: Option<String>,
    /// What the policy reads as the robot's state: measured (the pose), commanded (beside it
    /// the pose commanded the step before, libfranka's O_T_EE_d; in a store the previous row's
    /// action) or push_offset (beside it only how far that commanded position lies from the
    /// measured one).
    #[arg(long, default_value = "measured")]
    pub state_input: String,
    /// Output folder (policy/ and checkpoints/ go inside).
    #[arg(long)]
    pub out: PathBuf,
    /// cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Optimisation steps in total (a resumed run continues up to this count).
    #[arg(long, default_value_t = 3000)]
    pub steps: u64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Continue from the newest checkpoint in --out.
    #[arg(long)]
    pub resume: bool,
    #[arg(long, default_value_t = 64)]
    pub batch_size: usize,
    /// Peak learning rate (AdamW, cosine schedule after warm-up).
    #[arg(long, default_value_t = 1e-4)]
    pub lr: f64,
    #[arg(long, default_value_t = 500)]
    pub warmup_steps: u64,
    #[arg(long, default_value_t = 500)]
    pub checkpoint_every: u64,
    /// Start from pre-trained audio/proprioception encoder weights (safetensors).
    #[arg(long)]
    pub audio_pretrained: Option<PathBuf>,
    /// Fine-tune: start from this trained policy folder's weights and normalisers (an f16
    /// export is widened to f32), with a fresh optimiser on this run's schedule.
    #[arg(long)]
    pub init_from: Option<PathBuf>,
    /// Pre-train the audio encoder for this many steps first (writes OUT/audio_pretrain.safetensors).
    #[arg(long, default_value_t = 0)]
    pub pretrain_audio_steps: u64,
    /// libtorch intra-op threads (default: libtorch's choice).
    #[arg(long)]
    pub threads: Option<usize>,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

/// The stores trained on, for messages.
fn data_names(data: &[PathBuf]) -> String {
    let names: Vec<String> = data.iter().map(|p| p.display().to_string()).collect();
    names.join(", ")
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let mut config = PolicyConfig::by_name(&args.config)?;
    if let Some(name) = &args.audio_spectral {
        config.audio_spectral = name.parse()?;
    }
    config = config.with_state_input(args.state_input.parse::<StateInput>()?);
    let fusion: FusionKind = args.fusion.parse()?;
    let device = avp_models::policy::parse_device(&args.device)?;
    if let Some(n) = args.threads {
        avp_models::set_num_threads(n);
    }
    let mut audio_pretrained = args.audio_pretrained.clone();
    if args.pretrain_audio_steps > 0 {
        let out_file = args.out.join("audio_pretrain.safetensors");
        let (first, last) = train::pretrain_audio(&PretrainOptions {
            data: args.data.clone(),
            config: config.clone(),
            out_file: out_file.clone(),
            device,
            steps: args.pretrain_audio_steps,
            seed: args.seed,
            batch_size: args.batch_size,
            progress: !args.quiet,
        })
        .context("audio pre-training")?;
        eprintln!(
            "audio pre-training: reconstruction loss {first:.4} -> {last:.4}, saved {}",
            out_file.display()
        );
        audio_pretrained = Some(out_file);
    }
    let mut opts = TrainOptions::new(args.data.clone(), config, fusion, &args.out);
    opts.device = device;
    opts.steps = args.steps;
    opts.seed = args.seed;
    opts.resume = args.resume;
    opts.batch_size = args.batch_size;
    opts.lr = args.lr;
    opts.warmup_steps = args.warmup_steps;
    opts.checkpoint_every = args.checkpoint_every;
    opts.audio_pretrained = audio_pretrained;
    opts.init_from = args.init_from.clone();
    opts.progress = !args.quiet;
    // A damaged or hostile store or checkpoint is bad input: exit code 2.
    let report = train::train(&opts).map_err(|e| {
        let message = format!("training on {}: {e}", data_names(&args.data));
        if e.is_bad_input() {
            BadInput::msg(message)
        } else {
            anyhow::anyhow!(message)
        }
    })?;
    if let Some(step) = report.resumed_from {
        eprintln!("resumed from step {step}");
    }
    eprintln!(
        "trained {} steps ({} parameters), final loss {:.5}, {:.1} samples/s; policy in {}",
        report.steps_done,
        report.parameters,
        report.final_loss,
        report.samples_per_s,
        report.policy_dir.display()
    );
    Ok(())
}
