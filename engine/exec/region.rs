//! Parallel regions: one walk per branch at the same time, one merger that owns the robot.
//!
//! The run's walk meets a region at its fork and awaits [`Executor::run_region`], then leaves
//! the region's join as it leaves a stage. Each branch runs the same walk and the same stage
//! loops (synchronous or pipelined, its own gate, timeout, head and policies) as an
//! [`Executor`] of its own, on an [`ArmRobot`](super::merger::ArmRobot) whose calls go to the
//! [`Merger`](super::merger::Merger). The [`Join`] decides from the branches' endings when
//! the others are halted and how the region ended; the [`Router`] hands the operator's
//! requests to the branches.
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

use tokio::sync::{mpsc, watch};

use super::join::{Ending, Join};
use super::merger::{ArmCall, ArmRobot, BranchVla, Merger, Touch};
use super::router::Router;
use super::{
    Clock, Ctl, Event, Executor, Flow, Io, Reached, Robot, StopRequest, Vla, Walker,
    stop_now_or_next,
};
use crate::compile::Outcome;
use crate::trace::{RunOutcome, TraceError};

/// How a region ended.
pub(super) enum RegionEnd {
    Done {
        outcome: Outcome,
        elapsed: Duration,
    },
    /// A stop request of the run (interrupt, e-stop) ended it; every arm was stopped.
    Stopped(StopRequest),
    /// A resumed run reached this region where the earlier run went elsewhere (the reason).
    Refused(String),
}

/// What a walk does at a region's fork (the type breaks the recursion: a branch's walk is
/// another instance of the walk, which must not itself run regions).
pub(super) trait AtFork {
    fn region<'s, 'g: 's, V: Vla, R: Robot, C: Clock>(
        ex: &'s mut Executor<'g, V, R, C>,
        r: usize,
        flow: &'s std::sync::Mutex<Flow>,
        w: &'s mut Walker,
    ) -> impl Future<Output = Result<RegionEnd, TraceError>> + 's;
}

/// The run's walk: runs the region.
pub(super) struct Regions;

impl AtFork for Regions {
    fn region<'s, 'g: 's, V: Vla, R: Robot, C: Clock>(
        ex: &'s mut Executor<'g, V, R, C>,
        r: usize,
        flow: &'s std::sync::Mutex<Flow>,
        w: &'s mut Walker,
    ) -> impl Future<Output = Result<RegionEnd, TraceError>> + 's {
        ex.run_region(r, flow, w)
    }
}

/// A branch's walk, which never meets a fork (a branch holds no region; the compiler refuses
/// one): should a graph changed by hand have one, the branch fails.
struct InBranch;

