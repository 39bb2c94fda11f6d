//! The `avp-hil` command line: its clap parser lives here, on the library side, so that tests
//! can hold the READMEs' commands to it (`tests/tests/readme_commands.rs`).

use crate::{bench, data::collect, data::render, eval::diagnose};
use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(
    name = "avp-hil",
    version,
    about = "The avp test bench: simulated pouring and cabinet tasks, experts, datasets"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

// The subcommands; `main.rs` dispatches each to its library module.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Collect demonstrations into a DP3 replay buffer (Zarr v2).
    Collect(collect::CollectArgs),
    /// Draw an episode of a store: spectrogram with onsets, air column or door angle, path, cloud.
    Render(render::RenderArgs),
    /// Compare the expert with the blind and audio-only controllers (metric tables).
    Diagnose(diagnose::DiagnoseArgs),
    /// Measure speed: farthest-point sampling, or collection.
    Bench(bench::BenchArgs),
    /// The emulated MCU (in process, or the real firmware under QEMU) behind a serial device.
    Mcu(crate::mcu_command::McuArgs),
    /// A learned policy in closed loop on the simulated tasks: metric table, JSON.
    Eval(crate::eval::policy_eval::EvalArgs),
    /// Checkpoint tools (export-f16).
    Policy(crate::eval::policy_eval::PolicyArgs),
    /// Does a policy's audio embedding hear the level (or the latch)? Linear read-out, R².
    Probe(crate::eval::probe::ProbeArgs),
    /// The paper's Tables I–IV from one resumable run: collect, train every variant, evaluate.
    Experiment(crate::experiment::ExperimentArgs),
}
