//! The executor: walks the stage graph, asking the VLA and commanding the robot.
//!
//! Per inference: observe → infer with the stage's prompt → the completion [`Gate`] decides:
//! *complete* (stop, home, follow the graph's edge), *hold* (a low `p` not yet confirmed by
//! debounce: the chunk is not executed), or *continue* (execute the chunk's first N actions).
//! That is `inference: synchronous`; with `inference: pipelined` the stage runs in
//! `pipeline.rs` instead, the next inference in flight while the chunk executes. A stage past
//! its timeout, or whose VLA or robot reports an error, ends with that outcome and the graph's
//! guards decide what follows (retry, skip, or no edge: abort). An operator's request
//! (`operator.rs`) is read wherever a stage loop waits, like a stop request, and answered
//! there: a pause holds the attempt where it is, the other actions end it or the wait for a
//! confirmation.
//!
//! Invariants: the executor is generic over [`Vla`], [`Robot`] and [`Clock`] and does no I/O of
//! its own; every step is a trace event; a chunk that came with a low `p` or with a fault is
//! never executed; on every way out (success, abort, interrupt, trace failure) the robot has
//! been sent `stop` and, when it is safe, `home`, and `run_finished` is the last event.

pub mod gate;
pub mod operator;
mod pipeline;
mod region;
pub mod safety;

use std::collections::{BTreeMap, HashMap};
use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use bytes::Bytes;
use petgraph::graph::{EdgeIndex, NodeIndex};
use tokio::sync::watch;

pub use gate::Gate;
pub use operator::{Ack, Action, OperatorHandle, Request, Requests};
use operator::{Operated, Phase};

use crate::compile::{GuardContext, Node, Outcome, Stage, TaskGraph};
use crate::head::Head;
use crate::signal::{DetectorError, Scored, Signal, Signals};
use crate::spec::Inference;
use crate::trace::{self, Event, GateDecision, RunOutcome, TraceError, Tracer, ms};

/// One camera image as the robot sent it.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub name: String,
    /// Such as `[3, 224, 224]` (CHW) or `[480, 640, 3]` (HWC).
    pub shape: Vec<usize>,
    pub data: Bytes,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    pub state: Vec<f32>,
    pub images: Vec<Image>,
}

/// An action chunk: `horizon` rows of `dof` values, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Actions {
    pub horizon: usize,
    pub dof: usize,
    pub data: Vec<f32>,
}

impl Actions {
    /// The first `n` rows.
    pub fn first(&self, n: usize) -> &[f32] {
        &self.data[..n.min(self.horizon) * self.dof]
    }
}

/// What the VLA answered.
#[derive(Debug, Clone, PartialEq)]
pub struct Reply {
    pub actions: Actions,
    /// Probability that the subtask is still in progress, when the VLA computed it.
    pub p: Option<f64>,
    /// The VLA's embedding, for a completion head run in the engine.
    pub features: Option<Vec<f32>>,
    /// Named outputs beside `p` (`outputs: {bowl_full: 0.9}`): what `next` rules and
    /// any-order groups read.
    pub outputs: BTreeMap<String, f64>,
    /// Any other fields of the reply, kept for the trace.
    pub extra: serde_json::Map<String, serde_json::Value>,
}

/// A fault reported by the VLA adapter or found in its reply.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{kind}: {message}")]
pub struct VlaError {
    /// Short machine-readable kind: `no_reply`, `timeout`, `malformed`, `disconnected`.
    pub kind: String,
    /// The reply field at fault, when there is one.
    pub field: Option<String>,
    pub message: String,
}

impl VlaError {
    pub fn new(kind: &str, message: impl Into<String>) -> Self {
        VlaError {
            kind: kind.into(),
            field: None,
            message: message.into(),
        }
    }

    pub fn malformed(field: &str, message: impl Into<String>) -> Self {
        VlaError {
            kind: "malformed".into(),
            field: Some(field.into()),
            message: message.into(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{kind}: {message}")]
pub struct RobotError {
    pub kind: String,
    pub message: String,
}

impl RobotError {
    pub fn new(kind: &str, message: impl Into<String>) -> Self {
        RobotError {
            kind: kind.into(),
            message: message.into(),
        }
    }
}

/// The model: one inference per call.
pub trait Vla: Send {
    fn infer(
        &mut self,
        obs: &Observation,
        prompt: &str,
    ) -> impl Future<Output = Result<Reply, VlaError>> + Send;

    /// Another handle to the same model, whose requests can be in flight beside this one's
    /// (the branches of a parallel region). `None`: the branches share this handle and ask
    /// one at a time.
    fn another(&self) -> Option<Self>
    where
        Self: Sized,
    {
        None
    }
}

/// One executed row as a recording saw it: the observation it was executed from, and, for each
/// stage recorded ([`Recording::stages`], in order), whether its subtask was still in progress
/// then, where the robot knows it (its own ground truth, such as a physics simulator's staged
/// reward).
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub obs: Observation,
    pub labels: Vec<Option<bool>>,
}

/// What a recording asks of a chunk: the rows to take frames before (indices into the chunk,
/// ascending), and the stage attempts the rows belong to (stage id, prompt), for a robot that
/// labels its frames: one, or in a parallel region every branch's that is running.
#[derive(Debug, Clone, Copy)]
pub struct Recording<'a> {
    pub stages: &'a [(String, String)],
    pub rows: &'a [usize],
}

/// The robot: observe, execute actions at its control rate, stop, go home.
pub trait Robot: Send {
    fn observe(&mut self) -> impl Future<Output = Result<Observation, RobotError>> + Send;
    /// Executes rows of `dof` values, returning when they were carried out.
    fn execute(
        &mut self,
        actions: &[f32],
        dof: usize,
    ) -> impl Future<Output = Result<(), RobotError>> + Send;
    /// Stops at once, holding the current position.
    fn stop(&mut self) -> impl Future<Output = Result<(), RobotError>> + Send;
    fn home(&mut self, pose: &[f32]) -> impl Future<Output = Result<(), RobotError>> + Send;

    /// Sends only the dimensions `dims` home: one arm, while the other may keep working.
    /// `pose` is the home pose for `dims` and the last commanded position elsewhere, so a robot
    /// that only homes whole poses does the right thing by [`Robot::home`].
    fn home_dims(
        &mut self,
        pose: &[f32],
        dims: &[usize],
    ) -> impl Future<Output = Result<(), RobotError>> + Send {
        let _ = dims;
        self.home(pose)
    }

    /// A second handle to the same robot, for a request beside one in progress (an arm going
    /// home while the other executes). `None`: one request at a time, so an arm going home
    /// holds the other one still meanwhile.
    fn split(&self) -> Option<Self>
    where
        Self: Sized,
    {
        None
    }

    /// Whether [`Robot::execute_recorded`] returns the frames with the rows' execution (a
    /// driver that renders its cameras as it steps), so that recording costs no round trip.
    fn records_frames(&self) -> bool {
        false
    }

    /// Executes the rows like [`Robot::execute`] and returns one [`Frame`] per row of
    /// `recording.rows`: the observation just before it. The default observes before each of
    /// them, one round trip each; a robot that [`Robot::records_frames`] returns them with its
    /// answer.
    fn execute_recorded(
        &mut self,
        actions: &[f32],
        dof: usize,
        recording: Recording<'_>,
    ) -> impl Future<Output = Result<Vec<Frame>, RobotError>> + Send {
        async move {
            let mut frames = Vec::new();
            for (i, row) in actions.chunks_exact(dof.max(1)).enumerate() {
                if recording.rows.contains(&i) {
                    frames.push(Frame {
                        obs: self.observe().await?,
                        labels: vec![None; recording.stages.len()],
                    });
                }
                self.execute(row, dof).await?;
            }
            Ok(frames)
        }
    }
}

/// Time since the run started: virtual on the simulator, the wall clock on a robot.
pub trait Clock: Clone + Send + Sync + 'static {
    fn now(&self) -> Duration;
    /// Waits `d` (on a virtual clock: advances it).
    fn sleep(&self, d: Duration) -> impl Future<Output = ()> + Send;

    /// Something happened that may lead to more work at this instant (a branch handed the
    /// merger a request): a virtual clock must not let a wait jump past it yet.
    fn touch(&self) {}

    /// Returns once nothing else is about to happen at this instant: on a virtual clock, after
    /// a poll that saw no touch and no move since the one before (every other future of the
    /// task ran and is waiting); on the wall clock at once. The merger waits for it before each
    /// control step, so that every branch whose next row is due has handed it over.
    fn settle(&self) -> impl Future<Output = ()> + Send {
        std::future::ready(())
    }
}

/// The wall clock.
#[derive(Debug, Clone)]
pub struct WallClock(tokio::time::Instant);

impl Default for WallClock {
    fn default() -> Self {
        WallClock(tokio::time::Instant::now())
    }
}

impl WallClock {
    /// The instant `now()` counts from.
    pub fn origin(&self) -> tokio::time::Instant {
        self.0
    }
}

impl Clock for WallClock {
    fn now(&self) -> Duration {
        self.0.elapsed()
    }

