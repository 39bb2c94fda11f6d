//! One module per `avp` subcommand: its clap arguments and its `run`.

pub mod features;
pub mod listen;
