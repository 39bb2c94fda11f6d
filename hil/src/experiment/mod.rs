//! `avp-hil experiment`: the paper's experiments on the simulated tasks from one command —
//! Table I (comparison), II (zero-shot containers), III (ablations) and IV (mutual
//! information) — collected, trained, evaluated and tabulated in one resumable run.
//!
//! A run folder holds `run.json` (the budget, tasks and seeds it was started with), the
//! demonstration stores under `data/`, one training folder per variant and seed under
//! `train/`, and one file per finished cell under `cells/`. A rerun skips every finished cell
//! (a training or a collection that was cut off resumes from its own checkpoint), so the run
//! can span as many sittings as it takes; the tables are rewritten from the finished cells
//! after every cell, so a half-done run already shows its first figures.
//!
//! Only `run.json`, `cells/` and the tables need to travel for a run to go on elsewhere: a
//! store or a policy a pending cell needs and the folder lacks is made again by its own cell's
//! recipe (a store from the same seeds is the same store, and is checked against its record).

pub mod latents;
pub mod plan;
pub mod tables;

use std::path::{Path, PathBuf};
use std::time::Instant;

use avp_host::motion::Seconds;
use avp_models::train::{self, TrainOptions};
use avp_models::{FusionKind, PolicyConfig};
use serde::{Deserialize, Serialize};

use crate::actors::actor::ScriptedActor;
use crate::data::collect::{self, CollectArgs};
use crate::error::HilError;
use crate::eval::mutual_information::{self, Samples};
use crate::eval::policy_eval::{self, model_error, settings_for, LoopMode};
use crate::eval::score::Verdict;
use crate::loops::episode::Ending;
use crate::loops::parallel::{default_threads, episode_seed};
use crate::sim::container::ContainerId;
use crate::sim::task::TaskKind;
use crate::sim::world::EpisodeSpec;
use plan::{Budget, Cell, HELD_OUT_SEED};

/// Arguments of `avp-hil experiment`.
#[derive(Debug, Clone, clap::Args)]
pub struct ExperimentArgs {
    /// Task: pour, cabinet or all.
    #[arg(long, default_value = "all")]
    pub task: String,
    /// Training seeds per variant (K).
    #[arg(long, default_value_t = 3)]
    pub seeds: u64,
    /// Run folder (created, or continued where it stopped).
    #[arg(long)]
    pub out: PathBuf,
    /// Tiny data, network and episodes: checks that every table comes out (minutes, not hours).
    #[arg(long)]
    pub quick: bool,
    /// cpu, cuda or cuda:N (training and evaluation).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Worker threads for collection and evaluation (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Stop after this many cells have run in this sitting (the run continues next time).
    #[arg(long)]
    pub max_cells: Option<usize>,
}

/// The run folder's record of how it was started.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSpec {
    pub budget: Budget,
    pub tasks: Vec<String>,
    pub seeds: u64,
}

/// What a finished cell measured (`cells/<id>.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum CellResult {
    Collect {
        episodes: usize,
        steps: usize,
        failures: usize,
        seconds: f64,
    },
    Train {
        steps: u64,
        parameters: i64,
        final_loss: f64,
        samples_per_s: f64,
        seconds: f64,
    },
    Eval {
        verdicts: Vec<Verdict>,
        ms_per_chunk: f64,
        /// Episodes whose policy failed to answer (and held still).
        errors: usize,
        seconds: f64,
    },
    Mi {
        estimate: MiFigure,
        seconds: f64,
    },
}

/// A Table IV cell's estimate, as stored.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MiFigure {
    pub nats: f64,
    pub samples: usize,
    pub episodes: usize,
    pub components: usize,
    pub variance_kept: f64,
}

impl CellResult {
    pub fn seconds(&self) -> f64 {
        match self {
            CellResult::Collect { seconds, .. }
            | CellResult::Train { seconds, .. }
            | CellResult::Eval { seconds, .. }
            | CellResult::Mi { seconds, .. } => *seconds,
        }
    }
}

/// What a sitting did.
#[derive(Debug, Clone, PartialEq)]
pub struct Sitting {
    /// Cells found finished and skipped.
    pub skipped: usize,
    /// Cells run now.
    pub ran: usize,
    /// Cells still to run (a later sitting's).
    pub left: usize,
    /// The tables' Markdown file.
    pub report: PathBuf,
}

impl std::fmt::Display for Sitting {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} cell(s) run, {} already finished and skipped, {} left; tables in {}",
            self.ran,
            self.skipped,
            self.left,
            self.report.display()
        )
    }
}

