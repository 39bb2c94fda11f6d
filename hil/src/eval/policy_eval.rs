//! Closed-loop evaluation of learned policies in the simulator (`avp-hil eval`), and a
//! half-precision export of a checkpoint (`avp-hil policy export-f16`) small enough to commit.
//!
//! `avp-hil eval` runs each episode through the host's own controller in virtual time
//! ([`crate::loops::host_loop`], `--loop host`, the default), or through the direct experimental path
//! below (`--loop direct`).
//!
//! Both are [`crate::loops::episode`]'s closed loop (the same time limit, end rule, settling and
//! verdict), with the host's controller or a [`PolicyActor`] as its setting, on a fresh
//! [`World`] per episode; episode `i` of a run seeded `S` uses the same seed as
//! `avp-hil collect`/`diagnose` with `--seed S`, so a policy, the expert and the diagnostic
//! controllers are compared on the same episodes (and a training store collected with seed `S`
//! is evaluated on exactly its own episodes: use another seed for held-out ones).
//!
//! The direct path sets targets at 10 Hz (no Ruckig, no safety, no wire; see
//! [`crate::actors::policy_actor`]).
//! [`run_policy_episode`] and [`evaluate`] are the building blocks to call from elsewhere.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

use avp_host::motion::Seconds;
use avp_models::checkpoint::{self, MANIFEST_FILE, WEIGHTS_FILE};
use avp_models::policy::{parse_device, Policy};
use avp_models::ModelError;

use crate::actors::actor::ScriptedActor;
use crate::actors::policy_actor::{PolicyActor, PolicySettings, PolicyStats};
use crate::error::HilError;
use crate::eval::diagnose::{self, parse_containers, Row, Stats};
use crate::eval::episode_trace::EpisodeTrace;
use crate::eval::score::Verdict;
use crate::loops::episode::{noise_seed, run_loop, Ending, StepRecord};
use crate::loops::host_loop::{self, HostLoopSettings};
use crate::loops::parallel::{default_threads, episode_seed, ordered_map};
use crate::loops::realtime::{self, RealtimeEpisode, RealtimeOptions};
use crate::sim::container::ContainerId;
use crate::sim::task::{Outcome, TaskKind};
use crate::sim::world::{EpisodeSpec, World};

/// A model error as the bench reports it (bad input: exit code 2).
pub fn model_error(e: ModelError) -> HilError {
    if e.is_bad_input() {
        HilError::BadInput(e.to_string())
    } else {
        HilError::Runtime(e.to_string())
    }
}

/// One episode of a policy.
#[derive(Debug, Clone)]
pub struct PolicyEpisode {
    pub spec: EpisodeSpec,
    pub verdict: Verdict,
    /// Control steps run.
    pub n_steps: usize,
    pub stats: PolicyStats,
    /// The steps, when recorded.
    pub steps: Vec<StepRecord>,
    /// What happened over time (host-loop episodes, when asked for).
    pub trace: Option<EpisodeTrace>,
}

/// The controller settings for an episode: diffusion noise seeded from the episode's seed.
pub fn settings_for(spec: &EpisodeSpec, replan_every: usize) -> PolicySettings {
    PolicySettings {
        replan_every,
        seed: noise_seed(spec),
    }
}

/// Runs `policy` for one episode (clouds of the policy's N points) in the direct loop, ending
/// as `ending` says; `record` keeps every step.
pub fn run_policy_episode(
    policy: &Policy,
    spec: EpisodeSpec,
    settings: PolicySettings,
    ending: Ending,
    record: bool,
) -> Result<PolicyEpisode, ModelError> {
    let mut controller = PolicyActor::new(policy, settings)?;
    let mut world = World::new(spec, policy.config().n_points);
    let ran = run_loop(&mut world, &mut controller, ending, record, None);
    Ok(PolicyEpisode {
        spec,
        verdict: ran.verdict,
        n_steps: ran.n_steps,
        stats: controller.stats().clone(),
        steps: ran.steps,
        trace: None,
    })
}

/// How an episode closes the loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LoopMode {
    /// Through the host's controller in virtual time, answers `latency` after each request,
    /// a request every `replan_every` control periods; `trace` keeps each episode's
    /// [`EpisodeTrace`].
    Host {
        latency: Seconds,
        replan_every: usize,
        trace: bool,
        /// Episode time limit (s) when shorter than the task's own.
        max_s: Option<f64>,
    },
    /// The direct path: targets at 10 Hz, a chunk every `replan_every` steps.
    Direct { replan_every: usize },
}

