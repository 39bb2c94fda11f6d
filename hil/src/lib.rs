//! avp-hil: the bench that stands in for the robot, and the `avp-hil` binary's commands.
//!
//! It holds the simulated pouring and cabinet tasks (physics at 1 kHz, audio at 16 kHz through
//! the edge front end, a D455-like depth camera through the host's point-cloud preprocessing,
//! control at 10 Hz), the scripted experts and diagnostic controllers, the emulated MCU and NUC,
//! the closed loops that evaluate a policy, and DP3-compatible demonstration datasets.
//!
//! The layers, bottom up: [`rng`], [`pose`], [`robot`], [`acoustics`], [`camera`],
//! [`container`], the tasks ([`pouring`], [`cabinet`] behind [`task::Task`]), the stepping
//! [`world`], the [`actor`]s ([`expert`], [`blind`], [`audio_only`] with their [`primitives`];
//! [`policy_actor`]), one [`episode`], and
//! the commands ([`collect`], [`diagnose`], [`render`], [`bench`], [`mcu_command`]). The
//! emulated MCU and NUC the bench runs the host against are `avp-emulators`.

pub mod acoustics;
pub mod actor;
pub mod audio_features;
pub mod audio_only;
pub mod bench;
pub mod blind;
pub mod cabinet;
pub mod camera;
pub mod cli;
pub mod collect;
pub mod container;
pub mod diagnose;
pub mod episode;
pub mod episode_end;
pub mod episode_plot;
pub mod episode_trace;
pub mod error;
pub mod experiment;
pub mod expert;
pub mod host_loop;
pub mod injection;
pub mod mcu_command;
pub mod mutual_information;
pub mod parallel;
pub mod policy_actor;
pub mod policy_eval;
pub mod pose;
pub mod pouring;
pub mod primitives;
pub mod probe;
pub mod realtime;
pub mod realtime_trace;
pub mod render;
pub mod rng;
pub mod robot;
pub mod score;
pub mod task;
pub mod world;