/// The tasks `--task` names.
fn parse_tasks(name: &str) -> Result<Vec<TaskKind>, HilError> {
    match name {
        "all" => Ok(vec![TaskKind::Pour, TaskKind::Cabinet]),
        other => other
            .parse::<TaskKind>()
            .map(|t| vec![t])
            .map_err(|e| HilError::BadInput(format!("--task: {e} (or all)"))),
    }
}

/// Runs (or continues) an experiment.
pub fn run(args: &ExperimentArgs) -> Result<Sitting, HilError> {
    if args.seeds == 0 {
        return Err(HilError::BadInput("--seeds must be at least 1".into()));
    }
    let tasks = parse_tasks(&args.task)?;
    let spec = RunSpec {
        budget: if args.quick {
            Budget::quick()
        } else {
            Budget::full()
        },
        tasks: tasks.iter().map(|t| t.name().to_string()).collect(),
        seeds: args.seeds,
    };
    let run = RunDir::open(&args.out, &spec)?;
    let cells = plan::cells(&tasks, args.seeds);
    let threads = args.threads.unwrap_or_else(default_threads).max(1);
    let mut clock = Eta::default();
    let (mut skipped, mut ran) = (0, 0);
    for (k, cell) in cells.iter().enumerate() {
        if let Some(done) = run.finished(cell)? {
            clock.finished(cell, done.seconds());
            skipped += 1;
            continue;
        }
        if args.max_cells.is_some_and(|m| ran >= m) {
            break;
        }
        eprintln!("[{}/{}] {} …", k + 1, cells.len(), cell.id());
        let result = run.run_cell(cell, &spec.budget, &args.device, threads)?;
        clock.finished(cell, result.seconds());
        run.record(cell, &result)?;
        ran += 1;
        tables::write(&run.dir, &spec, &cells, |c| run.finished(c))?;
        eprintln!(
            "[{}/{}] {} done in {:.0} s; {}",
            k + 1,
            cells.len(),
            cell.id(),
            result.seconds(),
            clock.eta(&cells[k + 1..], |c| run
                .finished(c)
                .ok()
                .flatten()
                .is_some())
        );
    }
    let report = tables::write(&run.dir, &spec, &cells, |c| run.finished(c))?;
    let left = cells
        .iter()
        .filter(|c| run.finished(c).ok().flatten().is_none())
        .count();
    Ok(Sitting {
        skipped,
        ran,
        left,
        report,
    })
}

/// Mean time per cell of each stage, from the cells finished so far, for an ETA.
#[derive(Debug, Default)]
struct Eta {
    seconds: std::collections::BTreeMap<&'static str, (f64, usize)>,
}

impl Eta {
    fn finished(&mut self, cell: &Cell, seconds: f64) {
        let e = self.seconds.entry(cell.stage()).or_default();
        e.0 += seconds;
        e.1 += 1;
    }

    fn eta(&self, rest: &[Cell], done: impl Fn(&Cell) -> bool) -> String {
        let (mut total, mut unknown) = (0.0, 0);
        for c in rest.iter().filter(|c| !done(c)) {
            match self.seconds.get(c.stage()) {
                Some(&(s, n)) if n > 0 => total += s / n as f64,
                _ => unknown += 1,
            }
        }
        let hours = total / 3600.0;
        if unknown > 0 {
            format!("ETA {hours:.1} h + {unknown} cell(s) of a stage not yet timed")
        } else {
            format!("ETA {hours:.1} h")
        }
    }
}

/// A run folder.
struct RunDir {
    dir: PathBuf,
}

