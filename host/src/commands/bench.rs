//! `avp bench policy`: milliseconds per action chunk at batch 1 and training samples per second.
//!
//! ```text
//! avp bench policy --config cpu|dp3|small --fusion NAME [--device cpu|cuda] [--threads N]
//!                  [--precision reference|f32|bf16|int8] [--engine native|libtorch] [--profile]
//!                  [--iters N] [--train-batch B] [--train-steps N] [--no-reference] [--json]
//! ```
use avp_models::bench::{bench_policy, BenchOptions};
use avp_models::{Engine, FusionKind, PolicyConfig, Precision};

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub what: What,
}

#[derive(Debug, clap::Subcommand)]
pub enum What {
    /// The diffusion policy: encoders + fusion + all DDIM steps per chunk, and training speed.
    Policy(PolicyArgs),
}

#[derive(Debug, clap::Args)]
pub struct PolicyArgs {
    /// cpu, dp3, small or tiny.
    #[arg(long, default_value = "cpu")]
    pub config: String,
    #[arg(long, default_value = "hierarchical")]
    pub fusion: String,
    /// cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// libtorch intra-op threads.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Sampling path: reference, f32, bf16 or int8 (default: the fastest for the device).
    #[arg(long)]
    pub precision: Option<String>,
    /// Engine of a fast path: native or libtorch (default: the faster for the configuration).
    #[arg(long)]
    pub engine: Option<String>,
    /// Timed chunks.
    #[arg(long, default_value_t = 20)]
    pub iters: usize,
    /// Training batch for the samples/s figure (0 skips it).
    #[arg(long, default_value_t = 16)]
    pub train_batch: usize,
    /// Timed training steps (after one warm-up step).
    #[arg(long, default_value_t = 3)]
    pub train_steps: usize,
    /// Also time each stage of one native U-Net step.
    #[arg(long)]
    pub profile: bool,
    /// Skip timing the f32 reference path.
    #[arg(long)]
    pub no_reference: bool,
    /// One JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    match args.what {
        What::Policy(p) => run_policy(p),
    }
}

fn run_policy(args: PolicyArgs) -> anyhow::Result<()> {
    let fusion: FusionKind = args.fusion.parse()?;
    let mut opts = BenchOptions::new(PolicyConfig::by_name(&args.config)?, fusion);
    opts.device = avp_models::policy::parse_device(&args.device)?;
    opts.threads = args.threads;
    opts.precision = args
        .precision
        .as_deref()
        .map(str::parse::<Precision>)
        .transpose()?;
    opts.engine = args
        .engine
        .as_deref()
        .map(str::parse::<Engine>)
        .transpose()?;
    opts.iters = args.iters.max(1);
    opts.train_batch = args.train_batch;
    opts.train_steps = args.train_steps;
    opts.compare_reference = !args.no_reference;
    opts.profile = args.profile;
    let r = bench_policy(&opts)?;
    if args.json {
        println!("{}", r.to_json());
        return Ok(());
    }
    let engine = r
        .engine
        .as_deref()
        .map(|e| format!(", {e} engine"))
        .unwrap_or_default();
    println!(
        "policy {} / {} on {} ({} threads, {} parameters, {} path{engine})",
        r.config, r.fusion, r.device, r.threads, r.parameters, r.precision
    );
    println!(
        "  ms per chunk: median {:.2}, p90 {:.2} ({} chunks, batch 1); CPU time per chunk {:.2} ms",
        r.ms_per_chunk_median, r.ms_per_chunk_p90, r.chunks_timed, r.cpu_ms_per_chunk_median
    );
    println!(
        "  encoders + fusion: median {:.2} ms; the rest is the U-Net's DDIM steps",
        r.encode_ms_median
    );
    if !r.unet_stages.is_empty() {
        let total: f64 = r.unet_stages.iter().map(|s| s.us).sum();
        println!("  one U-Net step, 1 thread, weights hot: {total:.0} µs");
        for s in &r.unet_stages {
            println!("    {:<24} {:>8.1} µs", s.stage, s.us);
        }
    }
    if let (Some(m), Some(d)) = (r.reference_ms_per_chunk_median, r.max_abs_diff_vs_reference) {
        println!("  f32 reference path: median {m:.2} ms; fast path within {d:.2e} of it (normalised units)");
    }
    println!(
        "  training: {:.1} samples/s (batch {})",
        r.train_samples_per_s, r.train_batch
    );
    if let Some(p) = &r.train_ms_per_step {
        println!(
            "  ms per training step: {:.1} = batch {:.1} + forward {:.1} + backward {:.1} + optimiser {:.1} + EMA {:.1}",
            p.total, p.batch, p.forward, p.backward, p.optimiser, p.ema
        );
        println!(
            "  CPU time per step {:.1} ms; {:.0} page faults per step",
            p.cpu, p.page_faults
        );
    }
    Ok(())
}
