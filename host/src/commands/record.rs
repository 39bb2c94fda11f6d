//! `avp record --config robot.toml`: kinesthetic demonstrations (the arm guided by hand while
//! the NUC bridge streams its state) with all three modalities, into the replay buffer of
//! `[record] store` (see [`crate::run::record`] for what a step holds).
//!
//! Keys (a line on standard input): Enter ends the episode and starts the next, `q` + Enter
//! ends it and the recording. Ctrl-C interrupts: every finished episode is kept, the unfinished
//! one is dropped. Nothing is ever commanded to the robot.

use std::path::PathBuf;
use std::sync::mpsc::{self, Receiver};
use std::time::{Duration, Instant};

use avp_dataset::EpisodeMeta;

use crate::motion::Seconds;
use crate::robot_link::RobotLink;
use crate::run::config::{AudioSource, RunConfig};
use crate::run::observation::Sample;
use crate::run::record::{open_writer, Boundary, Progress, Recorder};
use crate::run::sources::{robot_sample, SourceEvent, Sources};
use crate::safety::{StopCause, StopHandle};
use crate::BadInput;

/// `avp record`
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The configuration file (every key is documented in host/examples/robot.toml).
    #[arg(long, value_name = "FILE")]
    pub config: PathBuf,
    /// Finish (as `q`) after this many seconds.
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// No live status line on stderr.
    #[arg(long)]
    pub quiet: bool,
}

/// Key presses as episode boundaries, stamped on arrival.
fn keys() -> Receiver<(Seconds, Boundary)> {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        use std::io::BufRead;
        for line in std::io::stdin().lock().lines() {
            let Ok(line) = line else { return };
            let b = if line.trim().eq_ignore_ascii_case("q") {
                Boundary::Finish
            } else {
                Boundary::Next
            };
            if tx.send((Seconds::now(), b)).is_err() || b == Boundary::Finish {
                return;
            }
        }
    });
    rx
}

/// Runs `avp record`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let duration = super::run::duration_arg(args.duration)?;
    let config = RunConfig::load(&args.config).map_err(BadInput::from_error)?;
    config.check_build().map_err(BadInput::from_error)?;
    let rec = config
        .require_record()
        .map_err(BadInput::from_error)?
        .clone();
    let n_points = config.point_cloud.n_points;
    let key = config.robot_key().map_err(BadInput::from_error)?;
    let robot = RobotLink::connect(config.robot.nuc.as_str(), &key)?;
    let (tx, samples) = mpsc::channel();
    let sources = Sources::start(&config, n_points, tx).map_err(|e| {
        if e.is_bad_input() {
            BadInput::from_error(e)
        } else {
            anyhow::Error::new(e)
        }
    })?;
    let writer = open_writer(&rec.store, n_points, rec.append)
        .map_err(|e| BadInput::from_error(config.error("record.store", e.to_string())))?;
    let meta = EpisodeMeta {
        task: rec.task.clone(),
        container: rec.container.clone(),
        seed: 0,
        outcome: f64::NAN,
    };
    let uses_audio = config.audio.source != AudioSource::None;
    let mut recorder = Recorder::new(
        writer,
        n_points,
        uses_audio,
        config.watchdog(),
        meta,
        Seconds::now(),
        true,
    );
    let stop = StopHandle::default();
    let on_signal = stop.clone();
    let _ = ctrlc::set_handler(move || on_signal.request(StopCause::CtrlC));
    let keys = keys();
    eprintln!(
        "avp: recording into {} ({} episodes there); Enter = next episode, q + Enter = finish, Ctrl-C = stop keeping finished episodes",
        rec.store.display(),
        recorder.episodes_in_store()
    );
    let mut deadline = duration.map(|d| Instant::now() + d);
    let mut failed: Option<String> = None;
    let mut last_seq = None;
    let mut status_at = Instant::now();
    // The episode whose first step was announced: steps begin once every sensor delivers.
    let mut announced = None;
    let interrupted = loop {
        for event in samples.try_iter() {
            match event {
                SourceEvent::Sample(s) => recorder.observe(s),
                SourceEvent::Failed { source, message } => {
                    failed.get_or_insert(format!("{source} failed: {message}"));
                }
            }
        }
        if failed.is_some() {
            break true;
        }
        if let Some(r) = robot.latest().filter(|r| last_seq != Some(r.state.seq)) {
            last_seq = Some(r.state.seq);
            if let Some(s) = robot_sample(&r) {
                recorder.observe(Sample::Robot(s));
            }
        }
        for (t, b) in keys.try_iter() {
            recorder.mark(t, b);
        }
        if deadline.is_some_and(|d| Instant::now() >= d) {
            recorder.mark(Seconds::now(), Boundary::Finish);
            deadline = None;
        }
        if stop.requested().is_some() {
            break true;
        }
        if recorder.advance(Seconds::now())? == Progress::Done {
            break false;
        }
        let episode = recorder.episodes_in_store() + 1;
        if recorder.current_steps() > 0 && announced != Some(episode) {
            announced = Some(episode);
            // Over the status line, which ends in a carriage return.
            let (start, end) = if args.quiet {
                ("", "")
            } else {
                ("\r", "\x1b[K")
            };
            eprintln!("{start}avp: episode {episode} started{end}");
        }
        if !args.quiet && status_at.elapsed() >= Duration::from_secs(1) {
            status_at = Instant::now();
            let s = recorder.stats();
            eprint!(
                "\rrecording: episode {} at {} steps | saved {} episodes ({} steps) | discarded {} | gaps {}\x1b[K",
                recorder.episodes_in_store() + 1,
                recorder.current_steps(),
                s.episodes,
                s.steps,
                s.discarded,
                s.gaps
            );
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    sources.stop();
    drop(robot);
    if !args.quiet {
        eprintln!();
    }
    let dropped = recorder.current_steps();
    let (path, stats) = if interrupted {
        recorder.abort()?
    } else {
        recorder.finish()?
    };
    let total = stats.resumed + stats.episodes;
    if interrupted {
        eprintln!(
            "avp: interrupted: {} holds {total} finished episodes ({} new, {} steps); the unfinished one ({dropped} steps) was dropped",
            path.display(),
            stats.episodes,
            stats.steps
        );
    } else {
        eprintln!(
            "avp: {} holds {total} episodes ({} new, {} steps)",
            path.display(),
            stats.episodes,
            stats.steps
        );
    }
    match failed {
        Some(why) => Err(anyhow::anyhow!(why)),
        None => Ok(()),
    }
}