impl RunDir {
    /// Creates the folder, or continues one started with the same spec.
    fn open(dir: &Path, spec: &RunSpec) -> Result<Self, HilError> {
        let cells = dir.join("cells");
        std::fs::create_dir_all(&cells).map_err(|e| HilError::io(&cells, e))?;
        let file = dir.join("run.json");
        match std::fs::read(&file) {
            Ok(bytes) => {
                let old: RunSpec = serde_json::from_slice(&bytes).map_err(|e| {
                    HilError::BadInput(format!("{}: not a run record: {e}", file.display()))
                })?;
                if old != *spec {
                    return Err(HilError::BadInput(format!(
                        "{} was started with another budget, tasks or seeds; continue it with \
                         the same flags or choose another --out",
                        dir.display()
                    )));
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                write_json(&file, spec)?;
            }
            Err(e) => return Err(HilError::io(&file, e)),
        }
        Ok(Self {
            dir: dir.to_path_buf(),
        })
    }

    fn cell_file(&self, cell: &Cell) -> PathBuf {
        self.dir.join("cells").join(format!("{}.json", cell.id()))
    }

    /// The finished cell's result, if it is finished.
    fn finished(&self, cell: &Cell) -> Result<Option<CellResult>, HilError> {
        let file = self.cell_file(cell);
        match std::fs::read(&file) {
            Ok(bytes) => serde_json::from_slice(&bytes).map(Some).map_err(|e| {
                HilError::BadInput(format!("{}: not a cell result: {e}", file.display()))
            }),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(HilError::io(&file, e)),
        }
    }

    fn record(&self, cell: &Cell, result: &CellResult) -> Result<(), HilError> {
        write_json(&self.cell_file(cell), result)
    }

    fn data(&self, task: TaskKind) -> PathBuf {
        self.dir.join("data").join(format!("{task}.zarr"))
    }

    fn training(&self, task: TaskKind, fusion: FusionKind, seed: u64) -> PathBuf {
        self.dir
            .join("train")
            .join(format!("{task}-{fusion}-s{seed}"))
    }

    fn run_cell(
        &self,
        cell: &Cell,
        budget: &Budget,
        device: &str,
        threads: usize,
    ) -> Result<CellResult, HilError> {
        let start = Instant::now();
        let mut result = match *cell {
            Cell::Collect { task } => self.collect(task, budget, threads)?,
            Cell::Train { task, fusion, seed } => {
                self.ensure_data(task, budget, threads)?;
                self.train(task, fusion, seed, budget, device)?
            }
            Cell::Eval {
                task,
                fusion,
                seed,
                container,
            } => {
                let policy = self.ensure_policy(task, fusion, seed, budget, device, threads)?;
                evaluate(&policy, task, container, budget, device, threads)?
            }
            Cell::Mi { task, fusion, seed } => {
                let policy = self.ensure_policy(task, fusion, seed, budget, device, threads)?;
                mutual_information(&policy, task, budget, device)?
            }
        };
        let seconds = start.elapsed().as_secs_f64();
        match &mut result {
            CellResult::Collect { seconds: s, .. }
            | CellResult::Train { seconds: s, .. }
            | CellResult::Eval { seconds: s, .. }
            | CellResult::Mi { seconds: s, .. } => *s = seconds,
        }
        Ok(result)
    }

    /// Makes sure a training finds its demonstrations. A run folder carried to another machine
    /// keeps its records (`run.json`, `cells/`) but not its stores, so a store recorded as
    /// collected is collected again — same seeds, so the same store — and held to its record.
    fn ensure_data(&self, task: TaskKind, budget: &Budget, threads: usize) -> Result<(), HilError> {
        let recorded = self.finished(&Cell::Collect { task })?;
        let Some(CellResult::Collect {
            episodes,
            steps,
            failures,
            ..
        }) = recorded
        else {
            return Ok(());
        };
        if self.data(task).exists() {
            return Ok(());
        }
        eprintln!("{task}: the demonstrations are not here; collecting them again");
        let again = self.collect(task, budget, threads)?;
        match again {
            CellResult::Collect {
                episodes: e,
                steps: s,
                failures: f,
                ..
            } if (e, s, f) == (episodes, steps, failures) => Ok(()),
            other => Err(HilError::Runtime(format!(
                "{task}: the demonstrations collected again differ from the run's record \
                 ({episodes} episodes, {steps} steps, {failures} failed; now {other:?}): the \
                 simulator changed since the run began, so start another --out"
            ))),
        }
    }

    /// The trained policy an evaluation reads, trained again when the run folder came without
    /// it (its training cell's record is replaced by the new training's).
    fn ensure_policy(
        &self,
        task: TaskKind,
        fusion: FusionKind,
        seed: u64,
        budget: &Budget,
        device: &str,
        threads: usize,
    ) -> Result<PathBuf, HilError> {
        let policy = self.training(task, fusion, seed).join("policy");
        let cell = Cell::Train { task, fusion, seed };
        if policy.exists() || self.finished(&cell)?.is_none() {
            return Ok(policy);
        }
        eprintln!("{}: the policy is not here; training it again", cell.id());
        let start = Instant::now();
        self.ensure_data(task, budget, threads)?;
        let mut result = self.train(task, fusion, seed, budget, device)?;
        if let CellResult::Train { seconds, .. } = &mut result {
            *seconds = start.elapsed().as_secs_f64();
        }
        self.record(&cell, &result)?;
        Ok(policy)
    }

    fn collect(
        &self,
        task: TaskKind,
        budget: &Budget,
        threads: usize,
    ) -> Result<CellResult, HilError> {
        let out = self.data(task);
        let parent = out.parent().unwrap_or(&self.dir);
        std::fs::create_dir_all(parent).map_err(|e| HilError::io(parent, e))?;
        let partial = collect::partial_path(&out);
        // A store finished before its cell was recorded is collected again (same seeds, same
        // data); an interrupted one continues.
        let resume = partial.exists() && !out.exists();
        let summary = collect::run(&CollectArgs {
            task,
            container: ContainerId::I,
            episodes: budget.demos,
            seed: 0,
            out: out.clone(),
            overwrite: out.exists(),
            resume,
            controller: ScriptedActor::Expert,
            points: budget.points,
            noise: budget.noise(task),
            threads: Some(threads),
            dagger: None,
        })?;
        Ok(CellResult::Collect {
            episodes: summary.episodes,
            steps: summary.steps,
            failures: summary.failures,
            seconds: 0.0,
        })
    }

    fn train(
        &self,
        task: TaskKind,
        fusion: FusionKind,
        seed: u64,
        budget: &Budget,
        device: &str,
    ) -> Result<CellResult, HilError> {
        let config = PolicyConfig::by_name(&budget.config)
            .map_err(model_error)?
            .with_state_input(budget.state_input(task).map_err(model_error)?);
        let mut opts = TrainOptions::new(
            vec![self.data(task)],
            config,
            fusion,
            self.training(task, fusion, seed),
        );
        opts.device = avp_models::policy::parse_device(device).map_err(model_error)?;
        opts.steps = budget.steps(task);
        opts.seed = seed;
        // Continues from the newest checkpoint when a sitting cut the training off.
        opts.resume = true;
        opts.batch_size = budget.batch_size;
        opts.lr = budget.lr;
        opts.warmup_steps = budget.warmup_steps;
        opts.checkpoint_every = (opts.steps / 6).max(1);
        opts.progress = false;
        let report = train::train(&opts).map_err(model_error)?;
        Ok(CellResult::Train {
            steps: report.steps_done,
            parameters: report.parameters,
            final_loss: report.final_loss,
            samples_per_s: report.samples_per_s,
            seconds: 0.0,
        })
    }
}

/// The held-out episode of index `i` of a task and container (the same for every variant).
fn held_out(task: TaskKind, container: ContainerId, i: usize) -> EpisodeSpec {
    EpisodeSpec {
        task,
        container,
        seed: episode_seed(HELD_OUT_SEED, i),
    }
}

/// Closed-loop episodes through the host's controller in virtual time.
fn evaluate(
    policy: &Path,
    task: TaskKind,
    container: ContainerId,
    budget: &Budget,
    device: &str,
    threads: usize,
) -> Result<CellResult, HilError> {
    let mode = LoopMode::Host {
        latency: Seconds(0.0),
        replan_every: 1,
        trace: false,
        max_s: budget.max_episode_s,
    };
    let episodes = policy_eval::evaluate(
        policy,
        device,
        task,
        container,
        budget.episodes,
        HELD_OUT_SEED,
        mode,
        threads,
    )?;
    let chunks: usize = episodes.iter().map(|e| e.stats.chunks).sum();
    let secs: f64 = episodes.iter().map(|e| e.stats.inference_s).sum();
    Ok(CellResult::Eval {
        verdicts: episodes.iter().map(|e| e.verdict).collect(),
        ms_per_chunk: if chunks > 0 {
            1e3 * secs / chunks as f64
        } else {
            f64::NAN
        },
        errors: episodes.iter().filter(|e| e.stats.error.is_some()).count(),
        seconds: 0.0,
    })
}

/// Table IV's cell: I(z_t; y) over the rollouts of `budget.mi_episodes` held-out episodes.
fn mutual_information(
    policy: &Path,
    task: TaskKind,
    budget: &Budget,
    device: &str,
) -> Result<CellResult, HilError> {
    let policy = policy_eval::load_policy(policy, device)?;
    let (mut zs, mut ys) = (Vec::new(), Vec::new());
    for i in 0..budget.mi_episodes {
        let spec = held_out(task, ContainerId::I, i);
        let ending = Ending {
            max_s: budget.max_episode_s,
            ..Ending::for_task(task)
        };
        let (z, y) = latents::rollout(&policy, spec, settings_for(&spec, 1), ending)?;
        ys.extend(std::iter::repeat_n(y, z.len()));
        zs.extend(z);
    }
    let z = Samples::from_rows(&zs).map_err(|e| HilError::Runtime(e.to_string()))?;
    let y = Samples::scalars(&ys).map_err(|e| HilError::Runtime(e.to_string()))?;
    let e = mutual_information::estimate(&z, &y).map_err(|e| HilError::Runtime(e.to_string()))?;
    Ok(CellResult::Mi {
        estimate: MiFigure {
            nats: e.nats,
            samples: e.samples,
            episodes: budget.mi_episodes,
            components: e.components,
            variance_kept: e.variance_kept,
        },
        seconds: 0.0,
    })
}

/// Writes `value` as pretty JSON, atomically and durably.
fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), HilError> {
    let bytes = serde_json::to_vec_pretty(value).map_err(|e| HilError::Runtime(e.to_string()))?;
    avp_dataset::durable::write_atomic(path, &bytes).map_err(|e| HilError::io(path, e))
}
