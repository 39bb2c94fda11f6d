//! `avp run` and `avp record`: the policy on the robot, and demonstrations into a dataset.
//!
//! # The controller, in real or virtual time
//!
//! [`Controller`] is the whole decision path from sensor samples to setpoints, and it never
//! reads a clock: every call takes the host time `now` ([`Seconds`], seconds on the base of
//! [`avp_protocol::host_time`]). The real-time runner ([`runner`]) calls it from a 1 kHz loop with
//! `Seconds::now()`; the bench's fast evaluation steps a simulated world and calls it with
//! simulated time, deterministically.
//!
//! ```no_run
//! # use avp_host::run::{Controller, ControllerConfig, Sample, TimedState};
//! # use avp_host::run::inference::ActionSource;
//! # use avp_host::motion::Seconds;
//! # fn world_samples(_t: Seconds) -> Vec<Sample> { vec![] }
//! # fn send_to_robot(_s: &avp_host::motion::Setpoint) {}
//! # fn f(config: ControllerConfig, start: TimedState, policy: &mut dyn ActionSource) {
//! let mut ctrl = Controller::new(config, start.t, &start).unwrap();
//! let stop = ctrl.stop_handle();                 // request(StopCause::Operator) ends an episode
//! let mut t = start.t;
//! while !ctrl.stopped() {
//!     for sample in world_samples(t) {           // audio frames, clouds, robot states,
//!         ctrl.observe(sample);                  // each stamped with its measurement time
//!     }
//!     if let Some(req) = ctrl.plan(t) {          // due at 10 Hz: the N_o-step observation
//!         let chunk = policy.act(&req.observation, req.seed);
//!         // Deliver at the time the answer arrives: `t` for an instant policy, or
//!         // `t + latency` (keep stepping meanwhile) to model a slow one.
//!         ctrl.deliver(t, req.id, chunk.as_ref().map_err(|e| e.clone()));
//!     }
//!     let setpoint = ctrl.step(t);               // at the streaming rate (1 kHz)
//!     send_to_robot(&setpoint);
//!     t = t + Seconds(0.001);
//! #   let _ = &stop;
//! }
//! # }
//! ```
//!
//! - [`Controller::observe`]`(Sample)` — [`Sample::Audio`] (a [`crate::edge_link::TimedFrame`]:
//!   host time from the edge clock mapping, capped at its arrival), [`Sample::Cloud`]
//!   ([`TimedCloud`]: N points, base frame), [`Sample::Robot`] ([`TimedState`]: measured pose,
//!   closure, the NUC's flags). Feeds the histories and the per-sensor watchdogs (audio by
//!   arrival, so an edge clock running ahead cannot keep it fed); a frame of a new DSP epoch
//!   restarts the audio history ([`Event::AudioRestarted`]).
//! - [`Controller::plan`]`(now) -> Option<InferenceRequest>` — at each 10 Hz tick, when no
//!   inference is in flight, the robot is not held and every sensor has delivered: the
//!   observation for `t_obs` (the tick, or the newest time audio and robot state have both
//!   reached). Ticks that pass while an inference runs are counted as skipped, never queued.
//! - [`Controller::deliver`]`(now, id, chunk)` — the answer. Executed action k is meant for
//!   `t_obs + k · 100 ms` (Diffusion Policy's real-robot latency compensation): actions
//!   already in the past at `now` are dropped, the rest keep their times; a chunk later than
//!   `inference_budget` is logged and counted as late, never stretched. Non-finite or
//!   out-of-range output is refused and the previous plan goes on.
//! - [`Controller::step`]`(now) -> Setpoint` — the jerk-limited setpoint for `now` after every
//!   safety check ([`crate::safety::Supervisor`]: workspace box, limits, watchdogs, the NUC's
//!   faults, the stop request). While anything says hold, the robot brakes to rest and stays.
//! - [`Controller::hold_reason`], [`Controller::stats`], [`Controller::drain_events`] — what
//!   the run reports and logs.
//!
//! # Modules
//!
//! - [`config`]: the TOML file (`host/examples/robot.toml` documents every key).
//! - [`observation`]: sensor histories and the observation layout (alignment rules there).
//! - [`controller`]: the core above.
//! - [`inference`]: the policy on its own thread; [`inference::ActionSource`] for test doubles.
//! - [`sources`]: sensor threads (edge serial, microphone, replay, simulator, RealSense) and
//!   the point-cloud preprocessing.
//! - [`cloud_stream`]: the TCP stream of point clouds from the bench's simulator.
//! - [`realsense`]: the live camera behind the `realsense` feature.
//! - [`runner`]: the real-time loop of `avp run`.
//! - [`record`]: demonstrations (and the run's own store) in the dataset layout.
//! - [`log`]: the run log (JSON lines), and [`plot`] to draw it.

pub mod cloud_stream;
pub mod config;
pub mod controller;
pub mod inference;
pub mod log;
pub mod observation;
pub mod plot;
pub mod realsense;
pub mod record;
pub mod runner;
pub mod sources;

pub use config::{ConfigError, RunConfig};
pub use controller::{
    ChunkOutcome, Controller, ControllerConfig, ControllerError, ControllerStats, Event,
    InferenceRequest, Rejection,
};
pub use observation::{History, NotReady, ObservationLayout, Sample, TimedCloud, TimedState};
pub use runner::{controller_config, start, RunError, RunHandle, RunOptions, RunReport, RunStatus};

#[doc(no_inline)]
pub use crate::motion::Seconds;
