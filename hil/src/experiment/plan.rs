//! What an experiment runs: its budget (the same for every variant) and its cells, in the order
//! that gives every table a first figure as early as possible (one training seed after another).

use avp_models::window::StateInput;
use avp_models::{FusionKind, ModelError};
use serde::{Deserialize, Serialize};

use crate::sim::container::ContainerId;
use crate::sim::task::TaskKind;

/// Table I's methods, in the paper's order.
pub const COMPARED: [FusionKind; 4] = [
    FusionKind::PcState,
    FusionKind::Concat,
    FusionKind::Maniwav,
    FusionKind::Hierarchical,
];

/// Table III's ablations (beside the full model).
pub const ABLATIONS: [FusionKind; 2] = [FusionKind::BbfmOnly, FusionKind::ImmOnly];

/// Table II's containers: zero-shot, with policies trained on cup i.
pub const NOVEL_CONTAINERS: [ContainerId; 4] = [
    ContainerId::Ii,
    ContainerId::Iii,
    ContainerId::Iv,
    ContainerId::V,
];

/// Held-out episodes start here (demonstrations use seeds from 0).
pub const HELD_OUT_SEED: u64 = 100;

/// Everything that decides an experiment's figures; a run folder keeps the budget it was
/// started with, and continuing it under another is refused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Budget {
    /// Demonstrations per task (container i for pouring).
    pub demos: usize,
    /// DART noise of the demonstrations, per task (the recipe's).
    pub pour_noise: f64,
    pub cabinet_noise: f64,
    /// What the cabinet's policies read beside the measured pose (`measured`, `commanded`,
    /// `push_offset`): the recipe's push offset, as a push ramped against a stalled door is not
    /// in the measured pose.
    pub cabinet_state_input: String,
    /// Points per cloud.
    pub points: usize,
    /// Policy configuration (`small`, or `tiny` for `--quick`).
    pub config: String,
    /// Optimisation steps per task, batch, peak learning rate and warm-up: the same for every
    /// variant. The cabinet gets more steps: at the pour's budget every cabinet variant failed
    /// every episode, so its table could not separate methods.
    pub pour_steps: u64,
    pub cabinet_steps: u64,
    pub batch_size: usize,
    pub lr: f64,
    pub warmup_steps: u64,
    /// Held-out episodes per training seed and container.
    pub episodes: usize,
    /// Episodes whose rollouts give Table IV's samples, per training seed.
    pub mi_episodes: usize,
    /// Episode time limit (s), if shorter than the task's own (`--quick` only).
    pub max_episode_s: Option<f64>,
}

impl Budget {
    /// The full run: about 9 to 10 hours on a 2-core machine for both tasks with K = 3.
    pub fn full() -> Self {
        Self {
            demos: 100,
            pour_noise: 1.0,
            cabinet_noise: 0.5,
            cabinet_state_input: "push_offset".into(),
            points: 256,
            config: "small".into(),
            pour_steps: 1500,
            cabinet_steps: 4000,
            batch_size: 32,
            lr: 3e-4,
            warmup_steps: 150,
            episodes: 20,
            mi_episodes: 10,
            max_episode_s: None,
        }
    }

    /// `--quick`: tiny data, network and episodes; checks that every table comes out.
    pub fn quick() -> Self {
        Self {
            demos: 2,
            points: 32,
            config: "tiny".into(),
            pour_steps: 2,
            cabinet_steps: 2,
            batch_size: 2,
            warmup_steps: 1,
            episodes: 1,
            mi_episodes: 1,
            max_episode_s: Some(1.0),
            ..Self::full()
        }
    }

    /// What a task's policies read as their state.
    pub fn state_input(&self, task: TaskKind) -> Result<StateInput, ModelError> {
        match task {
            TaskKind::Cabinet => self.cabinet_state_input.parse(),
            TaskKind::Pour => Ok(StateInput::Measured),
        }
    }

