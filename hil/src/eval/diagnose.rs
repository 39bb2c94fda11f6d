//! Expert vs blind vs audio-only: the evidence that the simulation asks the paper's question.
//! Every controller runs on the same episode seeds (paired comparison).

use std::fmt::Write as _;

use crate::actors::actor::ScriptedActor;
use crate::eval::score::{Rate, Verdict};
use crate::loops::episode::run_episode;
use crate::loops::parallel::{episode_seed, ordered_map};
use crate::sim::container::ContainerId;
use crate::sim::task::{Outcome, TaskKind};
use crate::sim::world::EpisodeSpec;

/// Points per cloud the controllers see during diagnosis (the reference N).
pub const N_POINTS: usize = 1024;

/// Mean and (population) standard deviation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stats {
    pub mean: f64,
    pub std: f64,
    pub n: usize,
}

impl Stats {
    /// Of a sample.
    pub fn of(xs: &[f64]) -> Self {
        let n = xs.len();
        if n == 0 {
            return Self {
                mean: f64::NAN,
                std: f64::NAN,
                n,
            };
        }
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        Self {
            mean,
            std: var.sqrt(),
            n,
        }
    }
}

/// One row of the table: one controller on one task (and container).
#[derive(Debug, Clone)]
pub struct Row {
    pub task: TaskKind,
    pub container: Option<ContainerId>,
    pub controller: ScriptedActor,
    /// The headline score ([`Verdict::score`]): cm for pouring, S for the cabinet.
    pub score: Stats,
    /// The paper's metric where it applies: the air column (cm) of unspilled pours, S of
    /// every cabinet episode.
    pub paper: Stats,
    /// Failed episodes (spills; doors not opened or left unlatched; time-outs).
    pub failures: Rate,
    /// Episodes cut off by the time limit (counted among the failures).
    pub timed_out: usize,
    /// Pouring: spilled volume (mL); cabinet: d_slide (cm).
    pub extra1: Stats,
    /// Cabinet: d_disp (cm); pouring: poured volume (mL).
    pub extra2: Stats,
    /// Cabinet: θ_rot (deg); pouring: unused.
    pub extra3: Stats,
}

/// Verdicts of `episodes` episodes of one controller.
pub fn verdicts(
    spec: (TaskKind, ContainerId),
    kind: ScriptedActor,
    episodes: usize,
    seed: u64,
    threads: usize,
) -> Vec<Verdict> {
    runs(spec, kind, episodes, seed, threads)
        .into_iter()
        .map(|(v, _)| v)
        .collect()
}

/// Verdicts and control steps of `episodes` episodes of one controller.
pub fn runs(
    spec: (TaskKind, ContainerId),
    kind: ScriptedActor,
    episodes: usize,
    seed: u64,
    threads: usize,
) -> Vec<(Verdict, usize)> {
    let mut out = Vec::with_capacity(episodes);
    let run = |i: usize| {
        let spec = EpisodeSpec {
            task: spec.0,
            container: spec.1,
            seed: episode_seed(seed, i),
        };
        let ep = run_episode(spec, kind, N_POINTS, false);
        (ep.verdict, ep.n_steps)
    };
    let _ = ordered_map(episodes, threads, run, |_, v| -> Result<(), ()> {
        out.push(v);
        Ok(())
    });
    out
}

/// The per-task columns of a row: pouring (spilled mL, poured mL, -), cabinet (d_slide cm,
/// d_disp cm, θ_rot deg).
fn details(o: &Outcome) -> [Option<f64>; 3] {
    match o {
        Outcome::Pour(p) => [Some(p.spilled_m3 * 1e6), Some(p.poured_m3 * 1e6), None],
        Outcome::Cabinet(c) => [
            Some(c.d_slide_m * 100.0),
            Some(c.d_disp_m * 100.0),
            Some(c.theta_rot_rad.abs().to_degrees()),
        ],
    }
}

/// Summarises verdicts into a row.
pub fn summarise(
    task: TaskKind,
    container: Option<ContainerId>,
    controller: ScriptedActor,
    vs: &[Verdict],
) -> Row {
    let stats = |f: &dyn Fn(&Verdict) -> Option<f64>| {
        Stats::of(&vs.iter().filter_map(f).collect::<Vec<_>>())
    };
    let detail = |k: usize| stats(&|v: &Verdict| details(&v.outcome)[k]);
    Row {
        task,
        container,
        controller,
        score: stats(&|v| Some(v.score())),
        paper: stats(&Verdict::paper_metric),
        failures: Rate::new(vs.iter().filter(|v| v.failed()).count(), vs.len()),
        timed_out: vs.iter().filter(|v| v.timed_out).count(),
        extra1: detail(0),
        extra2: detail(1),
        extra3: detail(2),
    }
}

