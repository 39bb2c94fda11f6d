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

/// The one line `avp` prints for an error: its context chain with each cause once. A
/// `thiserror` variant that shows its source in its own message (`"cannot start: {0}"` over a
/// `#[from]` field) would otherwise print that source twice.
pub fn error_line(error: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in error.chain() {
        let text = cause.to_string();
        // thiserror's `{0}` puts the source last: only a repeat at the end is dropped.
        if line.ends_with(&text) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&text);
    }
    line.replace('\n', " ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("the starting position is outside the workspace")]
    struct Outside;

    #[derive(Debug, thiserror::Error)]
    enum Run {
        #[error("cannot start: {0}")]
        Start(#[from] Outside),
    }

    #[test]
    fn an_error_line_names_each_cause_once() {
        let e = anyhow::Error::new(Run::from(Outside)).context("avp run");
        assert_eq!(
            format!("{e:#}"),
            "avp run: cannot start: the starting position is outside the workspace: \
             the starting position is outside the workspace"
        );
        assert_eq!(
            error_line(&e),
            "avp run: cannot start: the starting position is outside the workspace"
        );
        let chained = anyhow::anyhow!("no such file").context("reading robot.toml");
        assert_eq!(error_line(&chained), "reading robot.toml: no such file");
    }
}
