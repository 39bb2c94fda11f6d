//! `avp-hil collect`: expert demonstrations in the DP3 replay-buffer layout (Zarr v2, written by
//! [`avp_dataset`]). Episodes run in parallel on all cores and are appended in order.
//! The store appears at its path only when complete (the writer works in `PATH.partial` and
//! renames at the end); an interrupted run is continued with `--resume`.
//!
//! Beside the zarr arrays, the store keeps one JSON file per episode under `hil/` (the
//! simulator's view: outcome details and the decisive state over time) for `avp-hil render`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use avp_dataset::{Episode, EpisodeMeta, ReplayBuffer, ReplayBufferWriter, Step};
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};

use crate::actors::actor::ScriptedActor;
use crate::actors::policy_actor::PolicyActor;
use crate::error::HilError;
use crate::eval::diagnose::Stats;
use crate::eval::policy_eval::{model_error, settings_for, PolicyPool};
use crate::loops::episode::{run_dagger_episode, run_noisy_episode, EpisodeResult};
use crate::loops::parallel::{default_threads, episode_seed, ordered_map};
use crate::sim::container::ContainerId;
use crate::sim::task::{Outcome, TaskKind};
use crate::sim::world::{EpisodeSpec, FRAMES_PER_STEP};

/// Arguments of `avp-hil collect`.
#[derive(Debug, Clone, clap::Args)]
pub struct CollectArgs {
    /// Task: pour or cabinet.
    #[arg(long)]
    pub task: TaskKind,
    /// Target container for pouring: i (training cup) … v.
    #[arg(long, default_value = "i")]
    pub container: ContainerId,
    /// Number of episodes (at least 1).
    #[arg(long)]
    pub episodes: usize,
    /// Seed of the run; episode k uses a seed derived from it.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output store (a directory, conventionally PATH.zarr).
    #[arg(long)]
    pub out: PathBuf,
    /// Replace an existing store (or an interrupted PATH.partial).
    #[arg(long)]
    pub overwrite: bool,
    /// Continue an interrupted collection from PATH.partial.
    #[arg(long, conflicts_with = "overwrite")]
    pub resume: bool,
    /// Controller that acts: expert (demonstrations), blind or audio-only.
    #[arg(long, default_value = "expert")]
    pub controller: ScriptedActor,
    /// Points per cloud.
    #[arg(long, default_value_t = 1024)]
    pub points: usize,
    /// DART noise injection: the controller's targets are perturbed at this level on their way
    /// to the robot while the dataset keeps the clean ones, so demonstrations show
    /// recoveries (0 = none, 1 = the recipe's; see `avp_hil::data::injection`).
    #[arg(long, default_value_t = 0.0)]
    pub noise: f64,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// DAgger: this policy (a checkpoint folder) acts and the expert labels every step,
    /// taking over from the first step the policy strays from its label, so the store holds
    /// the states the policy leads the robot into with the expert's corrections; train on it
    /// beside the expert's own demonstrations (`avp train --data A --data B`).
    #[arg(long)]
    pub dagger: Option<PathBuf>,
}

/// What a finished collection reports.
#[derive(Debug, Clone)]
pub struct CollectSummary {
    pub path: PathBuf,
    pub episodes: usize,
    pub newly_collected: usize,
    pub steps: usize,
    pub seconds: f64,
    pub metric: Stats,
    pub failures: usize,
}

impl std::fmt::Display for CollectSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let rate = self.newly_collected as f64 / self.seconds.max(1e-9);
        write!(
            f,
            "collected {} episodes ({} steps) in {:.1} s ({:.2} episodes/s) → {}; score {:.3} ± {:.3} (cm or S), {} failed",
            self.newly_collected,
            self.steps,
            self.seconds,
            rate,
            self.path.display(),
            self.metric.mean,
            self.metric.std,
            self.failures
        )
    }
}

/// The path where the writer keeps an unfinished store.
pub fn partial_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".partial");
    PathBuf::from(s)
}