    /// Optimisation steps of a task's trainings.
    pub fn steps(&self, task: TaskKind) -> u64 {
        match task {
            TaskKind::Pour => self.pour_steps,
            TaskKind::Cabinet => self.cabinet_steps,
        }
    }

    pub fn noise(&self, task: TaskKind) -> f64 {
        match task {
            TaskKind::Pour => self.pour_noise,
            TaskKind::Cabinet => self.cabinet_noise,
        }
    }
}

/// One unit of work; finished cells are kept and skipped on a rerun.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Cell {
    Collect {
        task: TaskKind,
    },
    Train {
        task: TaskKind,
        fusion: FusionKind,
        seed: u64,
    },
    Eval {
        task: TaskKind,
        fusion: FusionKind,
        seed: u64,
        container: ContainerId,
    },
    Mi {
        task: TaskKind,
        fusion: FusionKind,
        seed: u64,
    },
}

impl Cell {
    /// The cell's file name (without `.json`), unique within a run.
    pub fn id(&self) -> String {
        match *self {
            Cell::Collect { task } => format!("collect-{task}"),
            Cell::Train { task, fusion, seed } => format!("train-{task}-{fusion}-s{seed}"),
            Cell::Eval {
                task,
                fusion,
                seed,
                container,
            } => format!("eval-{task}-{fusion}-s{seed}-{}", container.numeral()),
            Cell::Mi { task, fusion, seed } => format!("mi-{task}-{fusion}-s{seed}"),
        }
    }

    /// The stage, for timings and the ETA.
    pub fn stage(&self) -> &'static str {
        use TaskKind::{Cabinet, Pour};
        match self {
            Cell::Collect { task: Pour } => "collect pour",
            Cell::Collect { task: Cabinet } => "collect cabinet",
            Cell::Train { task: Pour, .. } => "train pour",
            Cell::Train { task: Cabinet, .. } => "train cabinet",
            Cell::Eval { task: Pour, .. } => "eval pour",
            Cell::Eval { task: Cabinet, .. } => "eval cabinet",
            Cell::Mi { task: Pour, .. } => "mutual information pour",
            Cell::Mi { task: Cabinet, .. } => "mutual information cabinet",
        }
    }
}

/// Every cell of a run over `tasks` with training seeds 0..`seeds`, in running order.
pub fn cells(tasks: &[TaskKind], seeds: u64) -> Vec<Cell> {
    let mut out: Vec<Cell> = tasks.iter().map(|&task| Cell::Collect { task }).collect();
    for seed in 0..seeds {
        for &task in tasks {
            for fusion in COMPARED.into_iter().chain(ABLATIONS) {
                out.push(Cell::Train { task, fusion, seed });
                out.push(Cell::Eval {
                    task,
                    fusion,
                    seed,
                    container: ContainerId::I,
                });
                if !COMPARED.contains(&fusion) {
                    continue;
                }
                if task == TaskKind::Pour {
                    for container in NOVEL_CONTAINERS {
                        out.push(Cell::Eval {
                            task,
                            fusion,
                            seed,
                            container,
                        });
                    }
                }
                out.push(Cell::Mi { task, fusion, seed });
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_cell_is_named_once_and_trains_before_it_evaluates() {
        let all = cells(&[TaskKind::Pour, TaskKind::Cabinet], 3);
        let ids: std::collections::BTreeSet<String> = all.iter().map(Cell::id).collect();
        assert_eq!(ids.len(), all.len());
        // 2 collections; per seed and task 6 trainings and 6 evaluations on i; per seed 4 × 4
        // zero-shot pours; per seed and task 4 MI cells.
        assert_eq!(all.len(), 2 + 3 * (2 * 12 + 16 + 2 * 4));
        for (k, c) in all.iter().enumerate() {
            if let Cell::Eval {
                task, fusion, seed, ..
            }
            | Cell::Mi { task, fusion, seed } = *c
            {
                let trained = Cell::Train { task, fusion, seed };
                assert!(
                    all[..k].contains(&trained),
                    "{} before its training",
                    c.id()
                );
            }
        }
    }
}
