//! Parallel regions: one stage loop per branch at the same time, and one merger that owns the
//! robot.
//!
//! Each branch runs today's stage loop (synchronous or pipelined, its own gate, timeout, head
//! and policies) as an [`Executor`] of its own, on an [`ArmRobot`]: a handle that forwards
//! observe, execute, stop and home to the merger. The merger is the only code that talks to
//! the robot in a region. Each control step it sends one row: every branch that has rows to
//! execute gives the dimensions it owns, every other dimension holds its last commanded
//! position (an arm whose branch waits for a reply, goes home, finished or was halted stands
//! still). A branch's stop drops its remaining rows; its home sends that arm alone home
//! ([`Robot::home_dims`]), on a robot handle of its own when the robot has them, so that the other
//! arm keeps working meanwhile.
//!
//! Everything runs in the caller's task, polled in a fixed order (the merger, then the
//! branches in the order written), so a region on the simulator is as deterministic as a
//! sequence. Halting a branch (its `join` met, a sibling failed) and the run's own stop
//! requests reach the branches through their stop channels: the same `race` every stage loop
//! already uses.
//!
//! Invariants: every row the robot executes in a region was checked by the safety rules of
//! the stage whose branch owns those dimensions (each branch's stage loop applies them to its
//! chunk before handing it over; the merger only chooses, per dimension, whose row applies);
//! a dimension is only ever moved by the branch that owns it; after a stop request (interrupt,
//! e-stop) the robot's first command is the whole-robot stop, the branches' own stops and
//! homes queued behind it.

use std::collections::VecDeque;
use std::future::Future;
use std::pin::Pin;
use std::task::Poll;
use std::time::Duration;

use tokio::sync::{mpsc, oneshot, watch};

use super::operator::{Ack, Action, Operated, Request};
use super::{
    Clock, Ctl, Event, ExecError, Executor, Flow, Io, Observation, Reached, Reply, Robot,
    RobotError, StopRequest, Vla, VlaError, Walker,
};
use crate::compile::Outcome;
use crate::spec::BranchFailure;
use crate::trace::{RunOutcome, TraceError};

/// How a region ended.
pub(super) enum RegionEnd {
    Done {
        outcome: Outcome,
        elapsed: Duration,
    },
    /// A stop request of the run (interrupt, e-stop) ended it; every arm was stopped.
    Stopped(StopRequest),
}

/// What a branch asks of the robot.
enum ArmCall {
    Observe(oneshot::Sender<Result<Observation, RobotError>>),
    Execute {
        rows: Vec<f32>,
        dof: usize,
        done: oneshot::Sender<Result<(), RobotError>>,
    },
    Stop(oneshot::Sender<()>),
    Home(oneshot::Sender<Result<(), RobotError>>),
    /// The run's stop request: the whole robot stops at once.
    StopAll,
    /// Every branch has ended: the merger finishes what it was asked and ends.
    Close,
}

fn merger_gone() -> RobotError {
    RobotError::new("disconnected", "the region's merger has ended")
}

/// Tells the clock that a request or a reply changed hands (see [`Clock::touch`]).
type Touch = std::sync::Arc<dyn Fn() + Send + Sync>;

/// A branch's robot: every call goes to the merger.
pub(super) struct ArmRobot {
    lane: usize,
    calls: mpsc::UnboundedSender<(usize, ArmCall)>,
    touch: Touch,
}

impl ArmRobot {
    async fn ask<T>(&self, call: impl FnOnce(oneshot::Sender<T>) -> ArmCall, gone: T) -> T {
        let (tx, rx) = oneshot::channel();
        if self.calls.send((self.lane, call(tx))).is_err() {
            return gone;
        }
        (self.touch)();
        rx.await.unwrap_or(gone)
    }
}

impl Robot for ArmRobot {
    async fn observe(&mut self) -> Result<Observation, RobotError> {
        self.ask(ArmCall::Observe, Err(merger_gone())).await
    }

    async fn execute(&mut self, actions: &[f32], dof: usize) -> Result<(), RobotError> {
        let rows = actions.to_vec();
        self.ask(
            |done| ArmCall::Execute { rows, dof, done },
            Err(merger_gone()),
        )
        .await
    }

    async fn stop(&mut self) -> Result<(), RobotError> {
        self.ask(ArmCall::Stop, ()).await;
        Ok(())
    }