    async fn sleep(&self, d: Duration) {
        tokio::time::sleep(d).await;
    }
}

/// Why a run should stop early, sent by whoever owns the process (Ctrl-C, e-stop).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StopRequest {
    /// Stop, go home, finish as `interrupted` (the reason: `SIGINT`, `SIGTERM`).
    Interrupt(String),
    /// Emergency stop: stop at once, do not go home, finish as `aborted` with reason `estop`.
    /// The text says who sent it, if they said.
    Estop(String),
    /// One branch of a parallel region is stopped (its `join` was met, a sibling failed): its
    /// arm stops and goes home, and the branch ends `halted` with this reason.
    Halt(String),
    /// An operator's action, accepted (and acknowledged) where the stage loop read it.
    Operator(Operated),
}

/// The stop channel and the operator's requests, which every wait of a stage loop races;
/// and what a refused or accepted request is recorded with.
struct Ctl<'g> {
    stop: Option<watch::Receiver<Option<StopRequest>>>,
    op: Option<Requests>,
    /// Where the lane is, as requests see it.
    phase: Phase,
    graph: &'g TaskGraph,
    tracer: Tracer,
    branch: Option<String>,
    now: Arc<dyn Fn() -> Duration + Send + Sync>,
    /// An action accepted while nothing could carry it out (an abort while going home): the
    /// next race returns it.
    pending: Option<Operated>,
}

impl<'g> Ctl<'g> {
    fn new<C: Clock>(
        graph: &'g TaskGraph,
        tracer: &Tracer,
        clock: &C,
        branch: Option<String>,
    ) -> Self {
        let clock = clock.clone();
        Ctl {
            stop: None,
            op: None,
            phase: Phase::Idle,
            graph,
            tracer: tracer.clone(),
            branch,
            now: Arc::new(move || clock.now()),
            pending: None,
        }
    }

    fn stop_requested(&self) -> Option<StopRequest> {
        self.stop.as_ref().and_then(|rx| rx.borrow().clone())
    }

    /// Answers a request: accepted (`Some`, to be carried out) or refused, and recorded either
    /// way. A trace that fails here fails at the executor's next event.
    fn take(&mut self, mut r: Request) -> Option<Operated> {
        let admitted = if r.branch.is_some() && self.branch.is_none() {
            Err("no parallel region is running: leave out the branch".to_owned())
        } else {
            self.phase.admit(&r, self.graph, self.branch.as_deref())
        };
        let stage = self.phase.stage().map(str::to_owned).or(r.stage.clone());
        let ok = admitted.is_ok();
        let result = admitted.map_err(|why| (Some(self.phase.state()), why));
        r.settle(
            &self.tracer,
            ms((self.now)()),
            self.branch.clone(),
            stage,
            result,
        );
        ok.then_some(Operated {
            action: r.action,
            origin: r.origin,
        })
    }

    /// Awaits `fut`, answering every request meanwhile as `phase` says (none is carried out:
    /// going home is not interrupted).
    async fn serve<F: Future>(&mut self, phase: Phase, fut: F) -> F::Output {
        let before = std::mem::replace(&mut self.phase, phase);
        tokio::pin!(fut);
        let out = loop {
            let woke = tokio::select! {
                biased;
                r = next_request(&mut self.op) => Err(r),
                out = &mut fut => Ok(out),
            };
            match woke {
                Ok(out) => break out,
                Err(Some(r)) => {
                    // Homing refuses everything but an abort, which waits until home.
                    if let Some(op) = self.take(r) {
                        self.pending = Some(op);
                    }
                }
                Err(None) => self.op = None,
            }
        };
        self.phase = before;
        out
    }
}

/// What woke a race.
enum Woke<T> {
    Stop(StopRequest),
    Op(Option<Request>),
    Done(T),
}

/// The next stop request; pending for ever when there is no channel or no sender left.
async fn next_stop(rx: &mut Option<watch::Receiver<Option<StopRequest>>>) -> StopRequest {
    let Some(rx) = rx else {
        return std::future::pending().await;
    };
    loop {
        if rx.changed().await.is_err() {
            return std::future::pending().await;
        }
        if let Some(req) = rx.borrow_and_update().clone() {
            return req;
        }
    }
}

/// The next operator request; `None` once every sender is gone.
async fn next_request(rx: &mut Option<Requests>) -> Option<Request> {
    match rx {
        None => std::future::pending().await,
        Some(rx) => rx.recv().await,
    }
}

/// Awaits `fut` unless a stop request or an accepted operator action comes first; in-flight
/// requests are dropped then. Operator requests that do not fit are answered and recorded
/// without disturbing `fut`.
async fn race<F: Future>(ctl: &mut Ctl<'_>, fut: F) -> Result<F::Output, StopRequest> {
    if ctl.stop.is_none() && ctl.op.is_none() {
        return Ok(fut.await);
    }
    if let Some(rx) = ctl.stop.as_mut() {
        if let Some(req) = rx.borrow_and_update().clone() {
            return Err(req);
        }
    }
    if let Some(op) = ctl.pending.take() {
        return Err(StopRequest::Operator(op));
    }
    tokio::pin!(fut);
    loop {
        let woke = tokio::select! {
            biased;
            r = next_stop(&mut ctl.stop) => Woke::Stop(r),
            r = next_request(&mut ctl.op) => Woke::Op(r),
            out = &mut fut => Woke::Done(out),
        };
        match woke {
            Woke::Stop(req) => return Err(req),
            Woke::Op(Some(r)) => {
                if let Some(op) = ctl.take(r) {
                    return Err(StopRequest::Operator(op));
                }
            }
            Woke::Op(None) => ctl.op = None,
            Woke::Done(out) => return Ok(out),
        }
    }
}