fn looks_like_store(path: &Path) -> bool {
    path.join(".zgroup").is_file()
}

/// Checks the arguments and prepares the output location; returns the writer.
fn open_writer(args: &CollectArgs) -> Result<ReplayBufferWriter, HilError> {
    if args.episodes == 0 {
        return Err(HilError::BadInput("--episodes must be at least 1".into()));
    }
    if args.points == 0 {
        return Err(HilError::BadInput("--points must be at least 1".into()));
    }
    if !(args.noise.is_finite() && (0.0..=10.0).contains(&args.noise)) {
        return Err(HilError::BadInput(format!(
            "--noise must be a level between 0 and 10, got {}",
            args.noise
        )));
    }
    let out = &args.out;
    let partial = partial_path(out);
    if out.exists() {
        if !args.overwrite {
            return Err(HilError::BadInput(format!(
                "{}: already exists (pass --overwrite to replace it)",
                out.display()
            )));
        }
        if !looks_like_store(out) {
            return Err(HilError::BadInput(format!(
                "{}: exists and is not a zarr store; not replacing it",
                out.display()
            )));
        }
        std::fs::remove_dir_all(out).map_err(|e| HilError::io(out, e))?;
    }
    if partial.exists() && args.overwrite {
        std::fs::remove_dir_all(&partial).map_err(|e| HilError::io(&partial, e))?;
    }
    if args.resume {
        if !partial.exists() {
            return Err(HilError::BadInput(format!(
                "{}: nothing to resume",
                partial.display()
            )));
        }
        return Ok(ReplayBufferWriter::resume(out)?);
    }
    if partial.exists() {
        return Err(HilError::BadInput(format!(
            "{}: an interrupted collection is there (pass --resume to continue it or --overwrite to start again)",
            partial.display()
        )));
    }
    let parent = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    if !parent.is_dir() {
        return Err(HilError::BadInput(format!(
            "{}: no such directory",
            parent.display()
        )));
    }
    ReplayBufferWriter::create(out, args.points)
        .map_err(|e| HilError::BadInput(format!("{}: cannot write: {e}", out.display())))
}

/// Checks that a resumed store was collected with the same settings (seeds, task, container).
fn check_resumed(args: &CollectArgs, done: usize) -> Result<(), HilError> {
    if done == 0 {
        return Ok(());
    }
    let partial = partial_path(&args.out);
    let buf = ReplayBuffer::open(&partial)?;
    let name = container_name(args.task, args.container);
    for i in 0..done {
        let m = buf
            .episode_meta(i)
            .ok_or_else(|| HilError::Runtime(format!("episode {i}: no metadata")))?;
        if m.seed != episode_seed(args.seed, i) || m.task != args.task.name() || m.container != name
        {
            return Err(HilError::BadInput(format!(
                "{}: was collected with other settings (episode {i}: task {}, container {}, seed {})",
                partial.display(),
                m.task,
                m.container,
                m.seed
            )));
        }
    }
    // A store without sidecars was collected without noise or a learner.
    let first = read_sidecar(&partial, 0)?;
    let noise = first.as_ref().map_or(0.0, |s| s.noise);
    if noise != args.noise {
        return Err(HilError::BadInput(format!(
            "{}: was collected with --noise {noise}, not {}",
            partial.display(),
            args.noise
        )));
    }
    let learner = first.and_then(|s| s.learner);
    if learner != learner_name(args) {
        return Err(HilError::BadInput(format!(
            "{}: was collected with another --dagger policy ({})",
            partial.display(),
            learner.as_deref().unwrap_or("none")
        )));
    }
    if buf.n_points() != args.points {
        return Err(HilError::BadInput(format!(
            "{}: has {} points per cloud, not {}",
            partial.display(),
            buf.n_points(),
            args.points
        )));
    }
    Ok(())
}

/// The DAgger learner a sidecar names: the policy's path as given.
fn learner_name(args: &CollectArgs) -> Option<String> {
    args.dagger.as_ref().map(|p| p.display().to_string())
}

