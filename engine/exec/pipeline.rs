//! Pipelined inference: one inference is always in flight while the robot executes.
//!
//! The stage asks the VLA with a fresh observation, and while that request is in flight the
//! robot executes the current chunk one action at a time. Each reply is gated as it arrives:
//! *complete* stops the robot between two actions, in the middle of the chunk; *hold* leaves
//! the robot still; *continue* replaces the executing chunk with the new one, from the action
//! that matches the actions executed since its observation was taken (the rows before it
//! describe a past the robot has already lived). Then the next request goes out at once, so
//! `p` is checked every inference latency instead of once per chunk.
//!
//! Invariants: at most one request is in flight; a reply is only ever executed in the stage
//! attempt that asked for it: a request still in flight when the stage ends is dropped (a
//! `dropped` event) and its reply, if it comes, is never executed; a chunk is executed only
//! after its reply passed the gate (or was held with `hold: work`), so a low `p` moves the
//! robot only while `debounce` confirms it.

use std::future::Future;
use std::pin::Pin;
use std::task::Poll;
use std::time::Duration;

use super::{
    Clock, Event, Executor, GateDecision, Io, Outcome, Reply, Robot, Stage, StageEnd, StopRequest,
    Tally, TraceError, Vla, VlaError, accept, detect, ms, race, safety, with_timeout,
};
use crate::exec::Gate;
use crate::exec::safety::Interventions;

/// The VLA's answer to one observation, as a future that owns the observation.
async fn ask<V: Vla>(
    vla: &mut V,
    obs: super::Observation,
    prompt: &str,
) -> Result<Reply, VlaError> {
    vla.infer(&obs, prompt).await
}

/// Executes one action (`exec`) while polling the request in flight and its reply timer.
/// `None`: the reply (or its timeout) came before the action was sent, which then never is
/// (only when `may_skip`: the first action of a chunk is always executed, so that a VLA that
/// answers at once still moves the robot); a reply that comes once the action was sent is
/// kept in `slot` until the action is done, so the robot is never cut off between a command
/// and its acknowledgement.
async fn drive<E, P, T>(
    may_skip: bool,
    exec: E,
    mut pending: P,
    timer: T,
    slot: &mut Option<Arrived>,
) -> Option<E::Output>
where
    E: Future,
    P: Future<Output = Result<Reply, VlaError>> + Unpin,
    T: Future<Output = ()>,
{
    tokio::pin!(exec);
    tokio::pin!(timer);
    let mut started = false;
    std::future::poll_fn(|cx| {
        // The request first: on the simulator, the action is what moves virtual time while
        // the inference waits for it.
        if slot.is_none() {
            if let Poll::Ready(r) = Pin::new(&mut pending).poll(cx) {
                *slot = Some(Some(r));
            } else if timer.as_mut().poll(cx).is_ready() {
                *slot = Some(None);
            }
            if slot.is_some() && !started && may_skip {
                return Poll::Ready(None);
            }
        }
        started = true;
        exec.as_mut().poll(cx).map(Some)
    })
    .await
}

/// A reply (`None`: the reply timeout passed first).
type Arrived = Option<Result<Reply, VlaError>>;

/// The chunk being executed: safe rows, and how many of them were executed.
#[derive(Default)]
struct Segment {
    rows: Vec<f32>,
    next: usize,
    safety: Interventions,
}

impl Segment {
    fn remaining(&self, dof: usize) -> usize {
        (self.rows.len() / dof).saturating_sub(self.next)
    }

    /// Records the rows executed so far, if any, and empties the segment.
    fn close<R: Robot, C: Clock>(
        &mut self,
        io: &Io<'_, R, C>,
        stage: &Stage,
    ) -> Result<(), TraceError> {
        if self.next > 0 {
            let s = self.safety;
            io.emit(Event::Actions {
                branch: None,
                t_ms: io.t(),
                stage: stage.id.clone(),
                steps: self.next,
                safety: s.any().then_some(s),
            })?;
        }
        self.rows.clear();
        self.next = 0;
        self.safety = Interventions::default();
        Ok(())
    }
}