    /// The merger knows the arm's dimensions and the home pose.
    async fn home(&mut self, _pose: &[f32]) -> Result<(), RobotError> {
        self.ask(ArmCall::Home, Err(merger_gone())).await
    }
}

/// A branch's model: its own handle, or the run's, shared one request at a time.
pub(super) enum BranchVla<'a, V> {
    Own(V),
    Shared(&'a tokio::sync::Mutex<&'a mut V>),
}

impl<V: Vla + Send> Vla for BranchVla<'_, V> {
    async fn infer(&mut self, obs: &Observation, prompt: &str) -> Result<Reply, VlaError> {
        match self {
            BranchVla::Own(v) => v.infer(obs, prompt).await,
            BranchVla::Shared(m) => m.lock().await.infer(obs, prompt).await,
        }
    }
}

/// One branch as the merger sees it.
struct Lane {
    dims: Vec<usize>,
    rows: Vec<f32>,
    next: usize,
    done: Option<oneshot::Sender<Result<(), RobotError>>>,
}

impl Lane {
    fn pending(&self, dof: usize) -> bool {
        self.next * dof < self.rows.len()
    }
}

type Homing<'a, R> = Pin<Box<dyn Future<Output = (R, Result<(), RobotError>)> + Send + 'a>>;

/// An arm going home on a handle of its own ([`Robot::split`]).
struct HomeJob<'a, R> {
    lane: usize,
    pose: Vec<f32>,
    done: oneshot::Sender<Result<(), RobotError>>,
    fut: Homing<'a, R>,
    /// Its result, once it came while the robot did something else.
    out: Option<(R, Result<(), RobotError>)>,
}

impl<R> HomeJob<'_, R> {
    fn poll(&mut self, cx: &mut std::task::Context<'_>) -> bool {
        if self.out.is_none() {
            if let Poll::Ready(out) = self.fut.as_mut().poll(cx) {
                self.out = Some(out);
            }
        }
        self.out.is_some()
    }
}

/// Owns the robot for the region: merges the branches' rows by dimension, one control step
/// per `execute`, and homes arms one at a time (beside the others' rows when it can).
struct Merger<'r, R: Robot, C> {
    robot: &'r mut R,
    clock: C,
    home: Vec<f32>,
    dof: usize,
    lanes: Vec<Lane>,
    /// The last commanded position of every dimension.
    command: Vec<f32>,
    /// The buffer the next row is built in (no allocation per control step).
    scratch: Vec<f32>,
    calls: mpsc::UnboundedReceiver<(usize, ArmCall)>,
    observers: Vec<oneshot::Sender<Result<Observation, RobotError>>>,
    homes: VecDeque<(usize, oneshot::Sender<Result<(), RobotError>>)>,
    stop_all: bool,
    open: bool,
    touch: Touch,
}

