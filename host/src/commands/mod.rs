//! One module per `avp` subcommand: its clap arguments and its `run`.

pub mod bench;
pub mod features;
pub mod listen;
pub mod record;
pub mod run;
pub mod train;
