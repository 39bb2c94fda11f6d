//! The policy sees what training saw: one recorded pouring episode through the three paths that
//! build a policy's observation — training's sampler (`avp_models::train::SequenceSampler`), the
//! bench's direct loop (`PolicyActor`) and the host runtime (`avp_host::run::History`, fed
//! as `avp-hil eval --loop host` feeds it) — gives bit-identical inputs at every step, and
//! training's normalised batch is the policy's own normalisation of them.

use avp_edge::quant::onset_strength_from_u16;
use avp_hil::actors::actor::Actor;
use avp_hil::actors::expert::PourExpert;
use avp_hil::actors::policy_actor::PolicyActor;
use avp_hil::eval::policy_eval::fixtures::{pour_spec, tiny_checkpoint_with};
use avp_hil::eval::policy_eval::{load_policy, settings_for};
use avp_hil::loops::host_loop::{audio_sample, robot_state};
use avp_hil::sim::world::{Observation, StepAudio, World, CONTROL_HZ, FRAMES_PER_STEP};
use avp_host::motion::{Seconds, TimedActions, CONTROL_PERIOD};
use avp_host::run::{History, ObservationLayout, Sample, TimedCloud};
use avp_models::policy::Observation as PolicyObservation;
use avp_models::train::{SequenceSampler, TrainData};
use avp_models::window::StateInput;
use avp_models::FusionKind;

/// One recorded control step: what the simulator observed, the wire frames behind its audio,
/// and the measured pose behind its state.
struct Recorded {
    obs: Observation,
    frames: Vec<avp_edge::Features>,
    measured: avp_hil::sim::pose::Pose,
    action: [f32; 10],
}

/// `n` expert steps of a pouring episode, observed as `World::observe` does (measured state,
/// cloud, then the step's frames).
fn record(n: usize, n_points: usize) -> Vec<Recorded> {
    let spec = pour_spec(21);
    let mut world = World::new(spec, n_points);
    let mut expert = PourExpert::new(spec.seed);
    (0..n)
        .map(|k| {
            let measured = world.measured_state();
            let point_cloud = world.point_cloud();
            let frames = world.take_frames();
            assert_eq!(
                frames.len(),
                FRAMES_PER_STEP,
                "step {k}: a full step of frames"
            );
            let mut audio = StepAudio::default();
            for (slot, f) in frames.iter().enumerate() {
                audio.mel_q[slot] = f.mel_q;
                audio.onset[slot] = f.onset;
                audio.onset_strength[slot] = onset_strength_from_u16(f.onset_strength_q);
            }
            let obs = Observation {
                step: k,
                time_s: world.time_s(),
                state: measured.to_vec10(),
                point_cloud,
                audio,
            };
            let a = expert.act(&obs, &world.privileged());
            world.set_target(a);
            world.step(1.0 / f64::from(CONTROL_HZ));
            Recorded {
                obs,
                frames,
                measured,
                action: a.to_vec10(),
            }
        })
        .collect()
}

/// The episode as a training store holds it, read for a policy with `input`.
fn train_data(steps: &[Recorded], n_points: usize, input: StateInput) -> TrainData {
    let measured: Vec<f32> = steps.iter().flat_map(|s| s.obs.state).collect();
    let action: Vec<f32> = steps.iter().flat_map(|s| s.action).collect();
    let episodes: Vec<std::ops::Range<usize>> = std::iter::once(0..steps.len()).collect();
    TrainData {
        n_points,
        point_cloud: steps
            .iter()
            .flat_map(|s| s.obs.point_cloud.iter().flatten().copied())
            .collect(),
        state_dim: input.width(),
        state: input.rows(&measured, &action, &episodes),
        action,
        audio_mel: steps
            .iter()
            .flat_map(|s| s.obs.audio.mel_q.iter().flatten().copied())
            .collect(),
        episodes,
        fingerprint: String::new(),
        path: String::new(),
    }
}

/// Host time of control step `k` (s).
fn step_time(k: usize) -> f64 {
    1.0 + 0.1 * k as f64
}

/// Feeds step `k` to the host's history as its sensors would deliver it: the step's frames
/// 10 ms apart, its cloud and its state, all just before the step's control tick.
fn feed(history: &mut History, k: usize, step: &Recorded) {
    let tick = step_time(k) - 1e-3;
    for (j, f) in step.frames.iter().enumerate() {
        let t = tick - (FRAMES_PER_STEP - 1 - j) as f64 * 0.01;
        history.push(audio_sample(f, Seconds(t).as_us()));
    }
    history.push(Sample::Cloud(TimedCloud {
        t: Seconds(tick),
        points: step.obs.point_cloud.clone(),
    }));
    history.push(Sample::Robot(robot_state(Seconds(tick), &step.measured)));
}

