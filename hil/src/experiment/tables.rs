//! The experiment's report: Tables I–IV as Markdown (`tables.md`) and CSV (`table*.csv`), a
//! picture per table (`table*.svg`), and beside each of our tables the paper's figures and
//! whether the ordering of the methods agrees.
//!
//! Every figure pools the finished cells' episodes over training seeds: mean ± std with n;
//! failure rates with their Wilson 95 % interval. Cells not yet run show as "–".

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use avp_models::FusionKind;
use plotters::prelude::*;

use super::plan::{Budget, Cell, ABLATIONS, COMPARED, NOVEL_CONTAINERS};
use super::{CellResult, RunSpec};
use crate::actors::actor::ScriptedActor;
use crate::data::render::draw_err;
use crate::error::HilError;
use crate::eval::diagnose::{self, pm, Row, Stats};
use crate::eval::mutual_information::BIAS_NOTE;
use crate::eval::score::Verdict;
use crate::sim::container::ContainerId;
use crate::sim::task::TaskKind;

/// The paper's figures (mean, std), lower is better except Table IV.
mod paper {
    /// Table I: pouring (air column, cm), cabinet (S); per `COMPARED` method.
    pub const TABLE_I: [(f64, f64, f64, f64); 4] = [
        (2.72, 0.07, 7.58, 5.39),
        (3.08, 0.13, 7.44, 4.23),
        (3.02, 0.07, 4.53, 1.37),
        (1.86, 0.13, 4.50, 0.54),
    ];
    /// Table II: containers ii–v (air column, cm); per `COMPARED` method.
    // 3.14 is the paper's figure for cup v, not π.
    #[allow(clippy::approx_constant)]
    pub const TABLE_II: [[(f64, f64); 4]; 4] = [
        [(2.26, 0.19), (2.6, 0.14), (3.3, 0.09), (3.42, 0.07)],
        [(3.08, 0.23), (3.12, 0.07), (3.4, 0.13), (3.68, 0.12)],
        [(2.3, 0.18), (2.6, 0.13), (3.32, 0.17), (3.58, 0.26)],
        [(1.78, 0.25), (2.5, 0.06), (2.8, 0.17), (3.14, 0.14)],
    ];
    /// Table III: B-BFM only, IMM only, full: pouring, cabinet.
    pub const TABLE_III: [(f64, f64, f64, f64); 3] = [
        (4.60, 0.00, 6.21, 2.29),
        (3.38, 0.47, 6.70, 1.46),
        (1.86, 0.13, 4.50, 0.54),
    ];
    /// Table IV: I(z; y) pouring, cabinet (estimator and units not stated in the paper).
    pub const TABLE_IV: [(f64, f64); 4] = [
        (0.039, 0.047),
        (0.082, 0.071),
        (0.041, 0.041),
        (0.088, 0.097),
    ];
}

/// The method's name as the paper's tables print it.
fn method(f: FusionKind) -> &'static str {
    match f {
        FusionKind::PcState => "PC ‖ State",
        FusionKind::Concat => "Audio ‖ PC ‖ State",
        FusionKind::Maniwav => "ManiWAV fusion",
        FusionKind::Hierarchical => "Ours (hierarchical)",
        FusionKind::BbfmOnly => "B-BFM only",
        FusionKind::ImmOnly => "IMM only",
    }
}

/// Finished cells, looked up by the caller's function.
type Lookup<'a> = &'a dyn Fn(&Cell) -> Result<Option<CellResult>, HilError>;

/// The pooled evaluation of one method on one task and container, and its training seeds.
struct Pooled {
    row: Option<Row>,
    seeds: usize,
}