impl<'r, R: Robot + Send + 'r, C: Clock> Merger<'r, R, C> {
    fn take(&mut self, lane: usize, call: ArmCall) {
        (self.touch)();
        match call {
            ArmCall::Observe(tx) => self.observers.push(tx),
            ArmCall::Execute { rows, dof, done } => {
                if dof != self.dof || rows.len() % self.dof != 0 {
                    let _ = done.send(Err(RobotError::new(
                        "bad_command",
                        format!("expected rows of {} values, got {dof}", self.dof),
                    )));
                    return;
                }
                let l = &mut self.lanes[lane];
                l.rows = rows;
                l.next = 0;
                l.done = Some(done);
            }
            ArmCall::Stop(tx) => {
                let l = &mut self.lanes[lane];
                l.rows.clear();
                l.next = 0;
                l.done = None;
                let _ = tx.send(());
            }
            ArmCall::Home(tx) => self.homes.push_back((lane, tx)),
            ArmCall::StopAll => self.stop_all = true,
            ArmCall::Close => self.open = false,
        }
    }

    /// Takes every call already waiting.
    fn drain(&mut self) {
        loop {
            match self.calls.try_recv() {
                Ok((lane, call)) => self.take(lane, call),
                Err(mpsc::error::TryRecvError::Empty) => return,
                Err(mpsc::error::TryRecvError::Disconnected) => {
                    self.open = false;
                    return;
                }
            }
        }
    }

    /// Completes the home in progress if it has ended.
    /// Completes the homes that have ended.
    fn finish_homes(&mut self, jobs: &mut Vec<HomeJob<'r, R>>) {
        let mut k = 0;
        while k < jobs.len() {
            if jobs[k].out.is_none() {
                k += 1;
                continue;
            }
            let j = jobs.remove(k);
            let (_, res) = j.out.expect("its result");
            if res.is_ok() {
                for &d in &self.lanes[j.lane].dims {
                    self.command[d] = j.pose[d];
                }
            }
            let _ = j.done.send(res);
            (self.touch)();
        }
    }

    async fn run(mut self) {
        let mut jobs: Vec<HomeJob<'r, R>> = Vec::new();
        loop {
            self.drain();
            if std::mem::take(&mut self.stop_all) {
                // The run is stopping: every arm at once, whatever it was doing.
                for l in &mut self.lanes {
                    l.rows.clear();
                    l.next = 0;
                }
                let _ = alongside(&mut jobs, self.robot.stop()).await;
                self.finish_homes(&mut jobs);
                continue;
            }
            if !self.observers.is_empty() {
                let obs = alongside(&mut jobs, self.robot.observe()).await;
                for tx in self.observers.drain(..) {
                    let _ = tx.send(obs.clone());
                }
                (self.touch)();
                self.finish_homes(&mut jobs);
                continue;
            }
            {
                if let Some((lane, done)) = self.homes.pop_front() {
                    let l = &mut self.lanes[lane];
                    l.rows.clear();
                    l.next = 0;
                    let mut pose = self.command.clone();
                    for &d in &l.dims {
                        pose[d] = self.home[d];
                    }
                    let dims = l.dims.clone();
                    // From now on the rows hold this arm at its home pose, the homing's target:
                    // a row sent while it goes home, or after it got there before the merger
                    // heard, must never drag it back.
                    for &d in &dims {
                        self.command[d] = pose[d];
                    }
                    match self.robot.split() {
                        Some(mut r2) => {
                            let p = pose.clone();
                            jobs.push(HomeJob {
                                lane,
                                pose,
                                done,
                                fut: Box::pin(async move {
                                    let res = r2.home_dims(&p, &dims).await;
                                    (r2, res)
                                }),
                                out: None,
                            });
                            // Started now: its first poll sends the request (on the simulator,
                            // sets the time it will be done).
                            let j = jobs.last_mut().expect("just pushed");
                            std::future::poll_fn(|cx| {
                                j.poll(cx);
                                Poll::Ready(())
                            })
                            .await;
                            // The first poll counts as one quiet look at the clock; the branches
                            // must run before the next one, or the home's wait would jump.
                            (self.touch)();
                            self.finish_homes(&mut jobs);
                        }
                        None => {
                            let res = self.robot.home_dims(&pose, &dims).await;
                            if res.is_ok() {
                                for &d in &dims {
                                    self.command[d] = pose[d];
                                }
                            }
                            let _ = done.send(res);
                            (self.touch)();
                        }
                    }
                    continue;
                }
            }
            let busy = (0..self.lanes.len()).any(|l| self.lanes[l].pending(self.dof));
            if busy {
                // A control step: first every branch whose row is due hands it over.
                self.clock.settle().await;
                self.drain();
                if self.stop_all || !self.observers.is_empty() {
                    continue;
                }
            }
            let busy: Vec<usize> = (0..self.lanes.len())
                .filter(|&l| self.lanes[l].pending(self.dof))
                .collect();
            if !busy.is_empty() {
                let mut row = std::mem::take(&mut self.scratch);
                row.clone_from(&self.command);
                for &l in &busy {
                    let lane = &self.lanes[l];
                    let k = lane.next * self.dof;
                    for &d in &lane.dims {
                        row[d] = lane.rows[k + d];
                    }
                }
                let res = alongside(&mut jobs, self.robot.execute(&row, self.dof)).await;
                // The step moved the clock: an arm whose homing time is up is home now, not at
                // the merger's next idle moment.
                std::future::poll_fn(|cx| {
                    for j in jobs.iter_mut() {
                        j.poll(cx);
                    }
                    Poll::Ready(())
                })
                .await;
                self.finish_homes(&mut jobs);
                match res {
                    Ok(()) => {
                        // The row just sent is the new command; the old one is the next buffer.
                        self.scratch = std::mem::replace(&mut self.command, row);
                        for &l in &busy {
                            let lane = &mut self.lanes[l];
                            lane.next += 1;
                            if !lane.pending(self.dof) {
                                if let Some(done) = lane.done.take() {
                                    let _ = done.send(Ok(()));
                                    (self.touch)();
                                }
                            }
                        }
                    }
                    Err(e) => {
                        self.scratch = row;
                        // A fault of the robot stops every arm at once; the branches whose
                        // rows were in the step hear of it (their stages fail), the others go
                        // on with their next chunk.
                        let _ = self.robot.stop().await;
                        for &l in &busy {
                            let lane = &mut self.lanes[l];
                            lane.rows.clear();
                            lane.next = 0;
                            if let Some(done) = lane.done.take() {
                                let _ = done.send(Err(e.clone()));
                                (self.touch)();
                            }
                        }
                    }
                }
                // On the simulator every row is ready at once: let the branches run between
                // two rows, so that a chunk that arrives joins at the next control step.
                tokio::task::yield_now().await;
                continue;
            }
            if !self.open && jobs.is_empty() && self.homes.is_empty() {
                return;
            }
            // Nothing to do: wait for a call or for the arm going home.
            let open = self.open;
            let call = {
                let calls = &mut self.calls;
                // Calls first: a call already sent is work to do before any time passes (on
                // the simulator, polling the home's wait with nothing else moving lets the
                // clock jump).
                std::future::poll_fn(|cx| {
                    if open {
                        if let Poll::Ready(c) = calls.poll_recv(cx) {
                            return Poll::Ready(Some(c));
                        }
                    }
                    let mut any = false;
                    for j in jobs.iter_mut() {
                        any |= j.poll(cx);
                    }
                    if any {
                        Poll::Ready(None)
                    } else {
                        Poll::Pending
                    }
                })
                .await
            };
            match call {
                None => self.finish_homes(&mut jobs),
                Some(Some((lane, c))) => self.take(lane, c),
                Some(None) => self.open = false,
            }
        }
    }
}

