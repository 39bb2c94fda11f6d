//! `avp-hil`: the test bench binary.

use clap::{Parser, Subcommand};
use std::process::ExitCode;

#[derive(Debug, Parser)]
#[command(name = "avp-hil", version, about = "The avp test bench")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The emulated MCU (in process, or the real firmware under QEMU) behind a serial device.
    Mcu(avp_hil::mcu::command::McuArgs),
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .init();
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
    let result = match cli.command {
        Command::Mcu(a) => avp_hil::mcu::command::run(&a, &mut std::io::stdout().lock()),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("avp-hil: {e:#}");
            ExitCode::from(if e.is::<avp_host::BadInput>() { 2 } else { 1 })
        }
    }
}