fn pooled(
    find: Lookup,
    seeds: u64,
    task: TaskKind,
    fusion: FusionKind,
    container: ContainerId,
) -> Result<Pooled, HilError> {
    let mut verdicts: Vec<Verdict> = Vec::new();
    let mut n_seeds = 0;
    for seed in 0..seeds {
        let cell = Cell::Eval {
            task,
            fusion,
            seed,
            container,
        };
        if let Some(CellResult::Eval { verdicts: v, .. }) = find(&cell)? {
            verdicts.extend(v);
            n_seeds += 1;
        }
    }
    let c = (task == TaskKind::Pour).then_some(container);
    Ok(Pooled {
        row: (!verdicts.is_empty())
            .then(|| diagnose::summarise(task, c, ScriptedActor::Expert, &verdicts)),
        seeds: n_seeds,
    })
}

/// Table IV's estimates of one method over its training seeds.
fn mi(find: Lookup, seeds: u64, task: TaskKind, fusion: FusionKind) -> Result<Stats, HilError> {
    let mut nats = Vec::new();
    for seed in 0..seeds {
        if let Some(CellResult::Mi { estimate, .. }) = find(&Cell::Mi { task, fusion, seed })? {
            nats.push(estimate.nats);
        }
    }
    Ok(Stats::of(&nats))
}

const NONE: &str = "–";

fn pm_or_none(s: &Stats) -> String {
    if s.n == 0 {
        NONE.into()
    } else {
        format!("{} (n={})", pm(s), s.n)
    }
}

fn paper_pm((m, s): (f64, f64)) -> String {
    format!("{m:.2} ± {s:.2}")
}

/// Whether our means order the methods as the paper's do (lower first unless
/// `higher_is_better`): it differs where a pair is strictly ordered one way here and the other
/// way in the paper; ties here contradict nothing.
fn ordering(names: &[&str], ours: &[f64], paper: &[f64], higher_is_better: bool) -> String {
    if ours.iter().any(|v| !v.is_finite()) {
        return "ordering: not all cells finished yet".into();
    }
    let better = |v: &[f64], a: usize, b: usize| {
        if higher_is_better {
            v[a] > v[b]
        } else {
            v[a] < v[b]
        }
    };
    let mut order: Vec<usize> = (0..paper.len()).collect();
    order.sort_by(|&a, &b| {
        let o = paper[a].total_cmp(&paper[b]);
        if higher_is_better {
            o.reverse()
        } else {
            o
        }
    });
    let sign = if higher_is_better { " > " } else { " < " };
    let paper_order = order
        .iter()
        .map(|&i| names[i])
        .collect::<Vec<_>>()
        .join(sign);
    let mut contradictions = Vec::new();
    for (x, &a) in order.iter().enumerate() {
        for &b in &order[x + 1..] {
            if better(paper, a, b) && better(ours, b, a) {
                contradictions.push(format!("{}{sign}{} here", names[b], names[a]));
            }
        }
    }
    if contradictions.is_empty() {
        format!("ordering agrees with the paper ({paper_order}; ties here contradict nothing)")
    } else {
        format!(
            "ordering DIFFERS from the paper ({paper_order}): {}",
            contradictions.join(", ")
        )
    }
}

/// One method's figure in a picture: (series, mean, std).
type Point = (String, f64, f64);

/// Points at one place along a picture's x axis (a task or a container).
type Group = (String, Vec<Point>);

/// A picture of one table: (file, title, groups).
type Picture = (&'static str, &'static str, Vec<Group>);

type Charts = Vec<Picture>;