/// What the trace's `run_started` says about the run besides the task.
#[derive(Debug, Clone, Default)]
pub struct RunInfo {
    pub file: String,
    pub file_hash: String,
    pub vla: String,
    pub robot: String,
    pub seed: Option<u64>,
    pub sim: Option<serde_json::Value>,
    /// Continue an earlier run: start at this stage instead of the first.
    pub resume: Option<trace::Resumed>,
    /// What the VLA server said of itself (openpi's metadata frame).
    pub vla_metadata: Option<serde_json::Value>,
    /// `--completion` of the run, when the stages complete on a budget rather than on `p`.
    pub completion: Option<String>,
}

#[derive(Debug, thiserror::Error)]
pub enum ExecError {
    /// The trace could not be written: the run was stopped, since it would go unrecorded.
    #[error(transparent)]
    Trace(#[from] TraceError),
    /// A resumed run named a stage the task does not have.
    #[error("no stage `{0}` to resume at")]
    UnknownStage(String),
}

/// The result of a run that produced a complete trace.
#[derive(Debug, Clone, PartialEq)]
pub struct RunResult {
    pub outcome: RunOutcome,
    pub reason: Option<String>,
    pub completed: usize,
    pub inferences: u64,
}

pub struct Executor<'g, V, R, C> {
    graph: &'g TaskGraph,
    vla: V,
    /// Everything but the VLA, so that an inference can be in flight while the robot moves.
    io: Io<'g, R, C>,
    inferences: u64,
    /// What gates each stage when not the reply's `p`, by stage id.
    signals: Signals,
}

/// The robot, the clock, the trace and the stop channel.
struct Io<'g, R, C> {
    graph: &'g TaskGraph,
    robot: R,
    clock: C,
    tracer: Tracer,
    /// The stop channel and the operator's requests.
    ctl: Ctl<'g>,
    /// The branch of a parallel region this stage loop runs, which tags its events.
    branch: Option<String>,
}

/// How one stage attempt ended.
enum StageEnd {
    Done {
        outcome: Outcome,
        tally: Tally,
        elapsed: Duration,
    },
    Stopped(StopRequest),
    /// The operator ended the attempt (skip, redo, goto, done, abort); the robot is stopped.
    Operated {
        op: Operated,
        tally: Tally,
        elapsed: Duration,
    },
}

/// How a stage's end was decided, for the transition that follows.
#[derive(Clone, Copy, PartialEq, Eq)]
enum By {
    /// The stage's own gate, timeout or fault.
    Stage,
    /// The operator's `done` (or a confirmation's `done`): completed, reason `operator`.
    Done,
    /// The operator's `skip`: on as after a completion, the stage left undone.
    Skip,
}

/// What the walk does after a confirmation.
enum Confirmed {
    /// On as decided (or as after a skip).
    Go(By),
    /// To this stage, as this attempt.
    Jump(NodeIndex, u32),
    End(Reached),
}

/// What the operator's answer to a confirmation leads to.
enum Answer {
    /// Confirmed (or no operator, `proceed`): on as decided.
    Go,
    /// An action other than confirm: carried out as from the stage.
    Op(Operated),
    /// A stop request while waiting.
    Stopped(StopRequest),
    /// No operator: the run ends.
    Over(RunOutcome, String),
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

    async fn run_inner(&mut self, info: RunInfo) -> Result<RunResult, ExecError> {
        let g = self.graph;
        let start = info.resume.clone();
        self.io.emit(run_started(g, info))?;
        let flow = std::sync::Mutex::new(Flow::default());
        let mut node = match &start {
            // A task that starts with a junction (an any-order group) decides its first stage
            // from the start, before any reply.
            None => {
                let origin = g.origin();
                let tally = Tally::default();
                let at = Ended {
                    stage: &origin,
                    outcome: Outcome::Completed,
                    attempt: 1,
                    tally: &tally,
                    elapsed: Duration::ZERO,
                };
                match lock(&flow).follow(g, &self.io, g.start, &at)? {
                    Some(walk) => walk.to,
                    None => g.entry(),
                }
            }
            Some(r) => {
                let n = g
                    .node_by_id(&r.stage)
                    .ok_or_else(|| ExecError::UnknownStage(r.stage.clone()))?;
                // A region is resumed as a whole, from its fork.
                g.region_of(n).map_or(n, |r| g.regions[r].fork)
            }
        };
        let mut attempt = 1;
        let mut w = Walker::default();
        let (outcome, reason) = loop {
            let r = match self.walk(node, attempt, &mut w, &flow).await? {
                Reached::Over(o, why) => break (o, why),
                // Only a branch is halted.
                Reached::Halted(why) => break (RunOutcome::Interrupted, Some(why)),
                Reached::Fork(r) => r,
            };
            let region = &g.regions[r];
            let (outcome, elapsed) = match self.run_region(r, &flow, &mut w).await? {
                region::RegionEnd::Stopped(StopRequest::Estop(_)) => {
                    break (RunOutcome::Aborted, Some("estop".into()));
                }
                region::RegionEnd::Stopped(
                    StopRequest::Interrupt(why) | StopRequest::Halt(why),
                ) => {
                    break (RunOutcome::Interrupted, Some(why));
                }
                region::RegionEnd::Stopped(StopRequest::Operator(op)) => {
                    break (
                        RunOutcome::Aborted,
                        Some(format!("operator abort ({})", op.origin)),
                    );
                }
                region::RegionEnd::Done { outcome, elapsed } => (outcome, elapsed),
            };
            let stage = g.region_stage(r);
            let tally = Tally::default();
            let ended = Ended {
                stage: &stage,
                outcome,
                attempt: 1,
                tally: &tally,
                elapsed,
            };
            let Some(walk) = lock(&flow).follow(g, &self.io, region.join, &ended)? else {
                break (
                    RunOutcome::Aborted,
                    Some(format!("{} in {}", outcome.as_str(), region.id)),
                );
            };
            if matches!(g.graph[walk.to], Node::Abort) {
                w.abort_rule = walk.rule.clone();
            }
            self.io.emit(Event::Transition {
                t_ms: self.io.t(),
                from: region.id.clone(),
                to: g.name(walk.to),
                branch: None,
                reason: walk.reason,
                inferences: 0,
                duration_ms: ms(elapsed),
                rule: walk.rule,
            })?;
            attempt = if walk.again {
                w.attempts.get(&walk.to).copied().unwrap_or(0) + 1
            } else {
                1
            };
            node = walk.to;
        };
        let completed = w.completed.len();
        self.io.emit(Event::RunFinished {
            t_ms: self.io.t(),
            outcome,
            reason: reason.clone(),
            completed,
            of: g.main_stages(),
            inferences: self.inferences,
        })?;
        Ok(RunResult {
            outcome,
            reason,
            completed,
            inferences: self.inferences,
        })
    }