/// Awaits `fut` while the home in progress, if any, keeps being polled. The home is polled
/// only while `fut` is pending: on the simulator `fut` is ready at once, and a home's wait
/// must only see the clock idle when the merger truly is.
async fn alongside<R, F: Future>(jobs: &mut [HomeJob<'_, R>], fut: F) -> F::Output {
    tokio::pin!(fut);
    std::future::poll_fn(|cx| {
        if let Poll::Ready(out) = fut.as_mut().poll(cx) {
            return Poll::Ready(out);
        }
        for j in jobs.iter_mut() {
            j.poll(cx);
        }
        Poll::Pending
    })
    .await
}

/// How a branch ended, as the join counts it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Ending {
    Completed,
    Failed,
    Halted,
}

fn ending(r: &Result<Reached, TraceError>) -> Ending {
    match r {
        Ok(Reached::Over(RunOutcome::Success, _)) => Ending::Completed,
        Ok(Reached::Halted(_)) => Ending::Halted,
        _ => Ending::Failed,
    }
}

impl<'g, V: Vla, R: Robot, C: Clock> Executor<'g, V, R, C> {
    /// Runs region `r`: every branch from its entry at once, the merger owning the robot,
    /// until the region's `join` is decided and every branch has ended.
    pub(super) async fn run_region(
        &mut self,
        r: usize,
        flow: &std::sync::Mutex<Flow>,
        w: &mut Walker,
    ) -> Result<RegionEnd, ExecError> {
        let g = self.graph;
        let region = &g.regions[r];
        let t0 = self.io.clock.now();
        self.io.emit(Event::Fork {
            t_ms: self.io.t(),
            region: region.id.clone(),
            branches: region.branches.iter().map(|b| b.name.clone()).collect(),
            needed: region.needed,
        })?;
        let n = region.branches.len();
        let Executor {
            vla,
            io,
            signals,
            inferences,
            ..
        } = self;
        let others: Vec<V> = (0..n).map_while(|_| vla.another()).collect();
        let own = others.len() == n;
        let shared = tokio::sync::Mutex::new(&mut *vla);
        let mut vlas: VecDeque<BranchVla<'_, V>> = if own {
            others.into_iter().map(BranchVla::Own).collect()
        } else {
            (0..n).map(|_| BranchVla::Shared(&shared)).collect()
        };
        let (calls_tx, calls_rx) = mpsc::unbounded_channel();
        let touch: Touch = {
            let clock = io.clock.clone();
            std::sync::Arc::new(move || clock.touch())
        };
        let mut halts = Vec::new();
        let mut branches = Vec::new();
        // The run's operator requests, routed to the branches by name.
        let mut op_rx = io.ctl.op.take();
        let mut op_txs = Vec::new();
        for (lane, b) in region.branches.iter().enumerate() {
            let (tx, rx) = watch::channel(None);
            halts.push(tx);
            let mut ctl = Ctl::new(g, &io.tracer, &io.clock, Some(b.name.clone()));
            ctl.stop = Some(rx);
            if op_rx.is_some() {
                let (otx, orx) = mpsc::unbounded_channel();
                ctl.op = Some(orx);
                op_txs.push(Some(otx));
            }
            branches.push(Executor {
                graph: g,
                vla: vlas.pop_front().expect("one model handle per branch"),
                io: Io {
                    graph: g,
                    robot: ArmRobot {
                        lane,
                        calls: calls_tx.clone(),
                        touch: touch.clone(),
                    },
                    clock: io.clock.clone(),
                    tracer: io.tracer.clone(),
                    ctl,
                    branch: Some(b.name.clone()),
                },
                inferences: 0,
                signals: signals.clone(),
            });
        }
        // The run's stop requests go to the merger (the whole robot stops) and to every branch.
        let stop_calls = calls_tx.clone();
        drop(calls_tx);
        let dof = g.robot.dof;
        // The arms hold where they are until their branch moves them.
        let start = match io.robot.observe().await {
            Ok(o) if o.state.len() == dof => o.state,
            _ => g.robot.home.clone(),
        };
        let global = io.ctl.stop.clone();
        let tracer = io.tracer.clone();
        let clock = io.clock.clone();
        let merger = Merger {
            robot: &mut io.robot,
            clock: io.clock.clone(),
            home: g.robot.home.clone(),
            dof,
            lanes: region
                .branches
                .iter()
                .map(|b| Lane {
                    dims: b.dims.clone(),
                    rows: Vec::new(),
                    next: 0,
                    done: None,
                })
                .collect(),
            command: start,
            scratch: Vec::new(),
            calls: calls_rx,
            observers: Vec::new(),
            homes: VecDeque::new(),
            stop_all: false,
            open: true,
            touch,
        };
        let mut walkers: Vec<Walker> = (0..n).map(|_| Walker::default()).collect();
        let mut results: Vec<Option<Result<Reached, TraceError>>> = (0..n).map(|_| None).collect();
        let mut stopped: Option<StopRequest> = None;
        {
            type BranchFut<'a> = Pin<Box<dyn Future<Output = Result<Reached, TraceError>> + 'a>>;
            let mut futs: Vec<Option<BranchFut<'_>>> = branches
                .iter_mut()
                .zip(walkers.iter_mut())
                .zip(&region.branches)
                .map(|((e, wk), b)| {
                    let fut: BranchFut<'_> = Box::pin(e.walk(b.entry, 1, wk, flow));
                    Some(fut)
                })
                .collect();
            let mut merger = Box::pin(merger.run());
            let mut merger_done = false;
            // Resolves with the run's stop request, if one comes.
            let mut watch_stop = Box::pin(async move {
                let Some(mut rx) = global else {
                    return std::future::pending().await;
                };
                loop {
                    if let Some(req) = rx.borrow_and_update().clone() {
                        return req;
                    }
                    if rx.changed().await.is_err() {
                        return std::future::pending().await;
                    }
                }
            });
            let mut halted = vec![false; n];
            let mut closed = false;
            type Fanout = (Request, Vec<(oneshot::Receiver<Ack>, Option<Option<Ack>>)>);
            let mut fanouts: Vec<Fanout> = Vec::new();
            std::future::poll_fn(|cx| {
                if stopped.is_none() {
                    if let Poll::Ready(req) = watch_stop.as_mut().poll(cx) {
                        // The robot first, then every branch.
                        let _ = stop_calls.send((0, ArmCall::StopAll));
                        for h in &halts {
                            let _ = h.send(Some(req.clone()));
                        }
                        stopped = Some(req);
                    }
                }
                // The operator's requests: to their branch, or to every running branch.
                while let Some(rx) = op_rx.as_mut() {
                    let Poll::Ready(r) = rx.poll_recv(cx) else {
                        break;
                    };
                    let Some(mut req) = r else {
                        op_rx = None;
                        break;
                    };
                    let running: Vec<bool> = futs.iter().map(Option::is_some).collect();
                    if let Action::Invalid { error, .. } = &req.action {
                        let error = error.clone();
                        refuse(&tracer, &clock, req, &error);
                        continue;
                    }
                    if req.action == Action::Abort {
                        if stopped.is_some() {
                            refuse(&tracer, &clock, req, "the run is already stopping");
                            continue;
                        }
                        answer(&tracer, &clock, &mut req, "aborting");
                        let op = StopRequest::Operator(Operated {
                            action: Action::Abort,
                            origin: req.origin,
                        });
                        let _ = stop_calls.send((0, ArmCall::StopAll));
                        for h in &halts {
                            let _ = h.send(Some(op.clone()));
                        }
                        stopped = Some(op);
                        continue;
                    }
                    let names: Vec<&str> =
                        region.branches.iter().map(|b| b.name.as_str()).collect();
                    let asked = req.branch.clone();
                    let targets: Vec<usize> = match asked.as_deref() {
                        Some(b) => match names.iter().position(|n| *n == b) {
                            Some(k) if running[k] => vec![k],
                            Some(_) => {
                                refuse(&tracer, &clock, req, &format!("branch `{b}` has ended"));
                                continue;
                            }
                            None => {
                                let why = format!(
                                    "no branch `{b}` in `{}`; its branches are {}",
                                    region.id,
                                    names.join(", ")
                                );
                                refuse(&tracer, &clock, req, &why);
                                continue;
                            }
                        },
                        None => {
                            let live: Vec<usize> = (0..n).filter(|&k| running[k]).collect();
                            let everywhere = matches!(req.action, Action::Pause | Action::Resume);
                            if live.len() == 1 || everywhere {
                                live
                            } else {
                                let why = format!(
                                    "`{}` runs branches {}: name one (--branch)",
                                    region.id,
                                    names.join(", ")
                                );
                                refuse(&tracer, &clock, req, &why);
                                continue;
                            }
                        }
                    };
                    let mut replies = Vec::new();
                    for k in targets {
                        let (tx, rx) = oneshot::channel();
                        let copy = Request {
                            action: req.action.clone(),
                            branch: Some(names[k].to_owned()),
                            stage: req.stage.clone(),
                            origin: req.origin.clone(),
                            reply: Some(tx),
                        };
                        if let Some(Some(otx)) = op_txs.get(k) {
                            let _ = otx.send(copy);
                        }
                        replies.push((rx, None));
                    }
                    fanouts.push((req, replies));
                }
                // Answers from the branches, combined once all came.
                fanouts.retain_mut(|(req, replies)| {
                    for (rx, got) in replies.iter_mut() {
                        if got.is_none() {
                            if let Poll::Ready(a) = Pin::new(rx).poll(cx) {
                                *got = Some(a.ok());
                            }
                        }
                    }
                    if replies.iter().any(|(_, got)| got.is_none()) {
                        return true;
                    }
                    req.answer(combine(
                        req,
                        replies.iter().map(|(_, got)| got.clone().flatten()),
                    ));
                    false
                });
                if !merger_done && merger.as_mut().poll(cx).is_ready() {
                    merger_done = true;
                }
                for k in 0..n {
                    let Some(f) = futs[k].as_mut() else { continue };
                    let Poll::Ready(out) = f.as_mut().poll(cx) else {
                        continue;
                    };
                    futs[k] = None;
                    let trace_failed = out.is_err();
                    results[k] = Some(out);
                    let done = results
                        .iter()
                        .flatten()
                        .filter(|r| ending(r) == Ending::Completed)
                        .count();
                    let failed = results[k]
                        .as_ref()
                        .is_some_and(|r| ending(r) == Ending::Failed);
                    let running = futs.iter().filter(|f| f.is_some()).count();
                    if running == 0 || stopped.is_some() {
                        continue;
                    }
                    let name = &region.branches[k].name;
                    let why = if trace_failed {
                        Some("the trace failed".to_owned())
                    } else if done >= region.needed {
                        Some(format!("join {} met", region.join_rule.describe()))
                    } else if failed && region.on_failure == BranchFailure::Halt {
                        Some(format!("branch `{name}` failed"))
                    } else if done + running < region.needed {
                        Some(format!(
                            "join {} can no longer be met",
                            region.join_rule.describe()
                        ))
                    } else {
                        None
                    };
                    if let Some(why) = why {
                        for j in 0..n {
                            if futs[j].is_some() && !halted[j] {
                                halted[j] = true;
                                let _ = halts[j].send(Some(StopRequest::Halt(why.clone())));
                            }
                        }
                    }
                }
                if futs.iter().any(Option::is_some) {
                    return Poll::Pending;
                }
                // Every branch ended, so no more calls come; the merger ends once it has
                // answered them all.
                if !merger_done {
                    if !closed {
                        closed = true;
                        let _ = stop_calls.send((0, ArmCall::Close));
                    }
                    if merger.as_mut().poll(cx).is_ready() {
                        merger_done = true;
                    } else {
                        return Poll::Pending;
                    }
                }
                Poll::Ready(())
            })
            .await;
        }
        io.ctl.op = op_rx;
        let mut completed = Vec::new();
        let mut halted = Vec::new();
        let mut failed = Vec::new();
        let mut first_error = None;
        for (k, b) in region.branches.iter().enumerate() {
            *inferences += branches[k].inferences;
            let (outcome, reason) = match results[k].take().expect("every branch ended") {
                Err(e) => {
                    first_error.get_or_insert(e);
                    failed.push(b.name.clone());
                    continue;
                }
                Ok(Reached::Over(RunOutcome::Success, _)) => {
                    completed.push(b.name.clone());
                    ("success".to_owned(), None)
                }
                Ok(Reached::Halted(why)) => {
                    halted.push(b.name.clone());
                    ("halted".to_owned(), Some(why))
                }
                Ok(Reached::Over(o, why)) => {
                    failed.push(b.name.clone());
                    (o.as_str().to_owned(), why)
                }
                Ok(Reached::Fork(_)) => unreachable!("a branch holds no region"),
            };
            w.completed.extend(walkers[k].completed.iter().copied());
            tracer.emit(Event::BranchFinished {
                t_ms: crate::trace::ms(clock.now()),
                branch: b.name.clone(),
                outcome,
                reason,
            })?;
        }
        if let Some(e) = first_error {
            return Err(e.into());
        }
        if let Some(req) = stopped {
            return Ok(RegionEnd::Stopped(req));
        }
        let outcome = if completed.len() >= region.needed {
            Outcome::Completed
        } else {
            Outcome::Failed
        };
        tracer.emit(Event::Join {
            t_ms: crate::trace::ms(clock.now()),
            region: region.id.clone(),
            outcome: outcome.as_str().to_owned(),
            completed,
            halted,
            failed,
        })?;
        Ok(RegionEnd::Done {
            outcome,
            elapsed: clock.now().saturating_sub(t0),
        })
    }
}