/// Everything the report shows, computed from the finished cells.
struct Report {
    md: String,
    csv: Vec<(&'static str, String)>,
    /// Per table: (group label, [(series, mean, std)]).
    charts: Charts,
}

/// Writes the report into `dir` and returns the Markdown file's path.
pub fn write(
    dir: &Path,
    spec: &RunSpec,
    cells: &[Cell],
    find: impl Fn(&Cell) -> Result<Option<CellResult>, HilError>,
) -> Result<PathBuf, HilError> {
    let report = build(spec, cells, &find)?;
    let md = dir.join("tables.md");
    write_file(&md, &report.md)?;
    for (name, text) in &report.csv {
        write_file(&dir.join(name), text)?;
    }
    for (file, title, groups) in &report.charts {
        chart(&dir.join(file), title, groups)?;
    }
    Ok(md)
}

fn write_file(path: &Path, text: &str) -> Result<(), HilError> {
    avp_dataset::durable::write_atomic(path, text.as_bytes()).map_err(|e| HilError::io(path, e))
}

fn tasks_of(spec: &RunSpec) -> Vec<TaskKind> {
    spec.tasks.iter().filter_map(|t| t.parse().ok()).collect()
}

fn build(spec: &RunSpec, cells: &[Cell], find: Lookup) -> Result<Report, HilError> {
    let tasks = tasks_of(spec);
    let k = spec.seeds;
    let mut md = String::new();
    let mut csv = Vec::new();
    let mut charts = Vec::new();
    header(&mut md, spec, cells, find)?;

    // Table I and III share their rows' shape: a method on cup i (or the cabinet).
    let sections: [(&str, &str, Vec<FusionKind>, &str); 2] = [
        (
            "Table I: comparison",
            "table1",
            COMPARED.to_vec(),
            "table1.svg",
        ),
        (
            "Table III: ablations",
            "table3",
            ABLATIONS
                .into_iter()
                .chain([FusionKind::Hierarchical])
                .collect(),
            "table3.svg",
        ),
    ];
    for (title, stem, methods, svg) in sections {
        let _ = writeln!(md, "\n## {title}\n");
        let mut rows_csv = String::from(
            "task,method,score_mean,score_std,paper_metric_mean,paper_metric_std,paper_metric_n,failed,n,failed_ci_lo,failed_ci_hi,training_seeds,paper_mean,paper_std\n",
        );
        let mut groups = Vec::new();
        for &task in &tasks {
            let paper_metric = match task {
                TaskKind::Pour => "air column, unspilled (cm)",
                TaskKind::Cabinet => "S",
            };
            let _ = writeln!(
                md,
                "**{task}** (score: lower is better; a failure never scores as well as a success)\n\n\
                 | method | score | {paper_metric} | failed (95 % CI) | training seeds | paper |\n|---|---|---|---|---|---|"
            );
            let (mut ours, mut theirs, mut names, mut series) = (vec![], vec![], vec![], vec![]);
            for &f in &methods {
                let p = pooled(find, k, task, f, ContainerId::I)?;
                let reference = paper_figure(stem, task, f);
                let (score, metric, failed) = match &p.row {
                    Some(r) => (
                        pm_or_none(&r.score),
                        pm_or_none(&r.paper),
                        r.failures.to_string(),
                    ),
                    None => (NONE.into(), NONE.into(), NONE.into()),
                };
                let _ = writeln!(
                    md,
                    "| {} | {score} | {metric} | {failed} | {}/{k} | {} |",
                    method(f),
                    p.seeds,
                    paper_pm(reference)
                );
                let score_mean = p.row.as_ref().map_or(f64::NAN, |r| r.score.mean);
                if let Some(r) = &p.row {
                    let (lo, hi) = r.failures.wilson95();
                    let _ = writeln!(
                        rows_csv,
                        "{task},{f},{},{},{},{},{},{},{},{lo:.4},{hi:.4},{},{},{}",
                        r.score.mean,
                        r.score.std,
                        r.paper.mean,
                        r.paper.std,
                        r.paper.n,
                        r.failures.k,
                        r.failures.n,
                        p.seeds,
                        reference.0,
                        reference.1
                    );
                    series.push((method(f).to_string(), r.score.mean, r.score.std));
                }
                ours.push(score_mean);
                theirs.push(reference.0);
                names.push(method(f));
            }
            let _ = writeln!(md, "\n{}\n", ordering(&names, &ours, &theirs, false));
            groups.push((task.name().to_string(), series));
        }
        csv.push((
            if stem == "table1" {
                "table1.csv"
            } else {
                "table3.csv"
            },
            rows_csv,
        ));
        charts.push((svg, title, groups));
    }

    if tasks.contains(&TaskKind::Pour) {
        table_ii(&mut md, &mut csv, &mut charts, find, k)?;
    }
    table_iv(&mut md, &mut csv, &mut charts, find, k, &tasks)?;
    Ok(Report { md, csv, charts })
}

fn paper_figure(stem: &str, task: TaskKind, f: FusionKind) -> (f64, f64) {
    let pick = |(pm, ps, cm, cs): (f64, f64, f64, f64)| match task {
        TaskKind::Pour => (pm, ps),
        TaskKind::Cabinet => (cm, cs),
    };
    if stem == "table1" {
        let i = COMPARED.iter().position(|&m| m == f).unwrap_or(0);
        pick(paper::TABLE_I[i])
    } else {
        let i = match f {
            FusionKind::BbfmOnly => 0,
            FusionKind::ImmOnly => 1,
            _ => 2,
        };
        pick(paper::TABLE_III[i])
    }
}

fn table_ii(
    md: &mut String,
    csv: &mut Vec<(&'static str, String)>,
    charts: &mut Charts,
    find: Lookup,
    k: u64,
) -> Result<(), HilError> {
    let _ = writeln!(
        md,
        "\n## Table II: zero-shot pouring into containers ii–v (trained on i)\n\n\
         Score (cm, lower is better), failed, and the paper's air column.\n\n\
         | method | ii | iii | iv | v |\n|---|---|---|---|---|"
    );
    let mut text =
        String::from("method,container,score_mean,score_std,failed,n,paper_mean,paper_std\n");
    let mut groups: Vec<Group> = NOVEL_CONTAINERS
        .iter()
        .map(|c| (c.numeral().to_string(), Vec::new()))
        .collect();
    let mut by_container: Vec<(Vec<f64>, Vec<f64>)> = vec![(vec![], vec![]); 4];
    for (m, &f) in COMPARED.iter().enumerate() {
        let mut cells = Vec::new();
        for (c, &container) in NOVEL_CONTAINERS.iter().enumerate() {
            let p = pooled(find, k, TaskKind::Pour, f, container)?;
            let reference = paper::TABLE_II[m][c];
            match &p.row {
                Some(r) => {
                    cells.push(format!(
                        "{}, failed {} · paper {}",
                        pm_or_none(&r.score),
                        r.failures,
                        paper_pm(reference)
                    ));
                    let _ = writeln!(
                        text,
                        "{f},{},{},{},{},{},{},{}",
                        container.numeral(),
                        r.score.mean,
                        r.score.std,
                        r.failures.k,
                        r.failures.n,
                        reference.0,
                        reference.1
                    );
                    groups[c]
                        .1
                        .push((method(f).to_string(), r.score.mean, r.score.std));
                    by_container[c].0.push(r.score.mean);
                }
                None => {
                    cells.push(format!("– · paper {}", paper_pm(reference)));
                    by_container[c].0.push(f64::NAN);
                }
            }
            by_container[c].1.push(reference.0);
        }
        let _ = writeln!(md, "| {} | {} |", method(f), cells.join(" | "));
    }
    let names: Vec<&str> = COMPARED.iter().map(|&f| method(f)).collect();
    let _ = writeln!(md);
    for (c, (ours, theirs)) in by_container.iter().enumerate() {
        let _ = writeln!(
            md,
            "- container {}: {}",
            NOVEL_CONTAINERS[c].numeral(),
            ordering(&names, ours, theirs, false)
        );
    }
    csv.push(("table2.csv", text));
    charts.push(("table2.svg", "Table II: zero-shot containers", groups));
    Ok(())
}

fn table_iv(
    md: &mut String,
    csv: &mut Vec<(&'static str, String)>,
    charts: &mut Charts,
    find: Lookup,
    k: u64,
    tasks: &[TaskKind],
) -> Result<(), HilError> {
    let _ = writeln!(
        md,
        "\n## Table IV: I(z_t; y) in nats (higher: the embedding says more about the outcome)\n\n\
         y is the poured volume (mL) for pouring and S for the cabinet. z_t is the fused \
         embedding at every control step (10 Hz) of held-out rollouts of each policy (direct \
         loop), paired with its episode's y. {BIAS_NOTE}\n\n\
         | method | {} |\n|---|{}",
        tasks
            .iter()
            .map(|t| format!("{t} (paper)"))
            .collect::<Vec<_>>()
            .join(" | "),
        "---|".repeat(tasks.len())
    );
    let mut text = String::from("task,method,nats_mean,nats_std,training_seeds,paper\n");
    let mut groups = Vec::new();
    let mut orders = Vec::new();
    for &task in tasks {
        let mut series = Vec::new();
        let (mut ours, mut theirs) = (vec![], vec![]);
        for (m, &f) in COMPARED.iter().enumerate() {
            let s = mi(find, k, task, f)?;
            let reference = match task {
                TaskKind::Pour => paper::TABLE_IV[m].0,
                TaskKind::Cabinet => paper::TABLE_IV[m].1,
            };
            if s.n > 0 {
                let _ = writeln!(text, "{task},{f},{},{},{},{reference}", s.mean, s.std, s.n);
                series.push((method(f).to_string(), s.mean, s.std));
            }
            ours.push(s.mean);
            theirs.push(reference);
        }
        groups.push((task.name().to_string(), series));
        let names: Vec<&str> = COMPARED.iter().map(|&f| method(f)).collect();
        orders.push(format!(
            "- {task}: {}",
            ordering(&names, &ours, &theirs, true)
        ));
    }
    for (m, &f) in COMPARED.iter().enumerate() {
        let cells: Vec<String> = tasks
            .iter()
            .map(|&task| {
                let reference = match task {
                    TaskKind::Pour => paper::TABLE_IV[m].0,
                    TaskKind::Cabinet => paper::TABLE_IV[m].1,
                };
                let s = mi(find, k, task, f).unwrap_or(Stats::of(&[]));
                let ours = if s.n == 0 {
                    NONE.to_string()
                } else {
                    format!("{:.3} ± {:.3} (seeds={})", s.mean, s.std, s.n)
                };
                format!("{ours} ({reference:.3})")
            })
            .collect();
        let _ = writeln!(md, "| {} | {} |", method(f), cells.join(" | "));
    }
    let _ = writeln!(md, "\n{}", orders.join("\n"));
    csv.push(("table4.csv", text));
    charts.push(("table4.svg", "Table IV: I(z; y), nats", groups));
    Ok(())
}

/// The run's budget, data and timings.
fn header(md: &mut String, spec: &RunSpec, cells: &[Cell], find: Lookup) -> Result<(), HilError> {
    let b: &Budget = &spec.budget;
    let done = cells.iter().map(find).collect::<Result<Vec<_>, _>>()?;
    let finished = done.iter().filter(|d| d.is_some()).count();
    let _ = writeln!(
        md,
        "# avp experiment: the paper's tables on the simulated tasks\n\n\
         {finished} of {} cells finished. Training seeds K = {}. The same budget for every \
         variant: config `{}`, {} demonstrations per task (DART noise {} pour, {} cabinet), \
         state input: pour `measured`, cabinet `{}`; {} points, {} (pour) and {} (cabinet) steps of batch {} (AdamW, peak lr {}, {} warm-up steps); {} held-out episodes \
         (seeds from 100) per training seed and container, through the host's controller in \
         virtual time; {} rollouts per training seed for Table IV.\n",
        cells.len(),
        spec.seeds,
        b.config,
        b.demos,
        b.pour_noise,
        b.cabinet_noise,
        b.cabinet_state_input,
        b.points,
        b.pour_steps,
        b.cabinet_steps,
        b.batch_size,
        b.lr,
        b.warmup_steps,
        b.episodes,
        b.mi_episodes
    );
    let mut stages: std::collections::BTreeMap<&str, (f64, usize)> = Default::default();
    for (c, d) in cells.iter().zip(&done) {
        if let Some(r) = d {
            let e = stages.entry(c.stage()).or_default();
            e.0 += r.seconds();
            e.1 += 1;
            if let CellResult::Collect {
                episodes,
                steps,
                failures,
                ..
            } = r
            {
                let _ = writeln!(
                    md,
                    "- {}: {episodes} demonstrations, {steps} steps, {failures} failed (kept)",
                    c.id()
                );
            }
        }
    }
    let _ = writeln!(md, "\n| stage | cells finished | time (h) |\n|---|---|---|");
    for (stage, (s, n)) in stages {
        let _ = writeln!(md, "| {stage} | {n} | {:.2} |", s / 3600.0);
    }
    Ok(())
}

/// Points with ± std bars, one colour per series, grouped along x.
fn chart(path: &Path, title: &str, groups: &[Group]) -> Result<(), HilError> {
    let root = SVGBackend::new(path, (720, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let values: Vec<f64> = groups
        .iter()
        .flat_map(|(_, s)| s.iter().flat_map(|&(_, m, sd)| [m - sd, m + sd]))
        .filter(|v| v.is_finite())
        .collect();
    let lo = values.iter().copied().fold(0.0, f64::min);
    let hi = values.iter().copied().fold(1e-3, f64::max) * 1.1;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 18))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(50)
        .build_cartesian_2d(-0.5f64..groups.len().max(1) as f64 - 0.5, lo..hi)
        .map_err(draw_err)?;
    let labels: Vec<String> = groups.iter().map(|(g, _)| g.clone()).collect();
    chart
        .configure_mesh()
        .x_labels(groups.len().max(1))
        .x_label_formatter(&|x| {
            let i = x.round();
            if (x - i).abs() < 1e-6 && i >= 0.0 {
                labels.get(i as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .disable_x_mesh()
        .draw()
        .map_err(draw_err)?;
    let series: Vec<String> = {
        let mut s: Vec<String> = Vec::new();
        for (_, g) in groups {
            for (name, _, _) in g {
                if !s.contains(name) {
                    s.push(name.clone());
                }
            }
        }
        s
    };
    for (j, name) in series.iter().enumerate() {
        let colour = Palette99::pick(j).to_rgba();
        let offset = (j as f64 + 0.5) / series.len() as f64 * 0.8 - 0.4;
        let points: Vec<(f64, f64, f64)> = groups
            .iter()
            .enumerate()
            .filter_map(|(i, (_, g))| {
                g.iter()
                    .find(|(n, _, _)| n == name)
                    .map(|&(_, m, sd)| (i as f64 + offset, m, sd))
            })
            .collect();
        chart
            .draw_series(points.iter().map(|&(x, m, sd)| {
                ErrorBar::new_vertical(x, m - sd, m, m + sd, colour.filled(), 6)
            }))
            .map_err(draw_err)?
            .label(name.clone())
            .legend(move |(x, y)| Circle::new((x, y), 4, colour.filled()));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(draw_err)?;
    root.present().map_err(draw_err)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ordering_names_agreement_and_difference() {
        let names = ["a", "b", "c"];
        let agrees = ordering(&names, &[1.0, 2.0, 3.0], &[0.5, 0.9, 4.0], false);
        assert!(
            agrees.starts_with("ordering agrees with the paper (a < b < c"),
            "{agrees}"
        );
        let ties = ordering(&names, &[1.0, 1.0, 1.0], &[0.5, 0.9, 4.0], false);
        assert!(ties.starts_with("ordering agrees"), "{ties}");
        assert_eq!(
            ordering(&names, &[2.0, 1.0, 3.0], &[0.5, 0.9, 4.0], false),
            "ordering DIFFERS from the paper (a < b < c): b < a here"
        );
        assert_eq!(
            ordering(&names, &[0.3, 0.1, 0.2], &[0.1, 0.3, 0.2], true),
            "ordering DIFFERS from the paper (b > c > a): c > b here, a > b here, a > c here"
        );
        assert!(
            ordering(&names, &[f64::NAN, 1.0, 2.0], &[1.0, 2.0, 3.0], false)
                .contains("not all cells finished")
        );
    }
}