    /// Runs stages from `node` until the walk reaches an end: the task's end or abort, a
    /// parallel region's fork (the caller runs the region), or, in a branch, its join.
    async fn walk(
        &mut self,
        mut node: NodeIndex,
        mut attempt: u32,
        w: &mut Walker,
        flow: &std::sync::Mutex<Flow>,
    ) -> Result<Reached, TraceError> {
        let g = self.graph;
        loop {
            let stage = match &g.graph[node] {
                Node::Stage(s) => s,
                Node::End | Node::Join(_) if w.skipped.is_empty() => {
                    return Ok(Reached::Over(RunOutcome::Success, None));
                }
                Node::End | Node::Join(_) => {
                    let names: Vec<String> = w
                        .skipped
                        .iter()
                        .map(|(id, how)| format!("{id} ({how})"))
                        .collect();
                    return Ok(Reached::Over(
                        RunOutcome::Failed,
                        Some(format!("stages skipped: {}", names.join(", "))),
                    ));
                }
                Node::Abort => {
                    let rule = w.abort_rule.take().unwrap_or_default();
                    return Ok(Reached::Over(
                        RunOutcome::Aborted,
                        Some(format!("abort by {rule}")),
                    ));
                }
                Node::Fork(r) => return Ok(Reached::Fork(*r)),
                Node::Start | Node::Junction(_) => {
                    unreachable!("the walk below passes junctions and never returns to the start")
                }
            };
            w.attempts.insert(node, attempt);
            self.io.emit(Event::StageStarted {
                t_ms: self.io.t(),
                stage: stage.id.clone(),
                branch: None,
                index: stage.index + 1,
                of: g.stages.len(),
                prompt: stage.prompt.clone(),
                arm: stage.arm.clone(),
                threshold: stage.threshold,
                attempt,
            })?;
            self.io.ctl.phase = Phase::Running(stage.id.clone());
            let end = self.run_stage(stage).await?;
            self.io.ctl.phase = Phase::Idle;
            let (outcome, tally, elapsed, mut by) = match end {
                StageEnd::Stopped(StopRequest::Operator(op)) => {
                    // An abort that reached a branch through its stop channel.
                    let tally = Tally::default();
                    match self
                        .operated(node, stage, attempt, op, &tally, Duration::ZERO, w, true)
                        .await?
                    {
                        Ok((to, a)) => {
                            (node, attempt) = (to, a);
                            continue;
                        }
                        Err(reached) => return Ok(reached),
                    }
                }
                StageEnd::Stopped(req) => return self.stopped_walk(stage, req, true).await,
                StageEnd::Operated { op, tally, elapsed } => {
                    let by = match op.action {
                        Action::Done => By::Done,
                        Action::Skip => By::Skip,
                        _ => match self
                            .operated(node, stage, attempt, op, &tally, elapsed, w, true)
                            .await?
                        {
                            Ok((to, a)) => {
                                (node, attempt) = (to, a);
                                continue;
                            }
                            Err(reached) => return Ok(reached),
                        },
                    };
                    (Outcome::Completed, tally, elapsed, by)
                }
                StageEnd::Done {
                    outcome,
                    tally,
                    elapsed,
                } => (outcome, tally, elapsed, By::Stage),
            };
            if !self.io.go_home(stage).await? {
                return Ok(Reached::Over(
                    RunOutcome::Aborted,
                    Some(format!("robot could not go home after {}", stage.id)),
                ));
            }
            // A completion the operator must confirm (not one the operator declared).
            if let (Outcome::Completed, By::Stage, Some(c)) = (outcome, by, stage.confirm) {
                let at = (node, attempt, &tally, elapsed);
                match self.confirmed(stage, &c, None, at, w).await? {
                    Confirmed::Go(b) => by = b,
                    Confirmed::Jump(to, a) => {
                        (node, attempt) = (to, a);
                        continue;
                    }
                    Confirmed::End(reached) => return Ok(reached),
                }
            }
            let ended = Ended {
                stage,
                outcome,
                attempt,
                tally: &tally,
                elapsed,
            };
            let Some(Walk {
                to,
                again,
                reason: first_reason,
                rule,
                confirm,
            }) = lock(flow).follow(g, &self.io, node, &ended)?
            else {
                return Ok(Reached::Over(
                    RunOutcome::Aborted,
                    Some(format!("{} in {}", outcome.as_str(), stage.id)),
                ));
            };
            // A rule whose choice the operator must confirm.
            if let (By::Stage, Some(c)) = (by, confirm) {
                let at = (node, attempt, &tally, elapsed);
                match self.confirmed(stage, &c, rule.as_deref(), at, w).await? {
                    Confirmed::Go(b) => by = b,
                    Confirmed::Jump(to, a) => {
                        (node, attempt) = (to, a);
                        continue;
                    }
                    Confirmed::End(reached) => return Ok(reached),
                }
            }
            if outcome == Outcome::Completed && by != By::Skip {
                if stage.recovers.is_none() {
                    w.completed.insert(node);
                }
                w.skipped.retain(|(id, _)| *id != stage.id);
            } else if to != node || by == By::Skip {
                // Left again after a loop back: the latest way it ended counts.
                let how = if by == By::Skip {
                    "skipped by the operator"
                } else {
                    outcome.as_str()
                };
                match w.skipped.iter_mut().find(|(id, _)| *id == stage.id) {
                    Some(entry) => entry.1 = how,
                    None => w.skipped.push((stage.id.clone(), how)),
                }
            }
            if matches!(g.graph[to], Node::Abort) {
                w.abort_rule = rule.clone();
            }
            self.io.emit(Event::Transition {
                t_ms: self.io.t(),
                from: stage.id.clone(),
                to: g.name(to),
                branch: None,
                reason: match by {
                    By::Stage => first_reason,
                    // Handed over: the operator declared the stage done.
                    By::Done => "operator".into(),
                    By::Skip => "skipped".into(),
                },
                inferences: tally.inferences,
                duration_ms: ms(elapsed),
                rule,
            })?;
            attempt = if again {
                w.attempts.get(&to).copied().unwrap_or(0) + 1
            } else {
                1
            };
            node = to;
        }
    }

    /// Waits for the operator's answer to a confirmation of `stage` (the robot home) and says
    /// what the walk does next. `at`: the stage's node, attempt, tally and time.
    async fn confirmed(
        &mut self,
        stage: &Stage,
        c: &crate::compile::Confirmation,
        rule: Option<&str>,
        at: (NodeIndex, u32, &Tally, Duration),
        w: &mut Walker,
    ) -> Result<Confirmed, TraceError> {
        let (node, attempt, tally, elapsed) = at;
        Ok(match self.io.confirm(stage, c, rule).await? {
            Answer::Go => Confirmed::Go(By::Stage),
            Answer::Op(op) if op.action == Action::Skip => Confirmed::Go(By::Skip),
            Answer::Op(op) => {
                match self
                    .operated(node, stage, attempt, op, tally, elapsed, w, false)
                    .await?
                {
                    Ok((to, a)) => Confirmed::Jump(to, a),
                    Err(reached) => Confirmed::End(reached),
                }
            }
            Answer::Stopped(req) => Confirmed::End(self.stopped_walk(stage, req, false).await?),
            Answer::Over(o, why) => Confirmed::End(Reached::Over(o, Some(why))),
        })
    }