/// One episode through the host's controller ([`crate::loops::host_loop`]).
pub fn run_host_episode(
    policy: &mut Policy,
    spec: EpisodeSpec,
    latency: Seconds,
    replan_every: usize,
    trace: bool,
    max_s: Option<f64>,
) -> Result<PolicyEpisode, HilError> {
    let mut world = World::new(spec, policy.config().n_points);
    let settings = HostLoopSettings {
        latency,
        seed: settings_for(&spec, 1).seed,
        ending: Ending {
            max_s,
            ..Ending::for_task(spec.task)
        },
        trace,
        replan_every,
    };
    let ep = host_loop::run_episode(policy, &mut world, &settings)?;
    let c = ep.controller;
    tracing::debug!(
        accepted = c.chunks_accepted,
        refused = c.chunks_rejected,
        late = c.late_chunks,
        stale = c.stale_actions,
        hold = ?ep.hold,
        "host-loop episode"
    );
    let mut stats = ep.policy;
    if stats.error.is_none() && c.chunks_rejected > 0 {
        stats.error = Some(format!(
            "{} chunk(s) refused by the controller",
            c.chunks_rejected
        ));
    }
    Ok(PolicyEpisode {
        spec,
        verdict: ep.verdict,
        n_steps: (ep.duration_s * f64::from(crate::sim::world::CONTROL_HZ)).round() as usize,
        stats,
        steps: Vec::new(),
        trace: ep.trace,
    })
}

/// Loads a checkpoint folder (or a training output folder with `policy/` inside).
pub fn load_policy(path: &Path, device: &str) -> Result<Policy, HilError> {
    let device = parse_device(device).map_err(model_error)?;
    Policy::load(path, device).map_err(|e| match model_error(e) {
        HilError::BadInput(m) => HilError::BadInput(format!("{}: {m}", path.display())),
        HilError::Runtime(m) => HilError::Runtime(format!("{}: {m}", path.display())),
        other => other,
    })
}

/// Copies of one checkpoint for episodes on several threads: an episode borrows a spare copy,
/// or loads another when every copy is in use, and gives it back.
pub struct PolicyPool<'a> {
    path: &'a Path,
    device: &'a str,
    spare: Mutex<Vec<Policy>>,
}

impl<'a> PolicyPool<'a> {
    /// A pool holding the checkpoint at `path` once (loaded now, so a bad path fails first).
    pub fn new(path: &'a Path, device: &'a str) -> Result<Self, HilError> {
        let first = load_policy(path, device)?;
        Ok(Self {
            path,
            device,
            spare: Mutex::new(vec![first]),
        })
    }

    /// Runs `f` with a copy of the policy to itself.
    pub fn with<R>(&self, f: impl FnOnce(&mut Policy) -> R) -> Result<R, HilError> {
        let spare = self
            .spare
            .lock()
            .map_err(|_| HilError::Runtime("policy pool poisoned".into()))?
            .pop();
        let mut policy = match spare {
            Some(p) => p,
            None => load_policy(self.path, self.device)?,
        };
        let result = f(&mut policy);
        if let Ok(mut spare) = self.spare.lock() {
            spare.push(policy);
        }
        Ok(result)
    }
}

/// Runs `episodes` episodes (seeds as `collect`/`diagnose` with `seed`) of the checkpoint at
/// `path` on `threads` threads, each with its own copy of the policy; results in episode order.
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    path: &Path,
    device: &str,
    task: TaskKind,
    container: ContainerId,
    episodes: usize,
    seed: u64,
    mode: LoopMode,
    threads: usize,
) -> Result<Vec<PolicyEpisode>, HilError> {
    let pool = PolicyPool::new(path, device)?;
    let run = |i: usize| -> Result<PolicyEpisode, HilError> {
        let spec = EpisodeSpec {
            task,
            container,
            seed: episode_seed(seed, i),
        };
        pool.with(|policy| match mode {
            LoopMode::Direct { replan_every } => run_policy_episode(
                policy,
                spec,
                settings_for(&spec, replan_every),
                Ending::for_task(spec.task),
                false,
            )
            .map_err(model_error),
            LoopMode::Host {
                latency,
                replan_every,
                trace,
                max_s,
            } => run_host_episode(policy, spec, latency, replan_every, trace, max_s),
        })?
    };
    let mut out = Vec::with_capacity(episodes);
    ordered_map(episodes, threads, run, |i, r| -> Result<(), HilError> {
        let e = r?;
        tracing::info!(
            episode = i,
            score = e.verdict.score(),
            steps = e.n_steps,
            "policy episode"
        );
        out.push(e);
        Ok(())
    })?;
    Ok(out)
}

/// One row of the table: a named controller (a checkpoint or a scripted one) on one container.
#[derive(Debug, Clone)]
pub struct PolicyRow {
    pub name: String,
    /// The metrics, as `avp-hil diagnose` computes them (its `controller` field is not used).
    pub row: Row,
    /// Control steps per episode.
    pub steps: Stats,
    /// Mean wall time per chunk (ms); NaN for scripted controllers.
    pub ms_per_chunk: f64,
    /// Episodes whose policy failed (and held still).
    pub errors: usize,
}

