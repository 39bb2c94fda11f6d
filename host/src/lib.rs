//! avp-host: the controller at the robot (edge and robot links, point clouds, the policy loop,
//! motion smoothing, safety) and the `avp` binary's commands.

pub mod audio_file;
pub mod cli;
pub mod commands;
pub mod edge_link;
pub mod figure;
pub mod microphone;
pub mod motion;
pub mod point_cloud;
pub mod robot_link;
pub mod run;
pub mod safety;

/// An error caused by what the user typed or gave us (exit code 2), as opposed to a runtime
/// failure (exit code 1).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct BadInput(pub String);

impl BadInput {
    /// Wraps a message as bad input.
    pub fn msg(message: impl Into<String>) -> anyhow::Error {
        anyhow::Error::new(BadInput(message.into()))
    }

    /// Wraps any error as bad input, keeping its message.
    pub fn from_error(error: impl std::fmt::Display) -> anyhow::Error {
        Self::msg(error.to_string())
    }
}
