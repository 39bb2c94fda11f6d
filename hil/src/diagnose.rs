//! Expert vs blind vs audio-only: the evidence that the simulation asks the paper's question.
//! Every controller runs on the same episode seeds (paired comparison).

use std::fmt::Write as _;

use crate::container::ContainerId;
use crate::controller::ControllerKind;
use crate::episode::run_episode;
use crate::parallel::{episode_seed, ordered_map};
use crate::task::{Outcome, TaskKind};
use crate::world::EpisodeSpec;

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
    pub controller: ControllerKind,
    /// Printed metric: air column (cm) or S.
    pub metric: Stats,
    /// Spills (pouring) or unlatched doors (cabinet).
    pub failures: usize,
    /// Pouring: spilled volume (mL); cabinet: d_slide (cm).
    pub extra1: Stats,
    /// Cabinet: d_disp (cm); pouring: poured volume (mL).
    pub extra2: Stats,
    /// Cabinet: θ_rot (deg); pouring: unused.
    pub extra3: Stats,
}

/// Outcomes of `episodes` episodes of one controller.
pub fn outcomes(
    spec: (TaskKind, ContainerId),
    kind: ControllerKind,
    episodes: usize,
    seed: u64,
    threads: usize,
) -> Vec<Outcome> {
    let mut out = Vec::with_capacity(episodes);
    let run = |i: usize| {
        let spec = EpisodeSpec {
            task: spec.0,
            container: spec.1,
            seed: episode_seed(seed, i),
        };
        run_episode(spec, kind, N_POINTS, false).outcome
    };
    let _ = ordered_map(episodes, threads, run, |_, o| -> Result<(), ()> {
        out.push(o);
        Ok(())
    });
    out
}

/// Summarises outcomes into a row.
pub fn summarise(
    task: TaskKind,
    container: Option<ContainerId>,
    controller: ControllerKind,
    os: &[Outcome],
) -> Row {
    let metric = Stats::of(&os.iter().map(Outcome::metric_printed).collect::<Vec<_>>());
    let failures = os.iter().filter(|o| o.failed()).count();
    let pick = |f: &dyn Fn(&Outcome) -> Option<f64>| {
        Stats::of(&os.iter().filter_map(f).collect::<Vec<_>>())
    };
    let (extra1, extra2, extra3) = match task {
        TaskKind::Pour => (
            pick(&|o| {
                if let Outcome::Pour(p) = o {
                    Some(p.spilled_m3 * 1e6)
                } else {
                    None
                }
            }),
            pick(&|o| {
                if let Outcome::Pour(p) = o {
                    Some(p.poured_m3 * 1e6)
                } else {
                    None
                }
            }),
            Stats::of(&[]),
        ),
        TaskKind::Cabinet => (
            pick(&|o| {
                if let Outcome::Cabinet(c) = o {
                    Some(c.d_slide_m * 100.0)
                } else {
                    None
                }
            }),
            pick(&|o| {
                if let Outcome::Cabinet(c) = o {
                    Some(c.d_disp_m * 100.0)
                } else {
                    None
                }
            }),
            pick(&|o| {
                if let Outcome::Cabinet(c) = o {
                    Some(c.theta_rot_rad.abs().to_degrees())
                } else {
                    None
                }
            }),
        ),
    };
    Row {
        task,
        container,
        controller,
        metric,
        failures,
        extra1,
        extra2,
        extra3,
    }
}

/// The table as Markdown.
pub fn table(rows: &[Row]) -> String {
    let mut s = String::new();
    let pm = |st: &Stats| format!("{:.2} ± {:.2}", st.mean, st.std);
    if rows.iter().any(|r| r.task == TaskKind::Pour) {
        let _ = writeln!(s, "| task | container | controller | air column (cm) | spills | spilled (mL) | poured (mL) | n |");
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|");
        for r in rows.iter().filter(|r| r.task == TaskKind::Pour) {
            let c = r
                .container
                .map_or("-".to_string(), |c| c.numeral().to_string());
            let _ = writeln!(
                s,
                "| pour | {c} | {} | {} | {} | {} | {} | {} |",
                r.controller,
                pm(&r.metric),
                r.failures,
                pm(&r.extra1),
                pm(&r.extra2),
                r.metric.n
            );
        }
    }
    if rows.iter().any(|r| r.task == TaskKind::Cabinet) {
        if !s.is_empty() {
            s.push('\n');
        }
        let _ = writeln!(
            s,
            "| task | controller | S | unlatched | d_slide (cm) | d_disp (cm) | θ_rot (deg) | n |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|");
        for r in rows.iter().filter(|r| r.task == TaskKind::Cabinet) {
            let _ = writeln!(
                s,
                "| cabinet | {} | {} | {} | {} | {} | {} | {} |",
                r.controller,
                pm(&r.metric),
                r.failures,
                pm(&r.extra1),
                pm(&r.extra2),
                pm(&r.extra3),
                r.metric.n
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
    pub controllers: Vec<ControllerKind>,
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
        .unwrap_or_else(crate::parallel::default_threads)
        .max(1);
    let mut rows = Vec::new();
    for &c in &containers {
        for &k in &args.controllers {
            let t = std::time::Instant::now();
            let os = outcomes((args.task, c), k, args.episodes, args.seed, threads);
            let container = (args.task == TaskKind::Pour).then_some(c);
            let row = summarise(args.task, container, k, &os);
            tracing::info!(task = %args.task, container = %c, controller = %k, mean = row.metric.mean, seconds = t.elapsed().as_secs_f64(), "done");
            rows.push(row);
        }
    }
    Ok(rows)
}
