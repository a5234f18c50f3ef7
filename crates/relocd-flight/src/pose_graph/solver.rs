//! [`GraphSolver`]: the pose graph on its own thread. Inputs arrive in batches over a channel;
//! after each batch that changed the graph the newest per-world corrections are published on a
//! `tokio::sync::watch` channel, which the output stage reads without waiting on a solve.

use std::sync::Arc;
use std::sync::mpsc;
use std::thread::JoinHandle;

use tokio::sync::watch;

use super::worlds::NewWorldCause;
use super::{
    Corrections, Event, FleetAnchors, Keyframe, LoopMeasurement, PoseGraph, PoseGraphError,
};
use relocd_core::params::PoseGraphParams;

/// Inputs of the solver thread, applied in the order sent.
#[derive(Clone, Debug)]
pub enum GraphInput {
    /// From [`crate::daemon::kidnap::KidnapDetector`]: start a new world.
    NewWorld {
        t_ns: i64,
        cause: NewWorldCause,
    },
    Keyframe(Keyframe),
    Loop(LoopMeasurement),
    /// The map loaded at start-up: `worlds` worlds, `keyframes` in world 0 (see
    /// [`PoseGraph::load_prior`]), and with a fleet its peers' frames; only as the first input.
    PriorMap {
        worlds: u32,
        keyframes: Vec<Keyframe>,
        fleet: Option<FleetAnchors>,
    },
    /// A fleet peer's keyframe, in the frame world `world` holds (see
    /// [`PoseGraph::add_peer_keyframe`]).
    PeerKeyframe {
        world: super::worlds::WorldId,
        frame: relocd_core::fleet::WorldIdentity,
        keyframe: Keyframe,
    },
}

/// The pose graph in its own thread: inputs go in over a channel, and after each batch that
/// changed the graph the newest corrections are published on a watch channel.
pub struct GraphSolver {
    input: Option<mpsc::Sender<Vec<GraphInput>>>,
    corrections: watch::Receiver<Arc<Corrections>>,
    events: mpsc::Receiver<Event>,
    thread: Option<JoinHandle<PoseGraph>>,
}

impl GraphSolver {
    pub fn spawn(params: PoseGraphParams) -> Result<Self, PoseGraphError> {
        let (input, rx) = mpsc::channel::<Vec<GraphInput>>();
        let (events_tx, events) = mpsc::channel();
        let (publish, corrections) = watch::channel(Arc::new(Corrections::default()));
        let thread = std::thread::Builder::new()
            .name("pose-graph".to_string())
            .spawn(move || solver_loop(PoseGraph::new(params), rx, publish, events_tx))
            .map_err(PoseGraphError::SolverSpawn)?;
        Ok(Self {
            input: Some(input),
            corrections,
            events,
            thread: Some(thread),
        })
    }

    /// Queues an input; fails only when the solver thread has ended.
    pub fn send(&self, input: GraphInput) -> Result<(), PoseGraphError> {
        self.send_batch(vec![input])
    }

    /// Queues inputs that are applied together before the next solve (so the solves, and
    /// hence the corrections, do not depend on how the solver thread was scheduled).
    pub fn send_batch(&self, inputs: Vec<GraphInput>) -> Result<(), PoseGraphError> {
        self.input
            .as_ref()
            .and_then(|tx| tx.send(inputs).ok())
            .ok_or(PoseGraphError::SolverGone("has ended"))
    }

    /// A receiver of the newest corrections; `borrow()` never waits on a solve.
    pub fn corrections(&self) -> watch::Receiver<Arc<Corrections>> {
        self.corrections.clone()
    }

    /// Events produced since the last call.
    pub fn drain_events(&self) -> Vec<Event> {
        self.events.try_iter().collect()
    }

    /// Applies every queued input, stops the thread and hands back the graph (for the final
    /// trajectory) with the events not drained yet.
    pub fn finish(mut self) -> Result<(PoseGraph, Vec<Event>), PoseGraphError> {
        self.input.take();
        let thread = self.thread.take();
        let graph = thread
            .ok_or(PoseGraphError::SolverGone("was already joined"))?
            .join()
            .map_err(|_| PoseGraphError::SolverGone("panicked"))?;
        Ok((graph, self.drain_events()))
    }
}

impl Drop for GraphSolver {
    fn drop(&mut self) {
        self.input.take();
        if let Some(t) = self.thread.take()
            && t.join().is_err()
        {
            tracing::error!("pose graph thread panicked");
        }
    }
}

fn solver_loop(
    mut graph: PoseGraph,
    rx: mpsc::Receiver<Vec<GraphInput>>,
    publish: watch::Sender<Arc<Corrections>>,
    events: mpsc::Sender<Event>,
) -> PoseGraph {
    let emit = |list: Vec<Event>| {
        for e in list {
            let _ = events.send(e);
        }
    };
    let mut inputs: u64 = 0;
    let mut last = Arc::new(graph.corrections());
    while let Ok(first) = rx.recv() {
        for input in std::iter::once(first).chain(rx.try_iter()).flatten() {
            inputs += 1;
            let outcome = match input {
                GraphInput::NewWorld { t_ns, cause } => Ok(graph.start_world(t_ns, cause)),
                GraphInput::Keyframe(kf) => graph.add_keyframe(kf),
                GraphInput::Loop(l) => graph.add_loop(&l),
                GraphInput::PriorMap {
                    worlds,
                    keyframes,
                    fleet,
                } => graph.load_prior(worlds, keyframes, fleet),
                GraphInput::PeerKeyframe {
                    world,
                    frame,
                    keyframe,
                } => graph.add_peer_keyframe(world, frame, keyframe),
            };
            match outcome {
                Ok(list) => emit(list),
                Err(e) => {
                    tracing::warn!(error = %e, "pose graph input rejected");
                    emit(vec![Event::InputRejected {
                        reason: e.to_string(),
                    }]);
                }
            }
        }
        if !graph.dirty() {
            last = Arc::new(Corrections {
                inputs,
                ..(*last).clone()
            });
            publish.send_replace(last.clone());
            continue;
        }
        match graph.solve() {
            Ok(report) => {
                tracing::debug!(
                    nodes = report.nodes,
                    iterations = report.iterations,
                    error = report.error_after,
                    "pose graph solved"
                );
                emit(report.events);
            }
            Err(e) => {
                tracing::error!(error = %e, "pose graph update failed; keeping the last corrections")
            }
        }
        last = Arc::new(Corrections {
            inputs,
            ..graph.corrections()
        });
        publish.send_replace(last.clone());
    }
    graph
}