/// The container name recorded for an episode.
pub fn container_name(task: TaskKind, c: ContainerId) -> String {
    match task {
        TaskKind::Pour => c.dataset_name(),
        TaskKind::Cabinet => "cabinet".into(),
    }
}

/// Converts a recorded episode to the dataset's arrays.
pub fn to_dataset_episode(r: &EpisodeResult, n_points: usize) -> Result<Episode, HilError> {
    let mut ep = Episode::new(n_points);
    let mut cloud = Vec::with_capacity(n_points * 3);
    let mut mel = Vec::with_capacity(FRAMES_PER_STEP * 64);
    for s in &r.steps {
        cloud.clear();
        cloud.extend(s.point_cloud.iter().flatten());
        mel.clear();
        mel.extend(s.audio.mel_q.iter().flatten());
        let onset: Vec<u8> = s.audio.onset.iter().map(|&b| b as u8).collect();
        ep.push(&Step {
            point_cloud: &cloud,
            state: &s.state,
            action: &s.action,
            audio_mel: &mel,
            onset: &onset,
            onset_strength: &s.audio.onset_strength,
        })?;
    }
    Ok(ep)
}

/// The simulator's record of an episode, kept beside the arrays as `hil/episode_NNNNNN.json`
/// ([`sidecar_path`]): written by `collect`, read back ([`read_sidecar`]) by `--resume` (its
/// noise) and by `avp-hil render` (its trace).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sidecar {
    pub index: usize,
    pub task: String,
    pub container: String,
    pub seed: u64,
    pub controller: String,
    /// The `--noise` it was collected with.
    pub noise: f64,
    pub metric: f64,
    pub failed: bool,
    pub timed_out: bool,
    pub outcome: SidecarOutcome,
    /// What [`Sidecar::trace`] is.
    pub trace_name: TraceName,
    /// The decisive state at each step.
    pub trace: Vec<f64>,
    /// The DAgger learner (`--dagger`), if one acted.
    #[serde(default)]
    pub learner: Option<String>,
    /// The first steps the learner acted in, the expert only labelling them.
    #[serde(default)]
    pub learner_steps: usize,
}

/// The outcome's details (a JSON object of the task's fields).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum SidecarOutcome {
    Pour {
        air_column_m: f64,
        spilled_m3: f64,
        spilled: bool,
        poured_m3: f64,
    },
    Cabinet {
        d_slide_m: f64,
        d_disp_m: f64,
        theta_rot_rad: f64,
        latched: bool,
        max_opening_rad: f64,
        score: f64,
    },
}

/// The state a sidecar's trace follows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TraceName {
    /// Pouring: the air column above the liquid (m).
    AirColumnM,
    /// Cabinet: the door's angle (rad).
    DoorAngleRad,
}

/// The simulator's record of episode `index` of `r`.
pub fn sidecar(index: usize, r: &EpisodeResult, noise: f64, learner: Option<String>) -> Sidecar {
    let (trace_name, outcome) = match r.verdict.outcome {
        Outcome::Pour(p) => (
            TraceName::AirColumnM,
            SidecarOutcome::Pour {
                air_column_m: p.air_column_m,
                spilled_m3: p.spilled_m3,
                spilled: p.spilled,
                poured_m3: p.poured_m3,
            },
        ),
        Outcome::Cabinet(c) => (
            TraceName::DoorAngleRad,
            SidecarOutcome::Cabinet {
                d_slide_m: c.d_slide_m,
                d_disp_m: c.d_disp_m,
                theta_rot_rad: c.theta_rot_rad,
                latched: c.latched,
                max_opening_rad: c.max_opening_rad,
                score: c.score,
            },
        ),
    };
    Sidecar {
        index,
        task: r.spec.task.name().into(),
        container: container_name(r.spec.task, r.spec.container),
        seed: r.spec.seed,
        controller: r.controller.name().into(),
        noise,
        metric: r.verdict.metric(),
        failed: r.verdict.failed(),
        timed_out: r.verdict.timed_out,
        outcome,
        trace_name,
        trace: r.steps.iter().map(|s| s.trace).collect(),
        learner,
        learner_steps: r.learner_steps,
    }
}