impl<V: Vla, R: Robot, C: Clock> Executor<'_, V, R, C> {
    pub(super) async fn run_stage_pipelined(
        &mut self,
        stage: &Stage,
    ) -> Result<StageEnd, TraceError> {
        let graph = self.graph;
        let dof = graph.robot.dof;
        let faults = stage.faults;
        let signal = self.signals.get(&stage.id).cloned();
        let io = &mut self.io;
        let vla = &mut self.vla;
        let mut t0 = io.clock.now();
        let mut gate = Gate::for_stage(stage);
        let guard = safety::Guardrails::new(&graph.robot, stage);
        let mut tally = Tally::default();
        let mut seg = Segment::default();
        // Rows executed in this stage attempt: a reply's chunk is aligned by it.
        let mut rows: usize = 0;
        // The last row sent to the robot: the safety rules measure the next chunk from it.
        let mut last_row: Option<Vec<f32>> = None;
        // When the request in flight was sent, and the rows executed by then.
        let mut sent = (Duration::ZERO, 0usize);
        // Records that the request in flight was dropped.
        macro_rules! dropped {
            () => {
                io.emit(Event::Dropped {
                    branch: None,
                    t_ms: io.t(),
                    stage: stage.id.clone(),
                    waited_ms: ms(io.clock.now().saturating_sub(sent.0)),
                })?
            };
        }
        // Ends the attempt; a request still in flight is dropped and recorded as such.
        macro_rules! finish {
            ($end:expr, $in_flight:expr) => {{
                let end: StageEnd = $end;
                seg.close(io, stage)?;
                if $in_flight {
                    dropped!();
                }
                return Ok(end);
            }};
        }
        // A stop request ends the attempt as above; an operator's action is carried out
        // (a pause that was resumed starts again from a fresh observation).
        macro_rules! on_stop {
            ($req:expr, $in_flight:expr, $attempt:lifetime) => {{
                let req: StopRequest = $req;
                if !matches!(req, StopRequest::Operator(_)) {
                    finish!(io.stopped(stage, req).await?, $in_flight)
                }
                seg.close(io, stage)?;
                if $in_flight {
                    dropped!();
                }
                match io.interrupted(stage, req, &mut t0, &tally).await? {
                    Some(end) => return Ok(end),
                    None => continue $attempt,
                }
            }};
        }
        'attempt: loop {
            if let Some(end) = io.checkpoint(stage, t0, &tally).await? {
                finish!(end, false);
            }
            let obs = match race(&mut io.ctl, io.robot.observe()).await {
                Err(req) => on_stop!(req, false, 'attempt),
                Ok(Ok(o)) => o,
                Ok(Err(e)) => finish!(io.robot_failed(stage, &e, t0, &tally).await?, false),
            };
            sent = (io.clock.now(), rows);
            let observed = obs.positions(dof).map(<[f32]>::to_vec);
            // The detector scores the observation this request answers.
            let scored = detect(signal.as_ref(), &obs, &stage.prompt);
            let deadline = sent.0 + faults.reply_timeout;
            let fut = ask(&mut *vla, obs, &stage.prompt);
            tokio::pin!(fut);
            let arrived: Arrived = loop {
                if seg.remaining(dof) == 0 {
                    // Nothing left to execute: the robot holds still until the reply.
                    let timer = io.clock.sleep(deadline.saturating_sub(io.clock.now()));
                    match race(&mut io.ctl, with_timeout(timer, fut.as_mut())).await {
                        Err(req) => on_stop!(req, true, 'attempt),
                        Ok(a) => break a,
                    }
                }
                // Execute one action while the request is in flight.
                let k = seg.next * dof;
                let row = &seg.rows[k..k + dof];
                let mut slot = None;
                let timer = io.clock.sleep(deadline.saturating_sub(io.clock.now()));
                let done = race(
                    &mut io.ctl,
                    drive(
                        seg.next > 0,
                        io.robot.execute(row, dof),
                        fut.as_mut(),
                        timer,
                        &mut slot,
                    ),
                )
                .await;
                match done {
                    Err(req) => {
                        // Stopped mid-row: where the robot got to is not known.
                        io.commanded = None;
                        if !matches!(req, StopRequest::Operator(_)) {
                            seg.close(io, stage)?;
                        }
                        on_stop!(req, true, 'attempt)
                    }
                    Ok(None) => {}
                    Ok(Some(Err(e))) => {
                        io.commanded = None;
                        seg.close(io, stage)?;
                        finish!(io.robot_failed(stage, &e, t0, &tally).await?, true)
                    }
                    Ok(Some(Ok(()))) => {
                        io.sent(row);
                        last_row = Some(row.to_vec());
                        seg.next += 1;
                        rows += 1;
                    }
                }
                if let Some(a) = slot {
                    break a;
                }
                // Between two actions: the stop requests and the stage's timeout. The actions
                // executed so far are recorded before the stop that ends them.
                if seg.remaining(dof) == 0 || io.ending(stage, t0) {
                    seg.close(io, stage)?;
                }
                if let Some(end) = io.checkpoint(stage, t0, &tally).await? {
                    finish!(end, true);
                }
            };
            let now = io.clock.now();
            let (mut reply, gated) = match accept(
                arrived,
                now.saturating_sub(sent.0),
                &faults,
                dof,
                signal.as_ref(),
                stage.budget.is_some(),
                scored,
            ) {
                Ok(r) => r,
                Err(e) => {
                    // The robot stops at the first fault: its chunk is abandoned.
                    seg.close(io, stage)?;
                    match io.vla_fault(stage, e, &mut t0, &mut tally).await? {
                        Some(end) => finish!(end, false),
                        None => continue,
                    }
                }
            };
            self.inferences += 1;
            let decision =
                io.inference(stage, &mut gate, &mut tally, &mut reply, &gated, t0, sent.0)?;
            match decision {
                GateDecision::Complete => {
                    seg.close(io, stage)?;
                    io.stop_robot(stage, "completion").await?;
                    finish!(tally.end(Outcome::Completed, now.saturating_sub(t0)), false);
                }
                GateDecision::Hold if stage.hold == crate::spec::Hold::Still => {
                    seg.close(io, stage)?
                }
                // `hold: work`: a hold's chunk replaces the executing one like a passing one's.
                GateDecision::Hold | GateDecision::Continue => {
                    seg.close(io, stage)?;
                    // Its first rows were meant for the time its inference took.
                    let skip = rows - sent.1;
                    let steps = stage.actions_per_chunk.min(reply.actions.horizon);
                    if skip < steps {
                        seg.rows
                            .extend_from_slice(&reply.actions.first(steps)[skip * dof..]);
                        let current: &[f32] = match &last_row {
                            Some(r) => r,
                            None => io.measured_from(observed.as_deref()),
                        };
                        seg.safety = guard.apply(current, &mut seg.rows);
                    }
                }
            }
        }
    }
}