    /// How a walk ends on a stop request; `home`: the robot has not gone home yet.
    async fn stopped_walk(
        &mut self,
        stage: &Stage,
        req: StopRequest,
        home: bool,
    ) -> Result<Reached, TraceError> {
        match req {
            StopRequest::Interrupt(why) => {
                if home {
                    self.io.go_home(stage).await?;
                }
                Ok(Reached::Over(RunOutcome::Interrupted, Some(why)))
            }
            // No home after an e-stop: whoever pressed it decides what moves next.
            StopRequest::Estop(_) => Ok(Reached::Over(RunOutcome::Aborted, Some("estop".into()))),
            StopRequest::Halt(why) => {
                if home {
                    self.io.go_home(stage).await?;
                }
                self.io.emit(Event::Halted {
                    t_ms: self.io.t(),
                    branch: self.io.branch.clone().unwrap_or_default(),
                    stage: stage.id.clone(),
                    reason: why.clone(),
                })?;
                Ok(Reached::Halted(why))
            }
            StopRequest::Operator(op) => {
                let w = &mut Walker::default();
                let node = self.graph.node_by_id(&stage.id).unwrap_or(self.graph.end);
                let tally = Tally::default();
                match self
                    .operated(node, stage, 1, op, &tally, Duration::ZERO, w, home)
                    .await?
                {
                    Ok(_) => unreachable!("only an abort reaches a stage as a stop request"),
                    Err(reached) => Ok(reached),
                }
            }
        }
    }

    /// Carries out the operator's redo, goto or abort of `stage` (the robot stopped, perhaps
    /// home): `Ok` with the stage to run next and its attempt, `Err` with how the walk ends.
    #[allow(clippy::too_many_arguments)]
    async fn operated(
        &mut self,
        node: NodeIndex,
        stage: &Stage,
        attempt: u32,
        op: Operated,
        tally: &Tally,
        elapsed: Duration,
        w: &mut Walker,
        home: bool,
    ) -> Result<Result<(NodeIndex, u32), Reached>, TraceError> {
        let g = self.graph;
        if home {
            self.io.go_home(stage).await?;
        }
        let to = match &op.action {
            Action::Abort => {
                return Ok(Err(Reached::Over(
                    RunOutcome::Aborted,
                    Some(format!("operator abort ({})", op.origin)),
                )));
            }
            Action::Goto(t) => g.node_by_id(t).unwrap_or(node),
            // Redo, and a confirmation's reject.
            _ => node,
        };
        let attempt = if to == node {
            attempt + 1
        } else {
            w.attempts.get(&to).copied().unwrap_or(0) + 1
        };
        self.io.emit(Event::Transition {
            t_ms: self.io.t(),
            from: stage.id.clone(),
            to: g.name(to),
            branch: None,
            reason: if matches!(op.action, Action::Goto(_)) {
                "goto".into()
            } else {
                "redo".into()
            },
            inferences: tally.inferences,
            duration_ms: ms(elapsed),
            rule: None,
        })?;
        Ok(Ok((to, attempt)))
    }

    async fn run_stage(&mut self, stage: &Stage) -> Result<StageEnd, TraceError> {
        match stage.inference {
            Inference::Synchronous => self.run_stage_synchronous(stage).await,
            Inference::Pipelined => self.run_stage_pipelined(stage).await,
        }
    }

    /// Observe, infer, gate, execute the chunk's first `actions_per_chunk` actions, repeat.
    async fn run_stage_synchronous(&mut self, stage: &Stage) -> Result<StageEnd, TraceError> {
        let mut t0 = self.io.clock.now();
        let mut gate = Gate::for_stage(stage);
        let guard = safety::Guardrails::new(&self.graph.robot, stage);
        let faults = stage.faults;
        let mut command: Vec<f32> = Vec::new();
        let mut tally = Tally::default();
        let dof = self.graph.robot.dof;
        let signal = self.signals.get(&stage.id).cloned();
        loop {
            if let Some(end) = self.io.checkpoint(stage, t0, &tally).await? {
                return Ok(end);
            }
            let obs = match race(&mut self.io.ctl, self.io.robot.observe()).await {
                Err(req) => match self.io.interrupted(stage, req, &mut t0, &tally).await? {
                    Some(end) => return Ok(end),
                    None => continue,
                },
                Ok(Ok(o)) => o,
                Ok(Err(e)) => return self.io.robot_failed(stage, &e, t0, &tally).await,
            };
            let scored = detect(signal.as_ref(), &obs, &stage.prompt);
            let t_req = self.io.clock.now();
            let asked = with_timeout(
                self.io.clock.sleep(faults.reply_timeout),
                self.vla.infer(&obs, &stage.prompt),
            );
            let raw = match race(&mut self.io.ctl, asked).await {
                Err(req) => match self.io.interrupted(stage, req, &mut t0, &tally).await? {
                    Some(end) => return Ok(end),
                    None => continue,
                },
                Ok(raw) => raw,
            };
            let now = self.io.clock.now();
            let (mut reply, gated) = match accept(
                raw,
                now.saturating_sub(t_req),
                &faults,
                dof,
                signal.as_ref(),
                stage.budget.is_some(),
                scored,
            ) {
                Ok(r) => r,
                Err(e) => match self.io.vla_fault(stage, e, &mut t0, &mut tally).await? {
                    Some(end) => return Ok(end),
                    None => continue,
                },
            };
            self.inferences += 1;
            let decision = self
                .io
                .inference(stage, &mut gate, &mut tally, &mut reply, &gated, t0, t_req)?;
            match decision {
                GateDecision::Complete => {
                    self.io.stop_robot(stage, "completion").await?;
                    return Ok(tally.end(Outcome::Completed, now.saturating_sub(t0)));
                }
                GateDecision::Hold => {}
                GateDecision::Continue => {
                    let steps = stage.actions_per_chunk.min(reply.actions.horizon);
                    command.clear();
                    command.extend_from_slice(reply.actions.first(steps));
                    // The rules measure from the observed state; without a usable one, from home.
                    let current = if obs.state.len() == dof {
                        &obs.state
                    } else {
                        &self.graph.robot.home
                    };
                    let interventions = guard.apply(current, &mut command);
                    let executed =
                        race(&mut self.io.ctl, self.io.robot.execute(&command, dof)).await;
                    match executed {
                        Err(req) => match self.io.interrupted(stage, req, &mut t0, &tally).await? {
                            Some(end) => return Ok(end),
                            None => continue,
                        },
                        Ok(Err(e)) => return self.io.robot_failed(stage, &e, t0, &tally).await,
                        Ok(Ok(())) => {}
                    }
                    self.io.emit(Event::Actions {
                        branch: None,
                        t_ms: self.io.t(),
                        stage: stage.id.clone(),
                        steps,
                        safety: interventions.any().then_some(interventions),
                    })?;
                }
            }
        }
    }
}