/// Summarises policy episodes.
pub fn summarise(
    name: &str,
    task: TaskKind,
    container: ContainerId,
    eps: &[PolicyEpisode],
) -> PolicyRow {
    let verdicts: Vec<Verdict> = eps.iter().map(|e| e.verdict).collect();
    let c = (task == TaskKind::Pour).then_some(container);
    let chunks: usize = eps.iter().map(|e| e.stats.chunks).sum();
    let secs: f64 = eps.iter().map(|e| e.stats.inference_s).sum();
    PolicyRow {
        name: name.to_string(),
        row: diagnose::summarise(task, c, ScriptedActor::Expert, &verdicts),
        steps: Stats::of(&eps.iter().map(|e| e.n_steps as f64).collect::<Vec<_>>()),
        ms_per_chunk: if chunks > 0 {
            1e3 * secs / chunks as f64
        } else {
            f64::NAN
        },
        errors: eps.iter().filter(|e| e.stats.error.is_some()).count(),
    }
}

/// The table as Markdown.
pub fn table(rows: &[PolicyRow]) -> String {
    let mut s = String::new();
    let ms = |x: f64| {
        if x.is_finite() {
            format!("{x:.0}")
        } else {
            "-".into()
        }
    };
    for task in [TaskKind::Pour, TaskKind::Cabinet] {
        let rows: Vec<&PolicyRow> = rows.iter().filter(|r| r.row.task == task).collect();
        if rows.is_empty() {
            continue;
        }
        if !s.is_empty() {
            s.push('\n');
        }
        let header = format!(
            "| container | controller | {} | steps | ms/chunk | errors | n |",
            diagnose::task_columns(task)
        );
        let _ = writeln!(s, "{header}\n{}", diagnose::separator(&header));
        for r in rows {
            let c = r.row.container.map_or("-", |c| c.numeral());
            let _ = writeln!(
                s,
                "| {c} | {} | {} | {:.0} | {} | {} | {} |",
                r.name,
                diagnose::task_cells(&r.row),
                r.steps.mean,
                ms(r.ms_per_chunk),
                r.errors,
                r.row.score.n
            );
        }
    }
    s
}

/// `avp-hil policy …`.
#[derive(Debug, Clone, clap::Args)]
pub struct PolicyArgs {
    #[command(subcommand)]
    pub command: PolicyCommand,
}

/// The subcommands of `avp-hil policy`.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum PolicyCommand {
    /// Write a checkpoint's weights as f16 (half the size; loads into the f32 network).
    ExportF16(ExportArgs),
}

/// How `avp-hil eval` closes the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LoopKind {
    /// The host's controller (Ruckig, safety, latency compensation) in virtual time.
    Host,
    /// Targets at 10 Hz straight into the simulator (quick experiments).
    Direct,
}

/// Arguments of `avp-hil eval`.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// Checkpoint folders (or training output folders), comma-separated; one row each.
    #[arg(long, required = true, value_delimiter = ',')]
    pub policy: Vec<PathBuf>,
    /// Task: pour or cabinet.
    #[arg(long, default_value = "pour")]
    pub task: TaskKind,
    /// Target containers for pouring (comma-separated, e.g. i,ii or all).
    #[arg(long, default_value = "i", value_delimiter = ',')]
    pub container: Vec<String>,
    /// Episodes per checkpoint and container.
    #[arg(long, default_value_t = 20)]
    pub episodes: usize,
    /// Seed of the run: the same episodes as `avp-hil collect`/`diagnose` with this seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// How the loop is closed.
    #[arg(long = "loop", value_enum, default_value_t = LoopKind::Host)]
    pub loop_kind: LoopKind,
    /// `--loop host`: virtual time from an inference request to its answer (ms).
    #[arg(long, default_value_t = 0.0)]
    pub latency_ms: f64,
    /// Control steps between chunks (1 = re-plan every step, up to N_a); `--loop host` as
    /// `avp run`'s `[control] replan_every`.
    #[arg(long, default_value_t = 1)]
    pub replan_every: usize,
    /// Run the deployment path in real time instead: the emulated MCU behind a pty, the
    /// emulated NUC over UDP and `avp run` as separate processes, one episode at a time.
    #[arg(long)]
    pub realtime: bool,
    /// `--realtime`: the real firmware under QEMU as the MCU (else its core in process).
    #[arg(long, requires = "realtime")]
    pub qemu: bool,
    /// `--realtime`: each episode's configuration, run log and `avp run` output go in
    /// OUT/<policy>-<container>-<episode>/.
    #[arg(long, default_value = "target/eval")]
    pub out: PathBuf,
    /// Scripted controllers to run on the same episodes (comma-separated, e.g. expert,blind).
    #[arg(long, value_delimiter = ',')]
    pub baselines: Vec<ScriptedActor>,
    /// cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Episodes in parallel, each with its own copy of the policy (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// libtorch intra-op threads per process.
    #[arg(long, default_value_t = 1)]
    pub torch_threads: usize,
    /// Also write every episode's outcome as JSON lines here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Draw each policy episode (and write its trace as JSON) into this folder, as
    /// DIR/<policy>-<container>-<episode>.svg (`--loop host` or `--realtime`).
    #[arg(long)]
    pub plot: Option<PathBuf>,
}