/// Answers a request the region itself carried out (an abort), and records it.
fn answer<C: Clock>(tracer: &crate::trace::Tracer, clock: &C, req: &mut Request, state: &str) {
    let (branch, stage) = (req.branch.clone(), req.stage.clone());
    req.settle(
        tracer,
        crate::trace::ms(clock.now()),
        branch,
        stage,
        Ok(state),
    );
}

/// Refuses a request that names no running branch, and records it.
fn refuse<C: Clock>(tracer: &crate::trace::Tracer, clock: &C, mut req: Request, why: &str) {
    let (branch, stage) = (req.branch.clone(), req.stage.clone());
    let t = crate::trace::ms(clock.now());
    req.settle(tracer, t, branch, stage, Err((None, why.to_owned())));
}

/// One answer for a request sent to several branches: accepted if any branch accepted it,
/// each branch's state (and any refusal) named.
fn combine(req: &Request, acks: impl Iterator<Item = Option<Ack>>) -> Ack {
    let mut ok = false;
    let mut states = Vec::new();
    let mut errors = Vec::new();
    for a in acks.flatten() {
        ok |= a.ok;
        let b = a.branch.unwrap_or_default();
        if let Some(s) = a.state {
            states.push(format!("{b}: {s}"));
        }
        if let Some(e) = a.error {
            errors.push(format!("{b}: {e}"));
        }
    }
    Ack {
        ok,
        action: req.action.name().into(),
        state: (!states.is_empty()).then(|| states.join(", ")),
        stage: None,
        branch: req.branch.clone(),
        error: (!errors.is_empty()).then(|| errors.join("; ")),
    }
}