/// `mean ± std`.
pub fn pm(st: &Stats) -> String {
    format!("{:.2} ± {:.2}", st.mean, st.std)
}

/// `mean ± std (n)`, for a column over a subset of the episodes.
pub fn pm_n(st: &Stats) -> String {
    format!("{} (n={})", pm(st), st.n)
}

/// The header of a table's task-specific columns.
pub fn task_columns(task: TaskKind) -> &'static str {
    match task {
        TaskKind::Pour => "score (cm) | air column, unspilled (cm) | failed (95 % CI) | timed out | spilled (mL) | poured (mL)",
        TaskKind::Cabinet => "score | S, paper | failed (95 % CI) | timed out | d_slide (cm) | d_disp (cm) | θ_rot (deg)",
    }
}

/// A row's task-specific cells, matching [`task_columns`].
pub fn task_cells(r: &Row) -> String {
    let head = format!(
        "{} | {} | {} | {}",
        pm(&r.score),
        pm_n(&r.paper),
        r.failures,
        r.timed_out
    );
    match r.task {
        TaskKind::Pour => format!("{head} | {} | {}", pm(&r.extra1), pm(&r.extra2)),
        TaskKind::Cabinet => format!(
            "{head} | {} | {} | {}",
            pm(&r.extra1),
            pm(&r.extra2),
            pm(&r.extra3)
        ),
    }
}

/// The Markdown separator line under `header`.
pub fn separator(header: &str) -> String {
    let n = header.matches('|').count() - 1;
    format!("|{}", "---|".repeat(n))
}

/// The table as Markdown.
pub fn table(rows: &[Row]) -> String {
    let mut s = String::new();
    for task in [TaskKind::Pour, TaskKind::Cabinet] {
        let rows: Vec<&Row> = rows.iter().filter(|r| r.task == task).collect();
        if rows.is_empty() {
            continue;
        }
        if !s.is_empty() {
            s.push('\n');
        }
        let header = format!(
            "| task | container | controller | {} | n |",
            task_columns(task)
        );
        let _ = writeln!(s, "{header}\n{}", separator(&header));
        for r in rows {
            let c = r.container.map_or("-", |c| c.numeral());
            let _ = writeln!(
                s,
                "| {task} | {c} | {} | {} | {} |",
                r.controller,
                task_cells(r),
                r.score.n
            );
        }
    }
    s
}

/// Arguments of `avp-hil diagnose`.
#[derive(Debug, Clone, clap::Args)]
pub struct DiagnoseArgs {
    /// Task: pour or cabinet.
    #[arg(long)]
    pub task: TaskKind,
    /// Target containers for pouring (comma-separated, e.g. i,ii or all).
    #[arg(long, default_value = "i", value_delimiter = ',')]
    pub container: Vec<String>,
    /// Episodes per controller (and container).
    #[arg(long, default_value_t = 100)]
    pub episodes: usize,
    /// Seed of the run.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Controllers to compare (comma-separated).
    #[arg(long, default_value = "expert,blind,audio-only", value_delimiter = ',')]
    pub controllers: Vec<ScriptedActor>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
}

/// Parses the container list (`all` for the five).
pub fn parse_containers(names: &[String]) -> Result<Vec<ContainerId>, crate::error::HilError> {
    if names.iter().any(|n| n.trim().eq_ignore_ascii_case("all")) {
        return Ok(ContainerId::ALL.to_vec());
    }
    names
        .iter()
        .map(|n| {
            n.parse::<ContainerId>()
                .map_err(|e| crate::error::HilError::BadInput(e.to_string()))
        })
        .collect()
}

/// Runs the comparison and returns the table rows.
pub fn run(args: &DiagnoseArgs) -> Result<Vec<Row>, crate::error::HilError> {
    if args.episodes == 0 {
        return Err(crate::error::HilError::BadInput(
            "--episodes must be at least 1".into(),
        ));
    }
    let containers = match args.task {
        TaskKind::Pour => parse_containers(&args.container)?,
        TaskKind::Cabinet => vec![ContainerId::I],
    };
    let threads = args
        .threads
        .unwrap_or_else(crate::loops::parallel::default_threads)
        .max(1);
    let mut rows = Vec::new();
    for &c in &containers {
        for &k in &args.controllers {
            let t = std::time::Instant::now();
            let vs = verdicts((args.task, c), k, args.episodes, args.seed, threads);
            let container = (args.task == TaskKind::Pour).then_some(c);
            let row = summarise(args.task, container, k, &vs);
            tracing::info!(task = %args.task, container = %c, controller = %k, score = row.score.mean, seconds = t.elapsed().as_secs_f64(), "done");
            rows.push(row);
        }
    }
    Ok(rows)
}