/// Arguments of `avp-hil policy export-f16`.
#[derive(Debug, Clone, clap::Args)]
pub struct ExportArgs {
    /// Checkpoint folder (or training output folder) to convert.
    #[arg(long)]
    pub policy: PathBuf,
    /// Output checkpoint folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Replace an existing output folder.
    #[arg(long)]
    pub overwrite: bool,
    /// Tensors whose names start with one of these prefixes stay in f32 (comma-separated;
    /// `assets/policy/cabinet_small` keeps `unet.final,unet.step`, see its README).
    #[arg(long, value_delimiter = ',')]
    pub keep_f32: Vec<String>,
}

/// Runs `avp-hil policy …` and returns what to print.
pub fn run_policy_command(args: &PolicyArgs) -> Result<String, HilError> {
    match &args.command {
        PolicyCommand::ExportF16(a) => {
            let r = export_f16(&a.policy, &a.out, a.overwrite, &a.keep_f32)?;
            Ok(format!(
                "wrote {} ({} bytes of weights, {} tensors, {} kept in f32); first chunk differs from the f32 checkpoint by at most {:.2e} (robot units)\n",
                a.out.display(),
                r.bytes,
                r.tensors,
                r.kept_f32,
                r.max_deviation
            ))
        }
    }
}

/// A row's name for a checkpoint path: its folder name (`policy/` skipped).
fn policy_name(path: &Path) -> String {
    let p = if path.file_name().is_some_and(|n| n == "policy") {
        path.parent().unwrap_or(path)
    } else {
        path
    };
    p.file_name().map_or_else(
        || p.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    )
}

/// `--realtime`: the episodes one after another through `avp run` ([`crate::loops::realtime`]).
fn evaluate_realtime(
    path: &Path,
    name: &str,
    args: &EvalArgs,
    container: ContainerId,
) -> Result<Vec<PolicyEpisode>, HilError> {
    let dir = checkpoint_dir(path);
    (0..args.episodes)
        .map(|i| {
            let spec = EpisodeSpec {
                task: args.task,
                container,
                seed: episode_seed(args.seed, i),
            };
            let work = args.out.join(format!("{name}-{}-{i}", container.numeral()));
            let opts = RealtimeOptions {
                qemu: args.qemu,
                trace: args.plot.is_some(),
                ..RealtimeOptions::new(work)
            };
            let ep = realtime::run_episode(spec, &dir, &opts)?;
            Ok(realtime_episode(spec, ep))
        })
        .collect()
}

/// A realtime episode as a table row's episode: a limit violation or a failed `avp run`
/// counts as an error.
fn realtime_episode(spec: EpisodeSpec, ep: RealtimeEpisode) -> PolicyEpisode {
    tracing::info!(run_log = %ep.run_log.display(), "{}", ep.summary);
    let audio_limit = avp_host::safety::WatchdogConfig::default().audio.0;
    if ep.world_lag_s > audio_limit / 2.0 {
        tracing::warn!(
            "episode {}: the simulated world fell {:.2} s behind the wall clock (a busy \
             machine), so avp run heard its audio that much late (the watchdog holds past {:.0} ms)",
            spec.seed,
            ep.world_lag_s,
            audio_limit * 1e3
        );
    }
    let error = if ep.exit_code != 0 {
        Some(format!("avp run exited with {}", ep.exit_code))
    } else if ep.limit_violations > 0 {
        Some(format!("{} setpoint(s) broke a limit", ep.limit_violations))
    } else {
        None
    };
    PolicyEpisode {
        spec,
        verdict: ep.verdict,
        n_steps: (ep.duration_s * f64::from(crate::sim::world::CONTROL_HZ)).round() as usize,
        stats: PolicyStats {
            chunks: ep.latency_ms.len(),
            inference_s: ep.latency_ms.iter().sum::<f64>() * 1e-3,
            error,
        },
        steps: Vec::new(),
        trace: ep.trace,
    }
}

/// `avp-hil eval`: the metric table (see [`run_eval`]) and what its ms/chunk column measures.
pub fn run_eval_command(args: &EvalArgs) -> Result<String, HilError> {
    let legend = if args.realtime {
        "ms/chunk: observation → answer latency of `avp run` (includes the audio path)"
    } else {
        "ms/chunk: the policy's compute time per chunk (virtual-time loop)"
    };
    Ok(format!(
        "{}
{legend}
",
        table(&run_eval(args)?)
    ))
}