/// What one walk over the graph counted: the run's sequence, or one branch of a region.
#[derive(Default)]
struct Walker {
    /// The task's own stages completed at least once (a recovery's do not count: a run need
    /// not use them; a stage done again after a loop back counts once).
    completed: std::collections::BTreeSet<NodeIndex>,
    /// The attempt each node last started with: what retries and recoveries count on.
    attempts: HashMap<NodeIndex, u32>,
    /// Stages left without completing and not completed since: the walk reaches its end but
    /// does not succeed.
    skipped: Vec<(String, &'static str)>,
    abort_rule: Option<String>,
}

/// Where a walk stopped.
enum Reached {
    /// The end, an abort, or a stop request: how the walk ends.
    Over(RunOutcome, Option<String>),
    /// A branch was halted; its arm went home.
    Halted(String),
    /// A parallel region's fork: the caller runs the region.
    Fork(usize),
}

/// The run's counters, shared by the branches of a region (edge bounds hold per run).
fn lock(flow: &std::sync::Mutex<Flow>) -> std::sync::MutexGuard<'_, Flow> {
    flow.lock().unwrap_or_else(|p| p.into_inner())
}

/// How the stage that just ended ended: what the guards after it read.
struct Ended<'s> {
    stage: &'s Stage,
    outcome: Outcome,
    attempt: u32,
    tally: &'s Tally,
    elapsed: Duration,
}

/// Where a walk over the graph's edges led.
struct Walk {
    /// A stage, the end or the abort node.
    to: NodeIndex,
    /// Whether the target runs again as a further attempt.
    again: bool,
    /// The `reason` of the first edge taken.
    reason: String,
    /// The first rule that chose the way, if any.
    rule: Option<String>,
    /// The operator's confirmation a rule taken asks for.
    confirm: Option<crate::compile::Confirmation>,
}

/// The run's counters the graph's guards depend on.
#[derive(Default)]
struct Flow {
    /// How often each edge was taken (bounded edges stop firing at their bound).
    taken: HashMap<EdgeIndex, u32>,
    /// When each node was last left, as a step count that grows with every edge taken.
    left: HashMap<NodeIndex, u64>,
    step: u64,
}

impl Flow {
    /// Follows edges from `from`, through junctions, to the next stage or an end, recording
    /// each decision consulted. `None`: no edge fired.
    fn follow<R: Robot, C: Clock>(
        &mut self,
        g: &TaskGraph,
        io: &Io<'_, R, C>,
        from: NodeIndex,
        e: &Ended<'_>,
    ) -> Result<Option<Walk>, TraceError> {
        let mut at = from;
        let mut reason: Option<String> = None;
        let mut rule: Option<String> = None;
        let mut confirm = None;
        // Junction cycles contain bounded edges (the graph was validated); the cap only
        // guards a graph changed by hand.
        for _ in 0..1_000_000 {
            let left = &self.left;
            let seen = |n: NodeIndex| left.get(&n).copied();
            let ctx = GuardContext {
                stage: e.stage,
                outcome: e.outcome,
                attempt: e.attempt,
                inferences: e.tally.inferences,
                last_p: e.tally.last_p,
                elapsed: e.elapsed,
                outputs: &e.tally.outputs,
                left: &seen,
            };
            let taken = &self.taken;
            let taken_so_far = |id: EdgeIndex| taken.get(&id).copied().unwrap_or(0);
            let (chosen, consulted) = g.next_explained(at, &ctx, &taken_so_far);
            for c in consulted {
                if c.to.is_some() && rule.is_none() {
                    rule = Some(c.explained.rule.clone());
                }
                io.emit(Event::Decision {
                    branch: None,
                    t_ms: io.t(),
                    stage: e.stage.id.clone(),
                    rule: c.explained.rule,
                    held: c.held,
                    values: c.explained.values,
                    when: c.explained.when,
                    to: c.to,
                    exhausted: c.exhausted,
                })?;
            }
            let Some((id, to, edge)) = chosen else {
                return Ok(None);
            };
            reason.get_or_insert_with(|| edge.guard.transition_reason(&ctx).to_owned());
            confirm = confirm.or(edge.guard.confirm());
            let again = edge.guard.again();
            *self.taken.entry(id).or_insert(0) += 1;
            self.step += 1;
            self.left.insert(at, self.step);
            if !matches!(g.graph[to], Node::Junction(_)) {
                return Ok(Some(Walk {
                    to,
                    again,
                    reason: reason.unwrap_or_default(),
                    rule,
                    confirm,
                }));
            }
            at = to;
        }
        Ok(None)
    }
}

/// What a stage attempt has counted so far.
#[derive(Debug, Default, Clone)]
struct Tally {
    inferences: u32,
    last_p: Option<f64>,
    /// Named outputs of the last valid reply.
    outputs: BTreeMap<String, f64>,
    /// VLA faults in a row; the robot was stopped at the first of them.
    streak: u32,
}

impl Tally {
    fn end(&self, outcome: Outcome, elapsed: Duration) -> StageEnd {
        StageEnd::Done {
            outcome,
            tally: self.clone(),
            elapsed,
        }
    }
}