impl AtFork for InBranch {
    fn region<'s, 'g: 's, V: Vla, R: Robot, C: Clock>(
        _: &'s mut Executor<'g, V, R, C>,
        _: usize,
        _: &'s std::sync::Mutex<Flow>,
        _: &'s mut Walker,
    ) -> impl Future<Output = Result<RegionEnd, TraceError>> + 's {
        std::future::ready(Ok(RegionEnd::Done {
            outcome: Outcome::Failed,
            elapsed: Duration::ZERO,
        }))
    }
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
    ) -> Result<RegionEnd, TraceError> {
        let g = self.graph;
        let region = &g.regions[r];
        let t0 = self.io.clock.now();
        // A resumed run: each branch's record; the region itself is recorded unless the
        // earlier run finished it.
        let mut records = match self.io.replay.as_mut().map(|rec| rec.region(&region.id)) {
            None | Some(Ok(None)) => std::collections::HashMap::new(),
            Some(Ok(Some(records))) => records,
            Some(Err(why)) => return Ok(RegionEnd::Refused(why)),
        };
        let quiet = self.io.replaying();
        let names: Vec<String> = region.branches.iter().map(|b| b.name.clone()).collect();
        self.io.emit(Event::Fork {
            t_ms: self.io.t(),
            region: region.id.clone(),
            branches: names.clone(),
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
        // The run's operator requests, routed to the branches by name.
        let (mut router, lane_ops) = Router::new(&region.id, names, io.ctl.op.is_some());
        let mut halts = Vec::new();
        let mut branches = Vec::new();
        for ((lane, b), op) in region.branches.iter().enumerate().zip(lane_ops) {
            let (tx, rx) = watch::channel(None);
            halts.push(tx);
            let mut ctl = Ctl::new(g, &io.tracer, &io.clock, Some(b.name.clone()));
            ctl.stop = Some(rx);
            ctl.op = op;
            branches.push(Executor {
                graph: g,
                vla: vlas.pop_front().expect("one model handle per branch"),
                io: Io {
                    graph: g,
                    robot: ArmRobot::new(lane, calls_tx.clone(), touch.clone()),
                    clock: io.clock.clone(),
                    tracer: io.tracer.clone(),
                    ctl,
                    branch: Some(b.name.clone()),
                    replay: records.remove(&b.name),
                    commanded: io.commanded.clone(),
                },
                inferences: 0,
                signals: signals.clone(),
            });
        }
        // The run's stop requests go to the merger (the whole robot stops) and to every branch.
        let stop_calls = calls_tx.clone();
        drop(calls_tx);
        let stop_everything = |req: &StopRequest| {
            // The robot first, then every branch.
            let _ = stop_calls.send((0, ArmCall::StopAll));
            for h in &halts {
                let _ = h.send(Some(req.clone()));
            }
        };
        // The arms hold where they are until their branch moves them.
        let start = match io.robot.observe().await {
            Ok(o) => io.measured_from(o.positions(g.robot.dof)).to_vec(),
            Err(_) => g.robot.home.clone(),
        };
        let mut global = io.ctl.stop.clone();
        let (tracer, clock) = (io.tracer.clone(), io.clock.clone());
        let ctl = &mut io.ctl;
        let merger = Merger::new(
            &mut io.robot,
            clock.clone(),
            g.robot.home.clone(),
            region.branches.iter().map(|b| b.dims.clone()).collect(),
            start,
            calls_rx,
            touch,
        );
        let mut join = Join::of(region);
        let mut walkers: Vec<Walker> = (0..n).map(|_| Walker::default()).collect();
        let mut results: Vec<Option<Result<Reached, TraceError>>> = (0..n).map(|_| None).collect();
        let mut stopped: Option<StopRequest> = None;
        let mut last_command = None;
        {
            type BranchFut<'a> = Pin<Box<dyn Future<Output = Result<Reached, TraceError>> + 'a>>;
            let mut futs: Vec<Option<BranchFut<'_>>> = branches
                .iter_mut()
                .zip(walkers.iter_mut())
                .zip(&region.branches)
                .map(|((e, wk), b)| {
                    let fut: BranchFut<'_> = Box::pin(e.walk::<InBranch>(b.entry, 1, wk, flow));
                    Some(fut)
                })
                .collect();
            let mut merger = Box::pin(merger.run());
            let mut merger_done = false;
            // Resolves with the run's stop request, if one comes.
            let mut watch_stop = Box::pin(async move { stop_now_or_next(&mut global).await });
            let mut halted = vec![false; n];
            let mut closed = false;
            std::future::poll_fn(|cx| {
                if stopped.is_none() {
                    if let Poll::Ready(req) = watch_stop.as_mut().poll(cx) {
                        stop_everything(&req);
                        stopped = Some(req);
                    }
                }
                let running: Vec<bool> = futs.iter().map(Option::is_some).collect();
                if let Some(op) = router.poll(cx, ctl, &running, stopped.is_some()) {
                    let op = StopRequest::Operator(op);
                    stop_everything(&op);
                    stopped = Some(op);
                }
                if !merger_done {
                    if let Poll::Ready(c) = merger.as_mut().poll(cx) {
                        merger_done = true;
                        last_command = c;
                    }
                }
                for k in 0..n {
                    let Some(f) = futs[k].as_mut() else { continue };
                    let Poll::Ready(out) = f.as_mut().poll(cx) else {
                        continue;
                    };
                    futs[k] = None;
                    let trace_failed = out.is_err();
                    let halt = join.ended(k, ending(&out));
                    results[k] = Some(out);
                    if stopped.is_some() {
                        continue;
                    }
                    let why = if trace_failed {
                        Some("the trace failed".to_owned())
                    } else {
                        halt.map(|h| h.to_string())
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
                    match merger.as_mut().poll(cx) {
                        Poll::Ready(c) => {
                            merger_done = true;
                            last_command = c;
                        }
                        Poll::Pending => return Poll::Pending,
                    }
                }
                Poll::Ready(())
            })
            .await;
        }
        // What the merger commanded last is where the robot is, for the stages after the region.
        if g.robot.step_from == crate::spec::StepFrom::Command {
            io.commanded = last_command;
        }
        // Copies of requests a branch never read are refused now, so that the router answers
        // every request it took.
        for b in &mut branches {
            b.io.ctl.close("the branch has ended");
        }
        std::future::poll_fn(|cx| {
            router.collect(cx);
            Poll::Ready(())
        })
        .await;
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
            };
            w.completed.extend(walkers[k].completed.iter().copied());
            if quiet {
                continue;
            }
            tracer.emit(Event::BranchFinished {
                t_ms: crate::trace::ms(clock.now()),
                branch: b.name.clone(),
                outcome,
                reason,
            })?;
        }
        if let Some(e) = first_error {
            return Err(e);
        }
        if let Some(req) = stopped {
            return Ok(RegionEnd::Stopped(req));
        }
        let outcome = join.outcome();
        if !quiet {
            tracer.emit(Event::Join {
                t_ms: crate::trace::ms(clock.now()),
                region: region.id.clone(),
                outcome: outcome.as_str().to_owned(),
                completed,
                halted,
                failed,
            })?;
        }
        Ok(RegionEnd::Done {
            outcome,
            elapsed: clock.now().saturating_sub(t0),
        })
    }
}