/// Runs `avp-hil eval`: the baselines, then every checkpoint, per container.
pub fn run_eval(args: &EvalArgs) -> Result<Vec<PolicyRow>, HilError> {
    if args.episodes == 0 {
        return Err(HilError::BadInput("--episodes must be at least 1".into()));
    }
    if args.replan_every == 0 {
        return Err(HilError::BadInput(
            "--replan-every must be at least 1".into(),
        ));
    }
    if !(args.latency_ms.is_finite() && args.latency_ms >= 0.0) {
        return Err(HilError::BadInput(format!(
            "--latency-ms must be a non-negative number, got {}",
            args.latency_ms
        )));
    }
    let mode = match args.loop_kind {
        LoopKind::Host => LoopMode::Host {
            latency: Seconds(args.latency_ms * 1e-3),
            replan_every: args.replan_every,
            trace: args.plot.is_some(),
            max_s: None,
        },
        LoopKind::Direct => LoopMode::Direct {
            replan_every: args.replan_every,
        },
    };
    let containers = match args.task {
        TaskKind::Pour => parse_containers(&args.container)?,
        TaskKind::Cabinet => vec![ContainerId::I],
    };
    avp_models::set_num_threads(args.torch_threads);
    let threads = args.threads.unwrap_or_else(default_threads).max(1);
    // Fail on a bad checkpoint before any episode runs.
    for p in &args.policy {
        load_policy(p, &args.device)?;
    }
    let mut json_lines = String::new();
    let mut rows = Vec::new();
    for &c in &containers {
        for &k in &args.baselines {
            let vs = diagnose::runs((args.task, c), k, args.episodes, args.seed, threads);
            let eps: Vec<PolicyEpisode> = vs
                .iter()
                .enumerate()
                .map(|(i, &(verdict, n_steps))| PolicyEpisode {
                    spec: EpisodeSpec {
                        task: args.task,
                        container: c,
                        seed: episode_seed(args.seed, i),
                    },
                    verdict,
                    n_steps,
                    stats: PolicyStats::default(),
                    steps: Vec::new(),
                    trace: None,
                })
                .collect();
            let row = summarise(k.name(), args.task, c, &eps);
            push_json(&mut json_lines, k.name(), &eps);
            rows.push(row);
        }
        for p in &args.policy {
            let t = Instant::now();
            let name = policy_name(p);
            let eps = if args.realtime {
                evaluate_realtime(p, &name, args, c)?
            } else {
                evaluate(
                    p,
                    &args.device,
                    args.task,
                    c,
                    args.episodes,
                    args.seed,
                    mode,
                    threads,
                )?
            };
            if let Some(dir) = &args.plot {
                write_traces(dir, &name, &eps)?;
            }
            let row = summarise(&name, args.task, c, &eps);
            tracing::info!(policy = %name, container = %c, score = row.row.score.mean, seconds = t.elapsed().as_secs_f64(), "evaluated");
            push_json(&mut json_lines, &name, &eps);
            rows.push(row);
        }
    }
    if let Some(path) = &args.json {
        std::fs::write(path, json_lines).map_err(|e| HilError::io(path, e))?;
    }
    Ok(rows)
}

/// Each episode's trace as DIR/<policy>-<container>-<episode>.json, and its picture.
fn write_traces(dir: &Path, name: &str, eps: &[PolicyEpisode]) -> Result<(), HilError> {
    std::fs::create_dir_all(dir).map_err(|e| HilError::io(dir, e))?;
    for (i, e) in eps.iter().enumerate() {
        let Some(trace) = &e.trace else { continue };
        let stem = format!("{name}-{}-{i}", e.spec.container.numeral());
        let path = dir.join(format!("{stem}.json"));
        let text = serde_json::to_string(trace).map_err(|e| HilError::Runtime(e.to_string()))?;
        std::fs::write(&path, text).map_err(|err| HilError::io(&path, err))?;
        crate::eval::episode_plot::draw(trace, &e.verdict, &dir.join(format!("{stem}.svg")))?;
    }
    Ok(())
}

/// One line of `avp-hil eval --json OUT`, one per episode. `cargo xtask demo` reads `failed`
/// and `error` back from the compact text (it builds with no serde); the test
/// `an_eval_line_has_what_the_demo_reads` holds that text to it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct EvalLine<'a> {
    pub controller: &'a str,
    pub task: &'static str,
    pub container: &'static str,
    pub episode: usize,
    pub seed: u64,
    pub score: f64,
    pub paper_metric: Option<f64>,
    pub failed: bool,
    pub timed_out: bool,
    pub steps: usize,
    pub chunks: usize,
    pub inference_s: f64,
    /// Why the run failed (`avp run` failing, a setpoint beyond a limit), or null.
    pub error: Option<&'a str>,
    /// Pouring only.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub spilled_ml: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub poured_ml: Option<f64>,
}

impl<'a> EvalLine<'a> {
    /// The line of episode `episode`, `e`, of controller `controller`.
    pub fn new(controller: &'a str, episode: usize, e: &'a PolicyEpisode) -> Self {
        let pour = match e.verdict.outcome {
            Outcome::Pour(p) => Some(p),
            Outcome::Cabinet(_) => None,
        };
        Self {
            controller,
            task: e.spec.task.name(),
            container: e.spec.container.numeral(),
            episode,
            seed: e.spec.seed,
            score: e.verdict.score(),
            paper_metric: e.verdict.paper_metric(),
            failed: e.verdict.failed(),
            timed_out: e.verdict.timed_out,
            steps: e.n_steps,
            chunks: e.stats.chunks,
            inference_s: e.stats.inference_s,
            error: e.stats.error.as_deref(),
            spilled_ml: pour.map(|p| p.spilled_m3 * 1e6),
            poured_ml: pour.map(|p| p.poured_m3 * 1e6),
        }
    }
}

