//! avp-hil: the bench that stands in for the robot, and the `avp-hil` binary's commands.
//!
//! It holds the simulated pouring and cabinet tasks (physics at 1 kHz, audio at 16 kHz through
//! the edge front end, a D455-like depth camera through the host's point-cloud preprocessing,
//! control at 10 Hz), the scripted experts and diagnostic controllers, the closed loops that
//! evaluate a policy, DP3-compatible demonstration datasets and the paper's experiments. The
//! emulated MCU and NUC the bench runs the host against are `avp-emulators`.
//!
//! One folder per role, bottom up: [`sim`] (the world and the tasks), [`actors`] (who acts:
//! scripted controllers and the learned policy), [`loops`] (how an episode is run), [`eval`]
//! (scores, tables, probes), [`data`] (datasets), [`experiment`] (Tables I–IV); and the
//! commands' own modules ([`cli`], [`bench`], [`mcu_command`]).

pub mod actors;
pub mod bench;
pub mod cli;
pub mod data;
pub mod error;
pub mod eval;
pub mod experiment;
pub mod loops;
pub mod mcu_command;
pub mod sim;
