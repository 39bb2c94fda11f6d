//! `avp`: the host controller binary.

use avp_host::commands::features::{run_features, run_onsets, FeaturesArgs, OnsetsArgs};
use avp_host::commands::listen::{self, ListenArgs};
use avp_host::commands::{bench, record, run as run_cmd, train};
use avp_host::BadInput;
use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// avp: an audio-informed diffusion-policy controller for a Franka Panda.
#[derive(Debug, Parser)]
#[command(name = "avp", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Per-hop edge features of a WAV file as CSV, exactly as the host receives them.
    Features(FeaturesArgs),
    /// Onset times of a WAV file in seconds, one per line.
    Onsets(OnsetsArgs),
    /// Live edge stream with statistics, from a serial device or a local microphone.
    Listen(ListenArgs),
    /// Train a policy on a replay buffer.
    Train(train::Args),
    /// Benchmarks (`avp bench policy …`).
    Bench(bench::Args),
    /// Run a policy on the robot (`--config robot.toml`), or draw a run log (`--plot`).
    Run(run_cmd::Args),
    /// Record kinesthetic demonstrations into a replay buffer (`--config robot.toml`).
    Record(record::Args),
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() {
                ExitCode::from(2)
            } else {
                ExitCode::SUCCESS
            };
        }
    };
    init_tracing();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if is_broken_pipe(&e) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("avp: {e:#}");
            ExitCode::from(if e.is::<BadInput>() { 2 } else { 1 })
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::new(stdout.lock());
    match cli.command {
        Command::Features(args) => run_features(&args, &mut out)?,
        Command::Onsets(args) => run_onsets(&args, &mut out)?,
        Command::Listen(args) => listen::run(&args, &mut out)?,
        Command::Train(args) => train::run(args)?,
        Command::Bench(args) => bench::run(args)?,
        Command::Run(args) => run_cmd::run(args)?,
        Command::Record(args) => record::run(args)?,
    }
    std::io::Write::flush(&mut out)?;
    Ok(())
}

/// `avp features x.wav | head` closes the pipe early: that is not a failure.
fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}

fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_env("AVP_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(filter)
        .init();
}
