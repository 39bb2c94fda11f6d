//! The `avp` command line: its clap parser lives here, on the library side, so that tests can
//! hold the README's commands to it (`tests/tests/readme_commands.rs`).

use crate::commands::features::{FeaturesArgs, OnsetsArgs};
use crate::commands::listen::ListenArgs;
use crate::commands::{bench, record, run, train};
use clap::{Parser, Subcommand};

/// avp: an audio-informed diffusion-policy controller for a Franka Panda.
#[derive(Debug, Parser)]
#[command(name = "avp", version, about)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

// The subcommands; `main.rs` dispatches each to its `commands` module.
#[derive(Debug, Subcommand)]
pub enum Command {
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
    Run(run::Args),
    /// Record kinesthetic demonstrations into a replay buffer (`--config robot.toml`).
    Record(record::Args),
}
