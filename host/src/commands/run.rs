//! `avp run --config robot.toml`: the policy on the robot (see [`crate::run`]), and
//! `avp run --plot LOG --out DIR` to draw a run log.

use std::path::PathBuf;
use std::time::Duration;

use crate::run::config::RunConfig;
use crate::run::runner::{self, RunError, RunOptions, RunReport};
use crate::safety::StopCause;
use crate::BadInput;

/// `avp run`
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The configuration file (every key is documented in host/examples/robot.toml).
    #[arg(long, value_name = "FILE", required_unless_present = "plot")]
    pub config: Option<PathBuf>,
    /// Stop after this many seconds (default: control.duration_s, else until Ctrl-C or `q`).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// No live status line on stderr.
    #[arg(long)]
    pub quiet: bool,
    /// Draw this run log (JSON lines) instead of running.
    #[arg(long, value_name = "LOG", requires = "out", conflicts_with = "config")]
    pub plot: Option<PathBuf>,
    /// Where `--plot` writes run.svg.
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
}

/// Positive, finite seconds, or exit 2.
pub(crate) fn duration_arg(d: Option<f64>) -> anyhow::Result<Option<Duration>> {
    match d {
        Some(s) if !(s.is_finite() && s > 0.0) => Err(BadInput::msg(format!(
            "--duration must be a positive number of seconds, got {s}"
        ))),
        Some(s) => Ok(Some(Duration::from_secs_f64(s))),
        None => Ok(None),
    }
}

fn classify(e: RunError) -> anyhow::Error {
    if e.is_bad_input() {
        BadInput::from_error(e)
    } else {
        anyhow::Error::new(e)
    }
}

/// Runs `avp run`.
pub fn run(args: Args) -> anyhow::Result<()> {
    if let (Some(log), Some(out)) = (&args.plot, &args.out) {
        let file = crate::run::plot::plot(log, out).map_err(BadInput::from_error)?;
        println!("{}", file.display());
        return Ok(());
    }
    let duration = duration_arg(args.duration)?;
    let path = args
        .config
        .as_ref()
        .ok_or_else(|| BadInput::msg("pass --config FILE"))?;
    let config = RunConfig::load(path).map_err(BadInput::from_error)?;
    config.check_build().map_err(BadInput::from_error)?;
    let policy = runner::policy_factory(&config).map_err(BadInput::from_error)?;
    let options = RunOptions {
        duration,
        quiet: args.quiet,
    };
    let handle = runner::start(config, policy, options).map_err(classify)?;
    let stop = handle.stop_handle();
    let on_signal = stop.clone();
    // A second handler cannot be installed in one process; the first one's stop still works.
    let _ = ctrlc::set_handler(move || on_signal.request(StopCause::CtrlC));
    let _keys = stop.stop_on_quit_key();
    eprintln!("avp: running; Ctrl-C or q + Enter stops smoothly");
    let report = handle.join().map_err(classify)?;
    eprintln!("avp: {}", summary(&report));
    Ok(())
}

/// One line about a finished run.
pub fn summary(r: &RunReport) -> String {
    let s = &r.stats;
    let holds = match r.holds.first() {
        None => "no hold".to_string(),
        Some((t, why)) => format!(
            "{} hold(s), first: {why} at +{:.2} s",
            r.holds.len(),
            t.0 - r.started.0
        ),
    };
    format!(
        "ran {:.1} s: {} chunks accepted, {} refused, {} late (mean {:.0} ms, max {:.0} ms), {} stale actions dropped; {holds}; stopped by {}",
        r.duration.0,
        s.chunks_accepted,
        s.chunks_rejected,
        s.late_chunks,
        s.mean_latency().0 * 1e3,
        s.max_latency.0 * 1e3,
        s.stale_actions,
        r.stopped_by.map_or("nothing".into(), |c| c.to_string()),
    )
}