/// Asserts two observations bit-identical, naming the first value that differs.
fn same(a: &PolicyObservation, b: &PolicyObservation, what: &str) {
    for (field, x, y) in [
        ("mel_db", &a.mel_db, &b.mel_db),
        ("point_cloud", &a.point_cloud, &b.point_cloud),
        ("state", &a.state, &b.state),
    ] {
        assert_eq!(x.len(), y.len(), "{what}: {field} lengths");
        if let Some(i) = (0..x.len()).find(|&i| x[i].to_bits() != y[i].to_bits()) {
            panic!("{what}: {field}[{i}] is {} and {}", x[i], y[i]);
        }
    }
}

#[test]
fn training_evaluation_and_the_host_build_identical_policy_inputs() {
    identical_inputs(StateInput::Measured);
}

#[test]
fn with_the_commanded_pose_too() {
    identical_inputs(StateInput::MeasuredAndCommanded);
}

#[test]
fn with_the_push_offset_too() {
    identical_inputs(StateInput::MeasuredAndPushOffset);
}

fn identical_inputs(input: StateInput) {
    avp_models::set_num_threads(1);
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_checkpoint_with(dir.path(), input, FusionKind::Hierarchical);
    let policy = load_policy(dir.path(), "cpu").unwrap();
    let shape = policy.observation_shape();
    assert!(shape.uses_audio);
    // More frames per window than the first step has, so the start is padded.
    assert!(shape.audio_frames > FRAMES_PER_STEP);
    let steps = record(12, cfg.n_points);
    let data = train_data(&steps, cfg.n_points, input);
    let sampler = SequenceSampler::new(&data, &cfg);
    let m = policy.manifest();
    let mut ctl = PolicyActor::new(&policy, settings_for(&pour_spec(21), 1)).unwrap();
    let mut history = History::new(ObservationLayout::of(&shape));
    assert!(sampler.len() >= 8, "{} windows", sampler.len());
    // Window `k` starts at step k − (N_o − 1): its newest observation is step k.
    for (k, step) in steps.iter().enumerate().take(sampler.len()) {
        let before = k.checked_sub(1).map(|j| &steps[j].action);
        ctl.push(&step.obs, before);
        feed(&mut history, k, step);
        if let Some(a) = before {
            // The host's controller commanded it at the step before, stamped with that step.
            let t = Seconds(step_time(k - 1));
            history.push_commanded(&TimedActions::uniform(t, CONTROL_PERIOD, &[*a]));
        }
        let eval: PolicyObservation = ctl.policy_observation().unwrap();
        let train = sampler.observation(&data, k, true);
        let host = history.observation(Seconds(step_time(k))).unwrap();
        assert_eq!(eval.mel_db.len(), shape.mel_len(), "step {k}");
        same(&train, &eval, &format!("training and evaluation, step {k}"));
        same(&host, &eval, &format!("the host and evaluation, step {k}"));

        // What the network gets: training's batch is the policy's normalisation of the same.
        let (want, _) = sampler.batch(&data, &[k], &m.state_normaliser, &m.action_normaliser, true);
        let got = policy.observation_tensors(&eval).unwrap();
        let mel = want.mel.as_ref().unwrap();
        assert!(got.mel.unwrap().equal(mel), "audio of step {k}");
        assert!(got.points.equal(&want.points), "clouds of step {k}");
        assert!(got.state.equal(&want.state), "states of step {k}");
    }
    // The first window repeats step 0 and pads its audio with step 0's first frame.
    let first = sampler.observation(&data, 0, true);
    let (t, mels) = (shape.audio_frames, shape.n_mels);
    let w = input.width();
    assert_eq!(first.state[..w], first.state[w..]);
    if input == StateInput::MeasuredAndCommanded {
        // Step 0 was told to stay; step 1's command is step 0's action.
        assert_eq!(first.state[..10], first.state[10..20]);
        let second = sampler.observation(&data, 1, true);
        assert_eq!(second.state[w + 10..], steps[0].action);
        assert_ne!(second.state[w..w + 10], second.state[w + 10..]);
    }
    let oldest = &first.mel_db[..mels];
    let pad = t - FRAMES_PER_STEP;
    assert!((0..=pad).all(|f| &first.mel_db[f * mels..(f + 1) * mels] == oldest));
}