/// The sidecar of episode `index` in the store at `store`: None when it has none (a store
/// from elsewhere), an error (exit 2) when the file is not a sidecar.
pub fn read_sidecar(store: &Path, index: usize) -> Result<Option<Sidecar>, HilError> {
    let path = sidecar_path(store, index);
    let text = match std::fs::read_to_string(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(HilError::io(&path, e)),
    };
    serde_json::from_str(&text)
        .map(Some)
        .map_err(|e| HilError::BadInput(format!("{}: not an episode record: {e}", path.display())))
}

/// Path of the sidecar of episode `index` inside a store directory.
pub fn sidecar_path(store: &Path, index: usize) -> PathBuf {
    store.join("hil").join(format!("episode_{index:06}.json"))
}

/// Drop the temporary files of sidecar writes that a kill interrupted.
fn remove_stale_temporaries(dir: &Path) -> Result<(), HilError> {
    let entries = std::fs::read_dir(dir).map_err(|e| HilError::io(dir, e))?;
    for path in entries.flatten().map(|e| e.path()) {
        if path.extension().is_some_and(|x| x == "tmp") {
            std::fs::remove_file(&path).map_err(|e| HilError::io(&path, e))?;
        }
    }
    Ok(())
}

/// The DAgger learner's copies, checked against the clouds the store records.
fn learner_pool(path: &Path, points: usize, threads: usize) -> Result<PolicyPool<'_>, HilError> {
    if threads > 1 {
        // Episodes run in parallel: one libtorch thread each.
        avp_models::set_num_threads(1);
    }
    let pool = PolicyPool::new(path, "cpu")?;
    let n = pool.with(|p| p.config().n_points)?;
    if n != points {
        return Err(HilError::BadInput(format!(
            "{}: the policy takes clouds of {n} points, not --points {points}",
            path.display()
        )));
    }
    Ok(pool)
}