fn push_json(out: &mut String, name: &str, eps: &[PolicyEpisode]) {
    for (i, e) in eps.iter().enumerate() {
        // Plain numbers, strings and options: serialising cannot fail.
        if let Ok(line) = serde_json::to_string(&EvalLine::new(name, i, e)) {
            out.push_str(&line);
            out.push('\n');
        }
    }
}

/// What [`export_f16`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportReport {
    pub bytes: u64,
    pub tensors: usize,
    /// Tensors left in f32 (`--keep-f32`).
    pub kept_f32: usize,
    /// Largest difference of the first chunk of a simulated pouring episode between the f32 and
    /// the f16 checkpoint (same noise), in robot units.
    pub max_deviation: f64,
}

/// The checkpoint folder inside `path` (a training output folder holds it as `policy/`).
fn checkpoint_dir(path: &Path) -> PathBuf {
    if !path.join(MANIFEST_FILE).is_file() && path.join("policy").join(MANIFEST_FILE).is_file() {
        path.join("policy")
    } else {
        path.to_path_buf()
    }
}

/// Writes the checkpoint at `src` to `dst` with f16 weights (the loader copies them into the
/// f32 network), except the tensors whose names start with one of `keep_f32`, and a manifest
/// whose sha256 matches; then loads both and compares their first chunks
/// ([`first_chunk_deviation`]).
pub fn export_f16(
    src: &Path,
    dst: &Path,
    overwrite: bool,
    keep_f32: &[String],
) -> Result<ExportReport, HilError> {
    let src = checkpoint_dir(src);
    let cerr = |e: avp_models::CheckpointError| model_error(e.into());
    let mut manifest = checkpoint::read_manifest(&src).map_err(cerr)?;
    let weights = src.join(WEIGHTS_FILE);
    let tensors =
        checkpoint::read_tensors(&weights, Some(&manifest.weights_sha256)).map_err(cerr)?;
    if dst.exists() {
        if !overwrite {
            return Err(HilError::BadInput(format!(
                "{}: already exists (pass --overwrite to replace it)",
                dst.display()
            )));
        }
        if !dst.join(MANIFEST_FILE).is_file() {
            return Err(HilError::BadInput(format!(
                "{}: exists and is not a checkpoint; not replacing it",
                dst.display()
            )));
        }
    }
    std::fs::create_dir_all(dst).map_err(|e| HilError::io(dst, e))?;
    let mut names: Vec<&String> = tensors.keys().collect();
    names.sort();
    let keep = |n: &str| keep_f32.iter().any(|p| n.starts_with(p.as_str()));
    let kept_f32 = names.iter().filter(|n| keep(n)).count();
    let half: Vec<(String, tch::Tensor)> = names
        .iter()
        .map(|n| {
            let kind = if keep(n) {
                tch::Kind::Float
            } else {
                tch::Kind::Half
            };
            ((*n).clone(), tensors[*n].to_kind(kind))
        })
        .collect();
    let out_weights = dst.join(WEIGHTS_FILE);
    checkpoint::write_tensors(&half, &out_weights).map_err(cerr)?;
    manifest.weights_sha256 = checkpoint::sha256_file(&out_weights).map_err(cerr)?;
    let text =
        serde_json::to_string_pretty(&manifest).map_err(|e| HilError::Runtime(e.to_string()))?;
    let mpath = dst.join(MANIFEST_FILE);
    std::fs::write(&mpath, text).map_err(|e| HilError::io(&mpath, e))?;
    let bytes = std::fs::metadata(&out_weights)
        .map_err(|e| HilError::io(&out_weights, e))?
        .len();
    let a = load_policy(&src, "cpu")?;
    let b = load_policy(dst, "cpu")?;
    let max_deviation = first_chunk_deviation(&a, &b).map_err(model_error)?;
    Ok(ExportReport {
        bytes,
        tensors: half.len(),
        kept_f32,
        max_deviation,
    })
}

/// Largest difference between two policies' first chunks, over the first observation of a
/// pouring episode and of a cabinet episode (seed 0): a checkpoint does not say its task.
pub fn first_chunk_deviation(a: &Policy, b: &Policy) -> Result<f64, ModelError> {
    let mut most = 0.0f64;
    for task in [TaskKind::Pour, TaskKind::Cabinet] {
        let spec = EpisodeSpec {
            task,
            container: ContainerId::I,
            seed: 0,
        };
        let mut world = World::new(spec, a.config().n_points);
        let obs = world.observe(0);
        let mut ctl = PolicyActor::new(a, settings_for(&spec, 1))?;
        ctl.push(&obs, None);
        let o = ctl
            .policy_observation()
            .ok_or_else(|| ModelError::BadConfig("no observation".into()))?;
        let (ca, cb) = (a.act(&o, 7)?, b.act(&o, 7)?);
        let deviation = ca
            .actions
            .iter()
            .zip(&cb.actions)
            .map(|(x, y)| (x - y).abs() as f64)
            .fold(0.0, f64::max);
        most = most.max(deviation);
    }
    Ok(most)
}

