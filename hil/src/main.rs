//! `avp-hil`: the test bench binary. Each subcommand lives in its own library module; add one
//! by adding a variant to `Command` and a line to `dispatch`.

use std::process::ExitCode;

use avp_hil::error::HilError;
use avp_hil::{bench, collect, diagnose, render};
use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(
    name = "avp-hil",
    version,
    about = "The avp test bench: simulated pouring and cabinet tasks, experts, datasets"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Collect demonstrations into a DP3 replay buffer (Zarr v2).
    Collect(collect::CollectArgs),
    /// Draw an episode of a store: spectrogram with onsets, air column or door angle, path, cloud.
    Render(render::RenderArgs),
    /// Compare the expert with the blind and audio-only controllers (metric tables).
    Diagnose(diagnose::DiagnoseArgs),
    /// Measure speed: farthest-point sampling, or collection.
    Bench(bench::BenchArgs),
    /// The emulated MCU (in process, or the real firmware under QEMU) behind a serial device.
    Mcu(avp_hil::mcu_command::McuArgs),
    /// A learned policy in closed loop on the simulated tasks: metric table, JSON.
    Eval(avp_hil::policy_eval::EvalArgs),
    /// Checkpoint tools (export-f16).
    Policy(avp_hil::policy_eval::PolicyArgs),
    /// Does a policy's audio embedding hear the level (or the latch)? Linear read-out, R².
    Probe(avp_hil::probe::ProbeArgs),
}

fn dispatch(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Collect(a) => println!("{}", collect::run(&a)?),
        Command::Render(a) => {
            for f in render::run(&a)? {
                println!("{}", f.display());
            }
        }
        Command::Diagnose(a) => print!("{}", diagnose::table(&diagnose::run(&a)?)),
        Command::Bench(a) => println!("{}", bench::run(&a)?),
        Command::Mcu(a) => avp_hil::mcu_command::run(&a, &mut std::io::stdout().lock())?,
        Command::Eval(a) => print!("{}", avp_hil::policy_eval::run_eval_command(&a)?),
        Command::Policy(a) => print!("{}", avp_hil::policy_eval::run(&a)?),
        Command::Probe(a) => print!("{}", avp_hil::probe::run(&a)?),
    }
    Ok(())
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .init();
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) if e.kind() == clap::error::ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand => {
            let _ = e.print();
            return ExitCode::from(2);
        }
        Err(e) if !e.use_stderr() => {
            // --help and --version.
            let _ = e.print();
            return ExitCode::SUCCESS;
        }
        Err(e) => {
            let text = e.to_string();
            let first = text.lines().next().unwrap_or("bad usage");
            eprintln!(
                "avp-hil: {}",
                first.strip_prefix("error: ").unwrap_or(first)
            );
            return ExitCode::from(2);
        }
    };
    match dispatch(cli.command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let host_bad_input = e.is::<avp_host::BadInput>();
            let code = e
                .downcast_ref::<HilError>()
                .map_or(if host_bad_input { 2 } else { 1 }, HilError::exit_code);
            let msg = e.to_string().replace('\n', " ");
            eprintln!("avp-hil: {msg}");
            ExitCode::from(code)
        }
    }
}
