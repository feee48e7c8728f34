//! The executor: walks the stage graph, asking the VLA and commanding the robot.
//!
//! Per inference: observe → infer with the stage's prompt → the completion [`Gate`] decides:
//! *complete* (stop, home, follow the graph's edge), *hold* (a low `p` not yet confirmed by
//! debounce: the chunk is not executed, or with `hold: work` it is, as on *continue*), or
//! *continue* (execute the chunk's first N actions).
//! That is `inference: synchronous`; with `inference: pipelined` the stage runs in
//! `pipeline.rs` instead, the next inference in flight while the chunk executes. A stage past
//! its timeout, or whose VLA or robot reports an error, ends with that outcome and the graph's
//! guards decide what follows (retry, skip, or no edge: abort). An operator's request
//! (`operator.rs`) is read wherever a stage loop waits, like a stop request, and answered
//! there: a pause holds the attempt where it is, the other actions end it or the wait for a
//! confirmation.
//!
//! Invariants: the executor is generic over [`Vla`], [`Robot`] and [`Clock`] and does no I/O of
//! its own; every step is a trace event; a chunk that came with a fault is never executed, nor
//! one that came with a low `p` unless the stage says `hold: work` (a hold's, never a completing
//! one's); on every way out (success, abort, interrupt, trace failure) the robot has
//! been sent `stop` and, when it is safe, `home`, and `run_finished` is the last event.
//!
//! Layout: `api.rs` holds the public types and traits (re-exported here); `walk.rs` the
//! walk and `leave`; `stage.rs` the synchronous stage loop and the steps all stage loops share;
//! `pipeline.rs` the pipelined one; `reply.rs` reply checking; `control.rs` stop requests and
//! the operator's requests as the stage loops answer them; `operator.rs` the operator protocol;
//! `gate.rs` and `safety.rs` what a stage loop applies to each reply and chunk; `region.rs`,
//! `join.rs`, `merger.rs` and `router.rs` the parallel regions.

mod api;
mod control;
pub mod gate;
pub mod join;
mod merger;
pub mod operator;
mod pipeline;
mod region;
mod replay;
mod reply;
mod router;
pub mod safety;
mod stage;
mod walk;

use std::collections::{BTreeMap, HashMap};
use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use bytes::Bytes;
use petgraph::graph::{EdgeIndex, NodeIndex};
use tokio::sync::watch;

pub use api::*;
pub use gate::Gate;
pub use operator::{Ack, Action, OperatorHandle, Request, Requests};
pub use replay::Replay;
pub use reply::check_reply;

use control::*;
use operator::{Operated, Phase};
use reply::*;
use stage::*;
use walk::*;

use crate::compile::{Finish, GuardContext, Node, Outcome, Stage, TaskGraph};
use crate::signal::head::Head;
use crate::signal::{DetectorError, Scored, Signal, Signals};
use crate::spec::{Inference, StepFrom};
use crate::trace::{self, Event, GateDecision, RunOutcome, TraceError, Tracer, ms};

/// Runs a task: the walk over its graph, with this model, robot and clock.
pub struct Executor<'g, V, R, C> {
    graph: &'g TaskGraph,
    vla: V,
    /// Everything but the VLA, so that an inference can be in flight while the robot moves.
    io: Io<'g, R, C>,
    inferences: u64,
    /// What gates each stage when not the reply's `p`, by stage id.
    signals: Signals,
}

impl<'g, V: Vla, R: Robot, C: Clock> Executor<'g, V, R, C> {
    pub fn new(graph: &'g TaskGraph, vla: V, robot: R, clock: C, tracer: Tracer) -> Self {
        Executor {
            graph,
            vla,
            io: Io {
                graph,
                ctl: Ctl::new(graph, &tracer, &clock, None),
                robot,
                clock,
                tracer,
                branch: None,
                replay: None,
                commanded: None,
            },
            inferences: 0,
            signals: Signals::new(),
        }
    }

    /// Takes `p` from these signals (by stage id): a completion head when a reply carries
    /// features, a detector from every observation.
    pub fn with_signals(mut self, signals: Signals) -> Self {
        self.signals = signals;
        self
    }

    /// Computes `p` with these completion heads (by stage id) when a reply carries features.
    pub fn with_heads(mut self, heads: HashMap<String, Arc<Head>>) -> Self {
        self.signals = heads
            .into_iter()
            .map(|(k, h)| (k, Signal::Head(h)))
            .collect();
        self
    }

    /// Lets a [`StopRequest`] sent on this channel end the run.
    pub fn with_stop(mut self, stop: watch::Receiver<Option<StopRequest>>) -> Self {
        self.io.ctl.stop = Some(stop);
        self
    }

    /// Lets the operator's requests sent on this channel act on the run.
    pub fn with_operator(mut self, requests: Requests) -> Self {
        self.io.ctl.op = Some(requests);
        self
    }

    pub fn into_parts(self) -> (V, R) {
        (self.vla, self.io.robot)
    }

    /// Runs the task to its end. `Err` only when the trace itself failed; the robot has then
    /// been stopped and sent home.
    pub async fn run(&mut self, info: RunInfo) -> Result<RunResult, ExecError> {
        let result = self.run_inner(info).await;
        if result.is_err() {
            // The trace is gone: make the robot safe without recording it.
            let _ = self.io.robot.stop().await;
            let _ = self.io.robot.home(&self.graph.robot.home).await;
        }
        result
    }
}

fn run_started(g: &TaskGraph, info: RunInfo) -> Event {
    Event::RunStarted {
        format: trace::FORMAT,
        seqrun: env!("CARGO_PKG_VERSION").into(),
        task: g.task.clone(),
        file: info.file,
        file_hash: info.file_hash,
        stages: g.stage_list().map(|s| s.id.clone()).collect(),
        vla: info.vla,
        robot: info.robot,
        seed: info.seed,
        sim: info.sim,
        resumed_from: info.resume,
        vla_metadata: info.vla_metadata,
        completion: info.completion,
        clock: info.clock,
    }
}

/// Records a run that could not start (a peer could not be reached): `run_started` and
/// `run_finished` with outcome `aborted`, so even that trace is complete.
pub fn record_unstarted(
    g: &TaskGraph,
    tracer: &Tracer,
    info: RunInfo,
    reason: &str,
) -> Result<(), TraceError> {
    tracer.emit(run_started(g, info))?;
    tracer.emit(Event::RunFinished {
        t_ms: 0.0,
        outcome: RunOutcome::Aborted,
        reason: Some(reason.to_owned()),
        completed: 0,
        of: g.main_stages(),
        inferences: 0,
    })
}