/// Test support: the first expert steps of a pouring episode and tiny checkpoints.
pub mod fixtures {
    use std::path::Path;

    use avp_models::fixtures::random_tiny_checkpoint_with;
    use avp_models::normaliser::LimitsNormaliser;
    use avp_models::window::StateInput;
    use avp_models::{FusionKind, PolicyConfig};

    use crate::actors::actor::Actor;
    use crate::actors::expert::PourExpert;
    use crate::sim::container::ContainerId;
    use crate::sim::task::TaskKind;
    use crate::sim::world::{EpisodeSpec, Observation, World, CONTROL_HZ};

    /// Pouring into the training cup (i).
    pub fn pour_spec(seed: u64) -> EpisodeSpec {
        EpisodeSpec {
            task: TaskKind::Pour,
            container: ContainerId::I,
            seed,
        }
    }

    /// `n` expert steps of a pouring episode: the observations and the expert's actions.
    pub fn expert_steps(
        spec: EpisodeSpec,
        n_points: usize,
        n: usize,
    ) -> (Vec<Observation>, Vec<[f32; 10]>) {
        let mut world = World::new(spec, n_points);
        let mut expert = PourExpert::new(spec.seed);
        let (mut obs, mut actions) = (Vec::new(), Vec::new());
        for k in 0..n {
            let o = world.observe(k);
            let a = expert.act(&o, &world.privileged());
            world.set_target(a);
            world.step(1.0 / CONTROL_HZ as f64);
            obs.push(o);
            actions.push(a.to_vec10());
        }
        (obs, actions)
    }

    /// For tests and smoke runs: an untrained tiny checkpoint whose normalisers span the first
    /// expert steps (so its random actions stay near the start pose).
    pub fn tiny_checkpoint(dir: &Path, fusion: FusionKind) -> PolicyConfig {
        tiny_checkpoint_with(dir, StateInput::Measured, fusion)
    }

