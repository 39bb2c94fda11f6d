//! DAgger collection (`collect --dagger POLICY`): the learner acts while the expert labels, the
//! expert takes over from the first step the learner strays, and every recorded action is the
//! expert's label.

use avp_dataset::ReplayBuffer;
use avp_hil::actors::actor::{Actor, ScriptedActor};
use avp_hil::data::collect::{self, read_sidecar, CollectArgs};
use avp_hil::error::HilError;
use avp_hil::eval::policy_eval::fixtures::tiny_checkpoint;
use avp_hil::loops::episode::{run_dagger_episode, run_episode, EpisodeResult};
use avp_hil::sim::container::ContainerId;
use avp_hil::sim::pose::Pose;
use avp_hil::sim::task::{Privileged, TaskKind};
use avp_hil::sim::world::{EpisodeSpec, Observation};
use avp_models::{FusionKind, PolicyConfig};

const POINTS: usize = 64;

fn cabinet(seed: u64) -> EpisodeSpec {
    EpisodeSpec {
        task: TaskKind::Cabinet,
        container: ContainerId::I,
        seed,
    }
}

/// A learner that does what the episode's own expert does, and from step `let_go_at` on opens
/// the gripper (the cabinet policy's early failure: letting go of the handle mid-pull).
struct LetsGo {
    expert: Box<dyn Actor>,
    step: usize,
    let_go_at: usize,
}

impl LetsGo {
    fn new(spec: EpisodeSpec, let_go_at: usize) -> Self {
        Self {
            expert: ScriptedActor::Expert.build(spec.task, spec.seed),
            step: 0,
            let_go_at,
        }
    }
}

impl Actor for LetsGo {
    fn name(&self) -> &'static str {
        "lets-go"
    }

    fn act(&mut self, obs: &Observation, privileged: &Privileged) -> Pose {
        let own = self.expert.act(obs, privileged);
        self.step += 1;
        if self.step > self.let_go_at {
            return Pose {
                closure: 0.0,
                ..own
            };
        }
        own
    }

    fn done(&self) -> bool {
        false
    }
}

fn closure(r: &EpisodeResult, step: usize) -> f32 {
    r.steps[step].action[9]
}

#[test]
fn a_learner_that_strays_is_taken_over_and_its_steps_keep_the_experts_labels() {
    let spec = cabinet(41);
    let expert = run_episode(spec, ScriptedActor::Expert, POINTS, true);
    assert!(!expert.verdict.failed(), "the expert closes this cabinet");

    let mut learner = LetsGo::new(spec, 6);
    let r = run_dagger_episode(spec, POINTS, 0.0, &mut learner);
    assert_eq!(r.learner_steps, 6, "the learner acted until it let go");
    // Until then the world went as under the expert, so the labels are the expert's own.
    for k in 0..6 {
        assert_eq!(r.steps[k].state, expert.steps[k].state, "step {k}");
        assert_eq!(r.steps[k].action, expert.steps[k].action, "step {k}");
    }
    // Where the learner let go, the record keeps the expert's grip, and the expert finished.
    assert_eq!(closure(&r, 6), 1.0);
    assert!(!r.verdict.failed(), "{:?}", r.verdict);

    // A learner that never strays acts throughout and changes nothing.
    let mut faithful = LetsGo::new(spec, usize::MAX);
    let same = run_dagger_episode(spec, POINTS, 0.0, &mut faithful);
    assert_eq!(same.learner_steps, same.n_steps);
    assert_eq!(same.n_steps, expert.n_steps);
    assert_eq!(same.verdict.metric(), expert.verdict.metric());
}

fn args(out: std::path::PathBuf, policy: &std::path::Path) -> CollectArgs {
    CollectArgs {
        task: TaskKind::Pour,
        container: ContainerId::I,
        episodes: 2,
        seed: 3,
        out,
        overwrite: false,
        resume: false,
        controller: ScriptedActor::Expert,
        points: PolicyConfig::tiny().n_points,
        noise: 0.0,
        threads: Some(2),
        dagger: Some(policy.to_path_buf()),
    }
}

#[test]
fn collect_with_dagger_names_its_learner_and_refuses_what_cannot_be_labelled() {
    let dir = tempfile::tempdir().unwrap();
    let policy = dir.path().join("tiny");
    tiny_checkpoint(&policy, FusionKind::Hierarchical);
    let out = dir.path().join("dagger.zarr");
    let summary = collect::run(&args(out.clone(), &policy)).unwrap();
    assert_eq!(summary.episodes, 2);
    let buf = ReplayBuffer::open(&out).unwrap();
    for i in 0..2 {
        let side = read_sidecar(&out, i).unwrap().unwrap();
        assert_eq!(side.learner.as_deref(), Some(policy.to_str().unwrap()));
        let rows = buf.episode_range(i).unwrap().len();
        // An untrained policy soon strays from the expert, which then pours to the end.
        assert!(
            side.learner_steps < rows,
            "{} of {rows}",
            side.learner_steps
        );
        assert!(
            !side.failed,
            "episode {i}: the expert took over and finished"
        );
    }

    // A store whose collection is continued must keep its learner: a finished one moved to
    // PATH.partial reads as an interrupted run of two episodes.
    let moved = dir.path().join("resumed.zarr");
    std::fs::rename(&out, collect::partial_path(&moved)).unwrap();
    let resume = |dagger: Option<std::path::PathBuf>| {
        collect::run(&CollectArgs {
            episodes: 3,
            resume: true,
            dagger,
            ..args(moved.clone(), &policy)
        })
    };
    let e = resume(None).unwrap_err();
    assert!(
        matches!(&e, HilError::BadInput(m) if m.contains("another --dagger policy")),
        "{e}"
    );
    assert_eq!(resume(Some(policy.clone())).unwrap().newly_collected, 1);

    let bad = |a: CollectArgs, says: &str| {
        let e = collect::run(&a).unwrap_err();
        assert!(
            matches!(&e, HilError::BadInput(m) if m.contains(says)),
            "{e}"
        );
    };
    let fresh = || args(dir.path().join("other.zarr"), &policy);
    bad(
        CollectArgs {
            controller: ScriptedActor::Blind,
            ..fresh()
        },
        "needs the expert",
    );
    bad(
        CollectArgs {
            points: POINTS,
            ..fresh()
        },
        "clouds of",
    );
    bad(
        CollectArgs {
            dagger: Some(dir.path().join("missing")),
            ..fresh()
        },
        "missing",
    );
}