/// Runs the collection.
pub fn run(args: &CollectArgs) -> Result<CollectSummary, HilError> {
    let threads = args.threads.unwrap_or_else(default_threads).max(1);
    if args.dagger.is_some() && args.controller != ScriptedActor::Expert {
        return Err(HilError::BadInput(
            "--dagger needs the expert as --controller (it labels the policy's steps)".into(),
        ));
    }
    // Loaded before the store is touched, so a policy that cannot serve leaves nothing behind.
    let learner = args
        .dagger
        .as_deref()
        .map(|path| learner_pool(path, args.points, threads))
        .transpose()?;
    let mut writer = open_writer(args)?;
    let done = writer.n_episodes();
    check_resumed(args, done)?;
    let partial = partial_path(&args.out);
    let sidecars = partial.join("hil");
    if !sidecars.is_dir() {
        std::fs::create_dir(&sidecars).map_err(|e| HilError::io(&sidecars, e))?;
        avp_dataset::durable::sync_dir(&partial).map_err(|e| HilError::io(&partial, e))?;
    }
    remove_stale_temporaries(&sidecars)?;
    let todo = args.episodes.saturating_sub(done);
    tracing::info!(task = %args.task, container = %args.container, todo, done, threads, "collecting");
    let bar = ProgressBar::new(args.episodes as u64).with_position(done as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} {msg} [{bar:30}] {pos}/{len} episodes, {elapsed} elapsed, eta {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    bar.set_message(format!(
        "{} {}",
        args.task,
        container_name(args.task, args.container)
    ));
    let start = Instant::now();
    let (mut metrics, mut failures, mut steps) = (Vec::new(), 0usize, 0usize);
    let simulate = |k: usize| -> Result<EpisodeResult, HilError> {
        let i = done + k;
        let spec = EpisodeSpec {
            task: args.task,
            container: args.container,
            seed: episode_seed(args.seed, i),
        };
        let Some(pool) = &learner else {
            return Ok(run_noisy_episode(
                spec,
                args.controller,
                args.points,
                true,
                args.noise,
            ));
        };
        pool.with(|policy| {
            let mut actor =
                PolicyActor::new(policy, settings_for(&spec, 1)).map_err(model_error)?;
            Ok(run_dagger_episode(
                spec,
                args.points,
                args.noise,
                &mut actor,
            ))
        })?
    };
    ordered_map(todo, threads, simulate, |k, r| -> Result<(), HilError> {
        let r = r?;
        let i = done + k;
        let ep = to_dataset_episode(&r, args.points)?;
        let meta = EpisodeMeta {
            task: args.task.name().into(),
            container: container_name(args.task, args.container),
            seed: r.spec.seed,
            outcome: r.verdict.metric(),
        };
        // Durable before the episode is published, so a finished episode has its sidecar.
        let side = sidecar_path(&partial, i);
        let text = serde_json::to_vec(&sidecar(i, &r, args.noise, learner_name(args)))
            .map_err(|e| HilError::Runtime(format!("episode {i}: {e}")))?;
        avp_dataset::durable::write_atomic(&side, &text).map_err(|e| HilError::io(&side, e))?;
        writer.append_episode(&ep, &meta)?;
        metrics.push(r.verdict.score());
        failures += r.verdict.failed() as usize;
        steps += ep.len();
        bar.inc(1);
        Ok(())
    })?;
    bar.finish_and_clear();
    let path = writer.finish()?;
    Ok(CollectSummary {
        path,
        episodes: args.episodes,
        newly_collected: todo,
        steps,
        seconds: start.elapsed().as_secs_f64(),
        metric: Stats::of(&metrics),
        failures,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn side(index: usize, outcome: SidecarOutcome, trace_name: TraceName) -> Sidecar {
        Sidecar {
            index,
            task: "cabinet".into(),
            container: "cabinet".into(),
            seed: 7,
            controller: "expert".into(),
            noise: 0.25,
            metric: 1.5,
            failed: false,
            timed_out: false,
            outcome,
            trace_name,
            trace: vec![0.0, 0.5, 1.0],
            learner: None,
            learner_steps: 0,
        }
    }

    #[test]
    fn sidecars_read_back_as_written_or_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir(dir.path().join("hil")).unwrap();
        let pour = SidecarOutcome::Pour {
            air_column_m: 0.02,
            spilled_m3: 0.0,
            spilled: false,
            poured_m3: 1e-4,
        };
        let cabinet = SidecarOutcome::Cabinet {
            d_slide_m: 0.0,
            d_disp_m: 0.01,
            theta_rot_rad: 0.0,
            latched: true,
            max_opening_rad: 1.2,
            score: 0.3,
        };
        let written = [
            side(0, pour, TraceName::AirColumnM),
            side(1, cabinet, TraceName::DoorAngleRad),
        ];
        for s in &written {
            let text = serde_json::to_string(s).unwrap();
            assert!(text.contains(r#""trace_name":""#), "{text}");
            std::fs::write(sidecar_path(dir.path(), s.index), text).unwrap();
        }
        for s in &written {
            assert_eq!(read_sidecar(dir.path(), s.index).unwrap().as_ref(), Some(s));
        }
        assert_eq!(read_sidecar(dir.path(), 2).unwrap(), None, "no sidecar");
        let text = std::fs::read_to_string(sidecar_path(dir.path(), 0)).unwrap();
        std::fs::write(
            sidecar_path(dir.path(), 3),
            text.replace("\"noise\"", "\"noize\""),
        )
        .unwrap();
        let e = read_sidecar(dir.path(), 3).unwrap_err();
        assert!(
            matches!(&e, HilError::BadInput(m) if m.contains("missing field `noise`")),
            "{e}"
        );
    }
}