impl<R: Robot, C: Clock> Io<'_, R, C> {
    fn t(&self) -> f64 {
        ms(self.clock.now())
    }

    fn emit(&self, mut e: Event) -> Result<(), TraceError> {
        e.set_branch(self.branch.as_deref());
        self.tracer.emit(e)
    }

    fn stop_requested(&self) -> Option<StopRequest> {
        self.ctl.stop_requested()
    }

    async fn stop_robot(&mut self, stage: &Stage, reason: &str) -> Result<(), TraceError> {
        if let Err(e) = self.robot.stop().await {
            self.fault_robot(stage, &e)?;
        }
        self.emit(Event::Stop {
            branch: None,
            t_ms: self.t(),
            stage: stage.id.clone(),
            reason: reason.into(),
        })
    }

    /// Sends the robot home; `false` if it could not.
    async fn go_home(&mut self, stage: &Stage) -> Result<bool, TraceError> {
        let t0 = self.clock.now();
        let homing = Phase::Homing(stage.id.clone());
        match self
            .ctl
            .serve(homing, self.robot.home(&self.graph.robot.home))
            .await
        {
            Ok(()) => {
                let now = self.clock.now();
                self.emit(Event::Home {
                    branch: None,
                    t_ms: ms(now),
                    stage: stage.id.clone(),
                    duration_ms: ms(now.saturating_sub(t0)),
                })?;
                Ok(true)
            }
            Err(e) => {
                self.fault_robot(stage, &e)?;
                Ok(false)
            }
        }
    }

    fn fault_robot(&self, stage: &Stage, e: &RobotError) -> Result<(), TraceError> {
        self.emit(Event::Fault {
            branch: None,
            t_ms: self.t(),
            stage: stage.id.clone(),
            source: "robot".into(),
            kind: e.kind.clone(),
            field: None,
            message: e.message.clone(),
            consecutive: 1,
        })
    }

    /// Stops the robot for a stop request; the caller decides about home.
    async fn stopped(&mut self, stage: &Stage, req: StopRequest) -> Result<StageEnd, TraceError> {
        let reason = match &req {
            StopRequest::Interrupt(_) => "interrupt",
            StopRequest::Estop(_) => "estop",
            StopRequest::Halt(_) => "halt",
            StopRequest::Operator(_) => "operator",
        };
        self.stop_robot(stage, reason).await?;
        Ok(StageEnd::Stopped(req))
    }

    /// A stop request or an operator's action reached a stage loop's wait. `None`: the stage
    /// goes on (a pause that was resumed: `t0` moved by the time paused, so paused time is not
    /// stage time); else how the attempt ends.
    async fn interrupted(
        &mut self,
        stage: &Stage,
        req: StopRequest,
        t0: &mut Duration,
        tally: &Tally,
    ) -> Result<Option<StageEnd>, TraceError> {
        let op = match req {
            StopRequest::Operator(op) => op,
            other => return self.stopped(stage, other).await.map(Some),
        };
        if op.action != Action::Pause {
            self.stop_robot(stage, "operator").await?;
            let elapsed = self.clock.now().saturating_sub(*t0);
            return Ok(Some(StageEnd::Operated {
                op,
                tally: tally.clone(),
                elapsed,
            }));
        }
        // Paused: the robot holds where it is, no home; the attempt and its gate wait.
        self.stop_robot(stage, "pause").await?;
        let paused_at = self.clock.now();
        self.ctl.phase = Phase::Paused(stage.id.clone());
        let next = race(&mut self.ctl, std::future::pending::<()>()).await;
        self.ctl.phase = Phase::Running(stage.id.clone());
        let next = match next {
            Err(r) => r,
            Ok(()) => unreachable!("a pending future never completes"),
        };
        let now = self.clock.now();
        match next {
            StopRequest::Operator(op) if op.action == Action::Resume => {
                *t0 += now.saturating_sub(paused_at);
                Ok(None)
            }
            StopRequest::Operator(op) => Ok(Some(StageEnd::Operated {
                op,
                tally: tally.clone(),
                elapsed: paused_at.saturating_sub(*t0),
            })),
            // Already stopped.
            other => Ok(Some(StageEnd::Stopped(other))),
        }
    }

    /// Waits for the operator's answer to a confirmation of `stage` (the robot home).
    async fn confirm(
        &mut self,
        stage: &Stage,
        c: &crate::compile::Confirmation,
        rule: Option<&str>,
    ) -> Result<Answer, TraceError> {
        use crate::spec::IfNoOperator;
        let policy = match c.if_no_operator {
            IfNoOperator::Proceed => "proceed",
            IfNoOperator::Hold => "hold",
            IfNoOperator::Abort => "abort",
        };
        self.emit(Event::Confirmation {
            t_ms: self.t(),
            stage: stage.id.clone(),
            branch: None,
            rule: rule.map(str::to_owned),
            timeout_ms: ms(c.timeout),
            if_no_operator: policy.into(),
        })?;
        self.ctl.phase = Phase::Confirming(stage.id.clone());
        let answered = if self.ctl.op.is_some() {
            race(&mut self.ctl, self.clock.sleep(c.timeout)).await.err()
        } else {
            None
        };
        let answered = match answered {
            Some(r) => Some(r),
            None => {
                let reason = if self.ctl.op.is_some() {
                    "timeout"
                } else {
                    "no operator channel"
                };
                self.emit(Event::NoOperator {
                    t_ms: self.t(),
                    stage: stage.id.clone(),
                    branch: None,
                    then: policy.into(),
                    reason: reason.into(),
                })?;
                match c.if_no_operator {
                    IfNoOperator::Proceed => {
                        self.ctl.phase = Phase::Idle;
                        return Ok(Answer::Go);
                    }
                    IfNoOperator::Hold if self.ctl.op.is_some() => {
                        race(&mut self.ctl, std::future::pending::<()>())
                            .await
                            .err()
                    }
                    IfNoOperator::Hold | IfNoOperator::Abort => None,
                }
            }
        };
        self.ctl.phase = Phase::Idle;
        Ok(match answered {
            None => Answer::Over(
                RunOutcome::Aborted,
                format!("no operator confirmed `{}`", stage.id),
            ),
            Some(StopRequest::Operator(op))
                if matches!(op.action, Action::Confirm | Action::Done) =>
            {
                Answer::Go
            }
            Some(StopRequest::Operator(op)) => Answer::Op(op),
            Some(other) => Answer::Stopped(other),
        })
    }

    /// Whether a stop request or the stage's timeout will end the stage at the next checkpoint.
    fn ending(&self, stage: &Stage, t0: Duration) -> bool {
        let elapsed = self.clock.now().saturating_sub(t0);
        self.stop_requested().is_some()
            || elapsed >= stage.timeout
            || stage.budget.is_some_and(|b| elapsed >= b)
    }

    /// Between two steps of a stage: a stop request, the stage's time budget or its timeout
    /// ends it.
    async fn checkpoint(
        &mut self,
        stage: &Stage,
        t0: Duration,
        tally: &Tally,
    ) -> Result<Option<StageEnd>, TraceError> {
        if self.ctl.stop.is_some() || self.ctl.op.is_some() {
            // Lets the process's signal handlers run even when every future below is ready
            // at once, as on the simulator; the stage is not waiting meanwhile.
            self.clock.touch();
            tokio::task::yield_now().await;
        }
        if let Some(req) = self.stop_requested() {
            return self.stopped(stage, req).await.map(Some);
        }
        let elapsed = self.clock.now().saturating_sub(t0);
        // A stage on a time budget completes when it is used up, whatever `p` said.
        if stage.budget.is_some_and(|b| elapsed >= b) {
            self.stop_robot(stage, "budget").await?;
            return Ok(Some(tally.end(Outcome::Completed, elapsed)));
        }
        if elapsed >= stage.timeout {
            self.stop_robot(stage, "timeout").await?;
            return Ok(Some(tally.end(Outcome::TimedOut, elapsed)));
        }
        Ok(None)
    }

    /// The robot reported an error: the stage fails.
    async fn robot_failed(
        &mut self,
        stage: &Stage,
        e: &RobotError,
        t0: Duration,
        tally: &Tally,
    ) -> Result<StageEnd, TraceError> {
        self.fault_robot(stage, e)?;
        self.stop_robot(stage, "fault").await?;
        let elapsed = self.clock.now().saturating_sub(t0);
        Ok(tally.end(Outcome::Failed, elapsed))
    }

    /// A VLA fault: recorded, the robot stopped at the first of a streak, then a backoff
    /// (`None`: ask again) or, at the limit, the end of the stage or a hold.
    async fn vla_fault(
        &mut self,
        stage: &Stage,
        e: VlaError,
        t0: &mut Duration,
        tally: &mut Tally,
    ) -> Result<Option<StageEnd>, TraceError> {
        let faults = stage.faults;
        tally.streak += 1;
        let streak = tally.streak;
        let now = self.clock.now();
        self.emit(Event::Fault {
            branch: None,
            t_ms: ms(now),
            stage: stage.id.clone(),
            source: "vla".into(),
            kind: e.kind,
            field: e.field,
            message: e.message,
            consecutive: streak,
        })?;
        if streak == 1 {
            self.stop_robot(stage, "fault").await?;
        }
        let wait = if streak < faults.max_consecutive {
            faults.backoff_after(streak)
        } else if faults.hold_at_limit {
            if streak == faults.max_consecutive {
                self.emit(Event::Hold {
                    branch: None,
                    t_ms: self.t(),
                    stage: stage.id.clone(),
                    faults: streak,
                })?;
            }
            faults.backoff_max
        } else {
            return Ok(Some(tally.end(Outcome::Failed, now.saturating_sub(*t0))));
        };
        if let Err(req) = race(&mut self.ctl, self.clock.sleep(wait)).await {
            return self.interrupted(stage, req, t0, tally).await;
        }
        Ok(None)
    }

    /// Counts an accepted reply, asks the gate and records the inference.
    #[allow(clippy::too_many_arguments)]
    fn inference(
        &self,
        stage: &Stage,
        gate: &mut Gate,
        tally: &mut Tally,
        reply: &mut Reply,
        gated: &Gated,
        t0: Duration,
        t_req: Duration,
    ) -> Result<GateDecision, TraceError> {
        let now = self.clock.now();
        tally.streak = 0;
        tally.inferences += 1;
        tally.last_p = Some(gated.p);
        tally.outputs.clone_from(&reply.outputs);
        let decision = gate.observe(gated.p, now.saturating_sub(t0));
        self.emit(Event::Inference {
            branch: None,
            t_ms: ms(now),
            stage: stage.id.clone(),
            n: tally.inferences,
            p: gated.p,
            p_source: gated.source.map(str::to_owned),
            p_reply: if gated.source.is_some() {
                reply.p
            } else {
                None
            },
            latency_ms: ms(now.saturating_sub(t_req)),
            chunk: reply.actions.horizon,
            gate: decision,
            reply: std::mem::take(&mut reply.extra),
            outputs: std::mem::take(&mut reply.outputs),
            evidence: gate.sum().map(|s| (s * 1e6).round() / 1e6),
        })?;
        Ok(decision)
    }
}