    /// [`tiny_checkpoint`] for a policy whose state input is `input`.
    pub fn tiny_checkpoint_with(dir: &Path, input: StateInput, fusion: FusionKind) -> PolicyConfig {
        let (_, actions) = expert_steps(pour_spec(5), PolicyConfig::tiny().n_points, 20);
        let flat: Vec<f32> = actions.iter().flatten().copied().collect();
        let mut norm = LimitsNormaliser::fit(&flat, 10);
        // Constant dimensions (the closure) get a narrow span, kept inside the valid closure
        // range, so the random network's actions stay plausible (the host refuses others).
        for d in 0..10 {
            if norm.max[d] - norm.min[d] < 1e-6 {
                norm.min[d] -= 1e-3;
                norm.max[d] += 1e-3;
            }
        }
        norm.min[9] = norm.min[9].clamp(0.0, 1.0);
        norm.max[9] = norm.max[9].clamp(0.0, 1.0);
        random_tiny_checkpoint_with(dir, input, fusion, norm, 3).expect("tiny checkpoint saved")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use avp_models::FusionKind;

    use super::fixtures::{pour_spec, tiny_checkpoint};

    #[test]
    fn an_eval_line_has_what_the_demo_reads() {
        let outcome = crate::sim::pouring::PourOutcome {
            air_column_m: 0.01,
            spilled_m3: 0.0,
            spilled: false,
            poured_m3: 2e-4,
            initial_air_column_m: 0.08,
            mouth_area_m2: 3e-3,
        };
        let mut ep = PolicyEpisode {
            spec: pour_spec(4),
            verdict: Verdict::new(Outcome::Pour(outcome), false),
            n_steps: 90,
            stats: PolicyStats::default(),
            steps: vec![],
            trace: None,
        };
        let mut text = String::new();
        push_json(&mut text, "policy", std::slice::from_ref(&ep));
        // The two fields `cargo xtask demo` looks for, as it looks for them.
        assert!(
            text.contains(r#""failed":false"#) && text.contains(r#""error":null"#),
            "{text}"
        );
        assert!(
            text.contains(r#""poured_ml":200"#) && text.ends_with("}\n"),
            "{text}"
        );
        ep.stats.error = Some("avp run failed".into());
        let mut text = String::new();
        push_json(&mut text, "policy", &[ep]);
        assert!(text.contains(r#""error":"avp run failed""#), "{text}");
    }

    /// A policy that stops answering ends its episode early, and that episode is a failure: it
    /// never scores as a finished one, whatever the cup holds when it stopped.
    #[test]
    fn a_policy_that_gives_up_fails_its_episode() {
        avp_models::set_num_threads(1);
        let dir = tempfile::tempdir().unwrap();
        tiny_checkpoint(dir.path(), FusionKind::Hierarchical);
        let policy = load_policy(dir.path(), "cpu").unwrap();
        let spec = pour_spec(12);
        let mut actor = PolicyActor::new(&policy, settings_for(&spec, 1)).unwrap();
        // Clouds of another size than the policy takes: it gives up at the first step.
        let mut world = World::new(spec, policy.config().n_points + 1);
        let ran = run_loop(
            &mut world,
            &mut actor,
            Ending::for_task(spec.task),
            false,
            None,
        );
        assert!(actor.stats().error.is_some());
        assert!(ran.n_steps <= 1, "ended at once: {} steps", ran.n_steps);
        assert!(ran.timed_out);
        assert!(ran.verdict.failed());
        let as_if_finished = Verdict::new(ran.verdict.outcome, false);
        assert!(!as_if_finished.failed(), "the cup alone would not fail it");
        // A failure scores at least the worst unspilled pour (nothing poured), never better.
        assert!(ran.verdict.score() >= as_if_finished.score());
    }

    #[test]
    fn untrained_tiny_policy_runs_a_pouring_episode_and_exports_to_f16() {
        avp_models::set_num_threads(1);
        let dir = tempfile::tempdir().unwrap();
        let ckpt = dir.path().join("tiny");
        tiny_checkpoint(&ckpt, FusionKind::Hierarchical);
        let policy = load_policy(&ckpt, "cpu").unwrap();
        let spec = pour_spec(11);
        let settings = settings_for(&spec, 2);
        let ending = Ending {
            max_s: Some(1.2),
            ..Ending::for_task(spec.task)
        };
        let ep = run_policy_episode(&policy, spec, settings, ending, true).unwrap();
        assert_eq!(ep.n_steps, 12);
        assert_eq!(ep.stats.chunks, 6, "re-plans every 2 steps");
        assert!(ep.stats.error.is_none(), "{:?}", ep.stats.error);
        assert!(ep.verdict.score().is_finite());
        let lo = &policy.manifest().action_normaliser.min;
        let hi = &policy.manifest().action_normaliser.max;
        for s in &ep.steps {
            for i in 0..3 {
                let a = f64::from(s.action[i]);
                assert!(a >= lo[i] - 1e-4 && a <= hi[i] + 1e-4);
            }
        }
        // The same episode again is the same episode (seeded noise).
        let again = run_policy_episode(&policy, spec, settings, ending, true).unwrap();
        assert_eq!(
            again.steps.last().unwrap().action,
            ep.steps.last().unwrap().action
        );

        let half = dir.path().join("half");
        let r = export_f16(&ckpt, &half, false, &[]).unwrap();
        let full = std::fs::metadata(ckpt.join(WEIGHTS_FILE)).unwrap().len();
        assert!(r.bytes < full * 6 / 10, "{} vs {full} bytes", r.bytes);
        assert!(r.max_deviation < 5e-3, "{}", r.max_deviation);
        assert!(
            export_f16(&ckpt, &half, false, &[]).is_err(),
            "refuses to overwrite"
        );
        // Kept prefixes stay f32, byte for byte; the rest is halved.
        let mixed = dir.path().join("mixed");
        let keep = vec!["unet.final".to_string()];
        let m = export_f16(&ckpt, &mixed, false, &keep).unwrap();
        assert!(m.kept_f32 > 0 && m.kept_f32 < m.tensors, "{m:?}");
        assert!(
            m.bytes > r.bytes && m.bytes < full,
            "{} {} {full}",
            m.bytes,
            r.bytes
        );
        let src = checkpoint::read_tensors(&ckpt.join(WEIGHTS_FILE), None).unwrap();
        let out = checkpoint::read_tensors(&mixed.join(WEIGHTS_FILE), None).unwrap();
        for (name, t) in &out {
            let want = if name.starts_with("unet.final") {
                tch::Kind::Float
            } else {
                tch::Kind::Half
            };
            assert_eq!(t.kind(), want, "{name}");
            if want == tch::Kind::Float {
                assert!(t.equal(&src[name]), "{name} changed");
            }
        }
        assert!(m.max_deviation < 5e-3, "{m:?}");

        let rows = run_eval(&EvalArgs {
            policy: vec![half.clone()],
            task: TaskKind::Pour,
            container: vec!["i".into()],
            episodes: 1,
            seed: 3,
            loop_kind: LoopKind::Direct,
            latency_ms: 0.0,
            replan_every: 8,
            realtime: false,
            qemu: false,
            out: PathBuf::from("target/eval"),
            baselines: vec![],
            device: "cpu".into(),
            threads: Some(1),
            torch_threads: 1,
            json: None,
            plot: None,
        });
        let rows = rows.unwrap();
        assert_eq!(rows.len(), 1);
        assert!(table(&rows).contains("| i | half |"));
    }
}
