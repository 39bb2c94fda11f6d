//! Inference in its own thread: the control loop hands over a request and polls for the
//! answer, so a slow chunk never delays a setpoint.

use std::sync::mpsc::{self, Receiver, RecvTimeoutError, SyncSender, TryRecvError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use avp_models::policy::{ActionChunk, Observation, ObservationShape, Policy};

use super::controller::InferenceRequest;

/// Anything that turns an observation into an action chunk: the real [`Policy`], or a test
/// double (a slow or faulty policy).
pub trait ActionSource {
    /// The observation it reads.
    fn shape(&self) -> ObservationShape;
    /// Actions of a chunk meant to be executed (N_a).
    fn executed_actions(&self) -> usize;
    /// A chunk for `obs` with noise `seed`.
    fn act(&mut self, obs: &Observation, seed: u64) -> Result<ActionChunk, String>;
}

impl ActionSource for Policy {
    fn shape(&self) -> ObservationShape {
        self.observation_shape()
    }

    fn executed_actions(&self) -> usize {
        self.config().n_action_exec
    }

    fn act(&mut self, obs: &Observation, seed: u64) -> Result<ActionChunk, String> {
        Policy::act(self, obs, seed).map_err(|e| e.to_string())
    }
}

/// A policy's answer.
#[derive(Debug)]
pub struct InferenceResult {
    /// The request it answers.
    pub id: u64,
    /// The chunk, or why there is none.
    pub chunk: Result<ActionChunk, String>,
    /// Time spent in the policy.
    pub compute: Duration,
}

/// Why the worker could not start.
#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    /// Making the action source failed (e.g. the checkpoint did not load).
    #[error("{0}")]
    Load(String),
    /// The thread could not be spawned or died while loading.
    #[error("inference thread: {0}")]
    Thread(String),
}

/// The inference thread.
pub struct InferenceWorker {
    requests: Option<SyncSender<InferenceRequest>>,
    results: Receiver<InferenceResult>,
    shape: ObservationShape,
    executed_actions: usize,
    thread: Option<JoinHandle<()>>,
}

/// Builds the action source on the inference thread.
pub type Factory = Box<dyn FnOnce() -> Result<Box<dyn ActionSource>, String> + Send>;

impl InferenceWorker {
    /// Starts the thread, which builds its action source with `make` (libtorch state stays on
    /// that thread) and then serves requests one at a time. Waits up to `load_timeout` for
    /// the source to be ready.
    pub fn spawn(make: Factory, load_timeout: Duration) -> Result<Self, WorkerError> {
        let (req_tx, req_rx) = mpsc::sync_channel::<InferenceRequest>(1);
        let (res_tx, res_rx) = mpsc::channel::<InferenceResult>();
        let (ready_tx, ready_rx) = mpsc::channel::<Result<(ObservationShape, usize), String>>();
        let thread = std::thread::Builder::new()
            .name("inference".into())
            .spawn(move || {
                let mut source = match make() {
                    Ok(s) => s,
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                let _ = ready_tx.send(Ok((source.shape(), source.executed_actions())));
                for request in req_rx {
                    let start = Instant::now();
                    let chunk = source.act(&request.observation, request.seed);
                    let result = InferenceResult {
                        id: request.id,
                        chunk,
                        compute: start.elapsed(),
                    };
                    if res_tx.send(result).is_err() {
                        return;
                    }
                }
            })
            .map_err(|e| WorkerError::Thread(e.to_string()))?;
        let (shape, executed_actions) = match ready_rx.recv_timeout(load_timeout) {
            Ok(Ok(ready)) => ready,
            Ok(Err(e)) => return Err(WorkerError::Load(e)),
            Err(RecvTimeoutError::Timeout) => {
                return Err(WorkerError::Thread(format!(
                    "the policy did not load within {load_timeout:?}"
                )))
            }
            Err(RecvTimeoutError::Disconnected) => {
                return Err(WorkerError::Thread("died while loading".into()))
            }
        };
        Ok(Self {
            requests: Some(req_tx),
            results: res_rx,
            shape,
            executed_actions,
            thread: Some(thread),
        })
    }

    /// The observation the policy reads.
    pub fn shape(&self) -> ObservationShape {
        self.shape
    }

    /// The policy's N_a.
    pub fn executed_actions(&self) -> usize {
        self.executed_actions
    }

    /// Hands over a request (the controller issues one at a time, so this never blocks).
    pub fn submit(&self, request: InferenceRequest) -> Result<(), WorkerError> {
        self.requests
            .as_ref()
            .ok_or_else(|| WorkerError::Thread("stopped".into()))?
            .send(request)
            .map_err(|_| WorkerError::Thread("the inference thread died".into()))
    }

    /// The answer, if one has arrived; an error once the thread is gone.
    pub fn poll(&self) -> Result<Option<InferenceResult>, WorkerError> {
        match self.results.try_recv() {
            Ok(r) => Ok(Some(r)),
            Err(TryRecvError::Empty) => Ok(None),
            Err(TryRecvError::Disconnected) => {
                Err(WorkerError::Thread("the inference thread died".into()))
            }
        }
    }
}

impl Drop for InferenceWorker {
    fn drop(&mut self) {
        // Closing the request channel ends the thread after its current chunk.
        self.requests = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
