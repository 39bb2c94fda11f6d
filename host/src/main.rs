//! `avp`: the host controller binary.

use avp_host::cli::{Cli, Command};
use avp_host::commands::features::{run_features, run_onsets};
use avp_host::commands::{bench, listen, record, run as run_cmd, train};
use avp_host::BadInput;
use clap::Parser;
use std::process::ExitCode;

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
            eprintln!("avp: {}", avp_host::error_line(&e));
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