/// `fut`'s output, or `None` if `timer` finishes first (the future is then dropped).
async fn with_timeout<T, F: Future<Output = T>>(
    timer: impl Future<Output = ()>,
    fut: F,
) -> Option<T> {
    tokio::pin!(fut);
    tokio::pin!(timer);
    tokio::select! {
        biased;
        out = &mut fut => Some(out),
        () = &mut timer => None,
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

/// A reply the gate may see: in time, well-formed, with a `p` (its own, its head's, or the
/// detector's for the observation it answers).
fn accept(
    raw: Option<Result<Reply, VlaError>>,
    latency: Duration,
    faults: &crate::compile::FaultHandling,
    dof: usize,
    signal: Option<&Signal>,
    on_budget: bool,
    scored: Option<Result<Scored, VlaError>>,
) -> Result<(Reply, Gated), VlaError> {
    let Some(r) = raw else {
        return Err(VlaError::new(
            "timeout",
            format!(
                "no reply within {:.3} s",
                faults.reply_timeout.as_secs_f64()
            ),
        ));
    };
    let r = r?;
    // A reply that came after the timeout is not acted upon, however good.
    if latency > faults.reply_timeout {
        return Err(VlaError::new(
            "late",
            format!(
                "reply after {:.3} s, past the {:.3} s timeout: ignored",
                latency.as_secs_f64(),
                faults.reply_timeout.as_secs_f64()
            ),
        ));
    }
    let mut r = check_reply(r, dof)?;
    let g = gated_p(&mut r, signal, on_budget, scored)?;
    Ok((r, g))
}

/// The `p` the gate sees and where it came from (`head`, `detector`; `None`: the reply).
struct Gated {
    p: f64,
    source: Option<&'static str>,
}

/// The detector's score of the observation the VLA is asked with, when the stage's signal is
/// a detector. A detector that cannot read the observation is a fault of that inference,
/// naming the observation's field.
fn detect(
    signal: Option<&Signal>,
    obs: &Observation,
    prompt: &str,
) -> Option<Result<Scored, VlaError>> {
    let d = signal?.detector()?;
    let images: Vec<crate::signal::detector::ImageRef<'_>> = obs
        .images
        .iter()
        .map(|i| crate::signal::detector::ImageRef {
            name: &i.name,
            shape: &i.shape,
            data: &i.data,
        })
        .collect();
    Some(d.score(&obs.state, &images, prompt).map_err(|e| match e {
        DetectorError::Input { field, message } => VlaError {
            kind: "detector".into(),
            field: Some(field),
            message,
        },
        other => VlaError::new("detector", other.to_string()),
    }))
}

/// With a detector, its `p` for the observation (and its named outputs, which take the place
/// of the reply's of the same names); with a head and features, the head's; else the reply's.
/// A stage on a time budget needs no `p` (the budget completes it): a reply without one is
/// taken as in progress, `p` 1 with `p_source: budget`.
fn gated_p(
    r: &mut Reply,
    signal: Option<&Signal>,
    on_budget: bool,
    scored: Option<Result<Scored, VlaError>>,
) -> Result<Gated, VlaError> {
    if let Some(s) = scored {
        let s = s?;
        r.outputs.extend(s.outputs);
        return Ok(Gated {
            p: s.p,
            source: Some("detector"),
        });
    }
    match (signal.and_then(Signal::head), &r.features) {
        (Some(h), Some(f)) if h.has_outputs() => {
            let (p, outputs) = h
                .outputs(f)
                .map_err(|e| VlaError::malformed("features", e.to_string()))?;
            r.outputs.extend(outputs);
            Ok(Gated {
                p,
                source: Some("head"),
            })
        }
        (Some(h), Some(f)) => h
            .p(f)
            .map(|p| Gated {
                p,
                source: Some("head"),
            })
            .map_err(|e| VlaError::malformed("features", e.to_string())),
        _ if r.p.is_none() && on_budget => Ok(Gated {
            p: 1.0,
            source: Some("budget"),
        }),
        _ => r.p.map(|p| Gated { p, source: None }).ok_or_else(|| {
            VlaError::malformed(
                "p",
                if r.features.is_some() {
                    "missing, and the stage has no completion head for the features"
                } else {
                    "missing"
                },
            )
        }),
    }
}

/// Rejects replies that must never reach the robot, naming the field.
pub fn check_reply(r: Reply, dof: usize) -> Result<Reply, VlaError> {
    if let Some(p) = r.p {
        if !p.is_finite() || !(0.0..=1.0).contains(&p) {
            return Err(VlaError::malformed(
                "p",
                format!("p must be a number in [0, 1], got {p}"),
            ));
        }
    }
    let a = &r.actions;
    if a.horizon == 0 || a.dof != dof || a.data.len() != a.horizon * a.dof {
        return Err(VlaError::malformed(
            "actions",
            format!(
                "actions must have shape [H, {dof}] with H ≥ 1, got [{}, {}]",
                a.horizon, a.dof
            ),
        ));
    }
    // All finite is the common case: checked without an early exit, which vectorises.
    if !a.data.iter().fold(true, |ok, v| ok & v.is_finite())
        && let Some(i) = a.data.iter().position(|v| !v.is_finite())
    {
        return Err(VlaError::malformed(
            "actions",
            format!(
                "actions[{}][{}] is not finite ({})",
                i / dof,
                i % dof,
                a.data[i]
            ),
        ));
    }
    Ok(r)
}
