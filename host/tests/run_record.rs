//! `avp record` end to end: the binary, the bench's MCU on a pty for audio, a replay buffer
//! for point clouds, the emulated NUC streaming state. Enter starts the next episode, `q`
//! finishes; Ctrl-C (and even SIGKILL) keeps every finished episode.

mod run_common;

use std::path::Path;
use std::time::Instant;

use avp_dataset::ReplayBuffer;
use run_common::record::{rig, Recording};

fn check_store(path: &Path, episodes: usize) -> ReplayBuffer {
    let buf = ReplayBuffer::open(path).unwrap();
    assert_eq!(
        buf.n_episodes(),
        episodes,
        "episode ends {:?}",
        buf.episode_ends()
    );
    assert_eq!(buf.n_points(), 32);
    for i in 0..episodes {
        let rows = buf.episode_range(i).unwrap();
        assert!(rows.len() >= 5, "episode {i} has {} steps", rows.len());
        let state = buf.read_state(rows.clone()).unwrap();
        let action = buf.read_action(rows.clone()).unwrap();
        // Kinesthetic teaching: the action is the next measured pose.
        assert_eq!(&action[..10 * (rows.len() - 1)], &state[10..]);
        assert!((state[0] - run_common::START[0] as f32).abs() < 1e-3);
        let mel = buf.read_audio_mel(rows.clone()).unwrap();
        assert!(mel.iter().any(|&q| q > 0), "audio frames recorded");
        let cloud = buf.read_point_cloud(rows).unwrap();
        assert!(cloud.iter().all(|v| v.is_finite()));
        assert_eq!(buf.episode_meta(i).unwrap().task, "pour");
    }
    buf
}

#[test]
fn enter_starts_the_next_episode_and_q_finishes() {
    let rig = rig();
    let spawned = Instant::now();
    let mut rec = Recording::start(&rig.config, &[]);
    // A second or so of demonstration in each episode, as the recording itself reports it.
    let before_enter = rec.wait_for_steps(1, 10);
    rec.key("");
    let before_q = rec.wait_for_steps(2, 5);
    rec.key("q");
    let done = rec.wait_for(" holds ");
    let elapsed = spawned.elapsed();
    assert_eq!(rec.exit_code(), 0);
    assert!(done.contains("holds 2 episodes"), "{done}");
    let buf = check_store(&rig.store, 2);
    let [first, second] = [0, 1].map(|i| buf.episode_range(i).unwrap().len());
    // Enter ends the episode where it was pressed: every step before it is kept, and the
    // next episode is not swallowed (generous: a loaded machine delays the key).
    assert!(
        (before_enter..=before_enter + 30).contains(&first),
        "{before_enter} steps when Enter was pressed, {first} in the episode"
    );
    assert!(second >= before_q, "{before_q} steps at q, {second} kept");
    // Steps lie 100 ms apart in host time: never more of them than that allows.
    let ticks = (elapsed.as_secs_f64() / 0.1) as usize + 1;
    assert!(
        first + second <= ticks,
        "{first} + {second} steps in {elapsed:?}"
    );
    drop(rig.dir);
}

#[test]
fn ctrl_c_keeps_the_finished_episodes() {
    let rig = rig();
    let mut rec = Recording::start(&rig.config, &[]);
    rec.wait_for_steps(1, 5);
    rec.key("");
    rec.wait_for("episode 1 saved");
    // Interrupted with an unfinished episode under way, which is dropped.
    rec.wait_for("episode 2 started");
    rec.signal(libc::SIGINT);
    let done = rec.wait_for("interrupted");
    assert_eq!(rec.exit_code(), 0);
    assert!(done.contains("1 finished episodes"), "{done}");
    check_store(&rig.store, 1);
}

#[test]
fn a_killed_recording_is_resumed_with_its_finished_episodes() {
    let rig = rig();
    let mut rec = Recording::start(&rig.config, &[]);
    rec.wait_for_steps(1, 5);
    rec.key("");
    // Reported once it is durably appended.
    rec.wait_for("episode 1 saved");
    rec.signal(libc::SIGKILL);
    assert_eq!(rec.exit_code(), -1);
    let mut partial = rig.store.clone().into_os_string();
    partial.push(".partial");
    assert!(Path::new(&partial).exists() && !rig.store.exists());
    // The next session resumes the interrupted store and adds to it.
    let mut rec = Recording::start(&rig.config, &[]);
    rec.wait_for_steps(2, 5);
    rec.key("q");
    let done = rec.wait_for(" holds ");
    assert_eq!(rec.exit_code(), 0);
    assert!(done.contains("holds 2 episodes (1 new"), "{done}");
    check_store(&rig.store, 2);
}
