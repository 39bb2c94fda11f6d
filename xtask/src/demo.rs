//! `cargo xtask demo [--task pour|cabinet] [--episodes N]`: the main job. Realtime episodes on
//! the emulated robot, every part as deployed (`avp-hil eval --realtime`: the emulated MCU on a
//! pty, the emulated NUC over UDP, the simulated world, `avp run` as a child), each drawn by
//! `avp-hil eval --plot` as `target/demo/<policy>-i-<episode>.svg`. One episode is the demo;
//! `--episodes 10` is the benchmark: how many of 10 held-out episodes succeed.

use std::path::Path;
use std::time::Instant;

use crate::{cargo, run_in, Result};

/// The committed pouring policy (see its README for how it was made).
pub const DEMO_POLICY: &str = "assets/policy/pour_small";
/// The committed cabinet policy.
pub const CABINET_POLICY: &str = "assets/policy/cabinet_small";
/// Seed of the episodes: held out, as the policies were trained on seed 0's episodes.
const SEED: &str = "100";
/// The container of pouring episodes (the cabinet has one variant, which the bench calls i too).
const CONTAINER: &str = "i";

/// A task the demo runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Task {
    Pour,
    Cabinet,
}

impl Task {
    fn name(self) -> &'static str {
        match self {
            Task::Pour => "pour",
            Task::Cabinet => "cabinet",
        }
    }

    fn policy(self) -> &'static str {
        match self {
            Task::Pour => DEMO_POLICY,
            Task::Cabinet => CABINET_POLICY,
        }
    }
}

/// What `cargo xtask demo` was asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Demo {
    pub task: Task,
    pub episodes: usize,
}

/// The flags after `demo`, or None for anything else (a usage error).
pub fn parse(args: &[String]) -> Option<Demo> {
    let mut demo = Demo {
        task: Task::Pour,
        episodes: 1,
    };
    let (mut task, mut episodes) = (false, false);
    for pair in args.chunks(2) {
        match pair {
            [flag, value] if flag == "--task" && !task => {
                task = true;
                demo.task = match value.as_str() {
                    "pour" => Task::Pour,
                    "cabinet" => Task::Cabinet,
                    _ => return None,
                };
            }
            [flag, value] if flag == "--episodes" && !episodes => {
                episodes = true;
                demo.episodes = value.parse().ok().filter(|&n| n > 0)?;
            }
            _ => return None,
        }
    }
    Some(demo)
}

/// Builds the release binaries, runs the episodes and says how they went and where their
/// pictures are.
pub fn run(root: &Path, demo: Demo) -> Result {
    let (task, policy) = (demo.task.name(), demo.task.policy());
    if !root.join(policy).is_dir() {
        return Err(format!(
            "{policy} is missing: the {task} demo policy is not committed yet"
        ));
    }
    cargo(
        root,
        &[
            "build",
            "--release",
            "--package",
            "avp-host",
            "--package",
            "avp-hil",
            "--bins",
        ],
    )?;
    let text = |p: &Path| p.to_str().map(str::to_owned).ok_or("non-UTF-8 path");
    let bin = |name: &str| text(&root.join("target/release").join(name));
    let (avp, hil) = (bin("avp")?, bin("avp-hil")?);
    let out_dir = root.join("target/demo");
    // A fresh folder: the run's files are the demo's output.
    let _ = std::fs::remove_dir_all(&out_dir);
    let out = text(&out_dir)?;
    eprintln!(
        "\n== {n} {task} episode(s) from seed {SEED}: emulated MCU on a pty, emulated NUC over \
         UDP, simulated world, `avp run` with {policy} ==",
        n = demo.episodes
    );
    let json = format!("{out}/eval.jsonl");
    let began = Instant::now();
    run_in(
        root,
        &hil,
        &[
            "eval",
            "--task",
            task,
            "--container",
            CONTAINER,
            "--policy",
            policy,
            "--episodes",
            &demo.episodes.to_string(),
            "--seed",
            SEED,
            "--realtime",
            "--out",
            &out,
            "--json",
            &json,
            "--plot",
            &out,
        ],
    )?;
    let minutes = began.elapsed().as_secs_f64() / 60.0;
    let lines = std::fs::read_to_string(&json).map_err(|e| format!("{json}: {e}"))?;
    let succeeded = lines.lines().filter(|l| succeeded(l)).count();
    let name = Path::new(policy)
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or("bad policy path")?;
    if demo.episodes == 1 {
        // The robot's own view too: what `avp run --plot` draws from the run log alone.
        let log = format!("{out}/{name}-{CONTAINER}-0/run.jsonl");
        run_in(root, &avp, &["run", "--plot", &log, "--out", &out])?;
        eprintln!(
            "\nthe episode: {out}/{name}-{CONTAINER}-0.svg (its trace: .json beside it); \
             its run log as `avp run --plot` draws it: {out}/run.svg"
        );
    } else {
        eprintln!("\neach episode's picture: {out}/{name}-{CONTAINER}-<episode>.svg");
    }
    println!(
        "{succeeded} of {} {task} episode(s) succeeded ({minutes:.1} min; per episode: {json})",
        demo.episodes
    );
    Ok(())
}

/// Whether a line of `avp-hil eval --json` is an episode that succeeded: not failed (no spill,
/// the door shut and latched, in time) and with no error in the run (`avp run` failing, a
/// setpoint beyond a limit). serde_json writes it compactly, so the fields read as written
/// (`avp_hil::eval::policy_eval::EvalLine`, whose test holds it to these two strings).
fn succeeded(line: &str) -> bool {
    line.contains("\"failed\":false") && line.contains("\"error\":null")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(a: &[&str]) -> Vec<String> {
        a.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn flags_are_parsed_or_refused() {
        let pour = Demo {
            task: Task::Pour,
            episodes: 1,
        };
        assert_eq!(parse(&[]), Some(pour));
        assert_eq!(
            parse(&args(&["--episodes", "10", "--task", "cabinet"])),
            Some(Demo {
                task: Task::Cabinet,
                episodes: 10
            })
        );
        for bad in [
            &["--task"][..],
            &["--task", "fold"],
            &["--episodes", "0"],
            &["--episodes", "x"],
            &["--task", "pour", "--task", "cabinet"],
            &["--seed", "3"],
            &["pour"],
        ] {
            assert_eq!(parse(&args(bad)), None, "{bad:?}");
        }
    }

    #[test]
    fn a_success_is_neither_failed_nor_in_error() {
        assert!(succeeded(r#"{"error":null,"failed":false,"score":0.9}"#));
        assert!(!succeeded(r#"{"error":null,"failed":true}"#));
        assert!(!succeeded(
            r#"{"error":"avp run exited with 1","failed":false}"#
        ));
    }
}
