//! Same seed, same episode: states, actions, clouds, audio frames and outcome are identical;
//! another seed gives another episode.

use avp_hil::actors::actor::ScriptedActor;
use avp_hil::loops::episode::run_episode;
use avp_hil::sim::container::ContainerId;
use avp_hil::sim::task::TaskKind;
use avp_hil::sim::world::EpisodeSpec;

fn same(task: TaskKind) {
    let spec = EpisodeSpec {
        task,
        container: ContainerId::I,
        seed: 42,
    };
    let a = run_episode(spec, ScriptedActor::Expert, 256, true);
    let b = run_episode(spec, ScriptedActor::Expert, 256, true);
    assert_eq!(a.verdict, b.verdict);
    assert_eq!(a.steps.len(), b.steps.len());
    for (x, y) in a.steps.iter().zip(&b.steps) {
        assert_eq!(x.state, y.state);
        assert_eq!(x.action, y.action);
        assert_eq!(x.point_cloud, y.point_cloud);
        assert_eq!(x.audio, y.audio);
    }
    let c = run_episode(
        EpisodeSpec { seed: 43, ..spec },
        ScriptedActor::Expert,
        256,
        false,
    );
    assert_ne!(a.verdict, c.verdict);
}

#[test]
fn pouring_is_deterministic_for_a_seed() {
    same(TaskKind::Pour);
}

#[test]
fn cabinet_is_deterministic_for_a_seed() {
    same(TaskKind::Cabinet);
}
