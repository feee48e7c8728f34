//! Operator control and stop requests: [`Ctl`] holds a lane's stop channel and operator
//! requests, [`race`] awaits any step of a stage loop against both, and the stage loop's answers
//! to them (a pause held, an action that ends the attempt, a confirmation waited for).

use super::*;

/// The stop channel and the operator's requests, which every wait of a stage loop races;
/// and what a refused or accepted request is recorded with.
pub(super) struct Ctl<'g> {
    pub(super) stop: Option<watch::Receiver<Option<StopRequest>>>,
    pub(super) op: Option<Requests>,
    /// Where the lane is, as requests see it.
    pub(super) phase: Phase,
    pub(super) graph: &'g TaskGraph,
    pub(super) tracer: Tracer,
    pub(super) branch: Option<String>,
    pub(super) now: Arc<dyn Fn() -> Duration + Send + Sync>,
    /// An action accepted while nothing could carry it out (an abort while going home): the
    /// next race returns it.
    pub(super) pending: Option<Operated>,
}

impl<'g> Ctl<'g> {
    pub(super) fn new<C: Clock>(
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

    pub(super) fn stop_requested(&self) -> Option<StopRequest> {
        self.stop.as_ref().and_then(|rx| rx.borrow().clone())
    }

    /// At the end of the run (or of a branch): every request still queued is answered and
    /// recorded, refused with `why` (nothing is left to act on), so that none goes unanswered
    /// or unrecorded.
    pub(super) fn close(&mut self, why: &str) {
        let Some(rx) = self.op.as_mut() else { return };
        let mut queued = Vec::new();
        while let Ok(r) = rx.try_recv() {
            queued.push(r);
        }
        for mut r in queued {
            self.record(&mut r, Err(why.to_owned()));
        }
    }

    /// Records the answer to a request the lane did not take to a stage loop (the region's
    /// router: refused, or an abort carried out), naming the request's own branch and stage.
    pub(super) fn record(&self, r: &mut Request, result: Result<&str, String>) {
        let (branch, stage) = (r.branch.clone(), r.stage.clone());
        let t = ms((self.now)());
        r.settle(
            &self.tracer,
            t,
            branch,
            stage,
            result.map_err(|why| (None, why)),
        );
    }

    /// Answers a request: accepted (`Some`, to be carried out) or refused, and recorded either
    /// way. A trace that fails here fails at the executor's next event.
    pub(super) fn take(&mut self, mut r: Request) -> Option<Operated> {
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
    pub(super) async fn serve<F: Future>(&mut self, phase: Phase, fut: F) -> F::Output {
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
pub(super) enum Woke<T> {
    Stop(StopRequest),
    Op(Option<Request>),
    Done(T),
}

/// The stop request already sent, or else the next one.
pub(super) async fn stop_now_or_next(
    rx: &mut Option<watch::Receiver<Option<StopRequest>>>,
) -> StopRequest {
    if let Some(req) = rx.as_mut().and_then(|rx| rx.borrow_and_update().clone()) {
        return req;
    }
    next_stop(rx).await
}

/// The next stop request; pending for ever when there is no channel or no sender left.
pub(super) async fn next_stop(
    rx: &mut Option<watch::Receiver<Option<StopRequest>>>,
) -> StopRequest {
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
pub(super) async fn next_request(rx: &mut Option<Requests>) -> Option<Request> {
    match rx {
        None => std::future::pending().await,
        Some(rx) => rx.recv().await,
    }
}

/// Awaits `fut` unless a stop request or an accepted operator action comes first; in-flight
/// requests are dropped then. Operator requests that do not fit are answered and recorded
/// without disturbing `fut`.
pub(super) async fn race<F: Future>(ctl: &mut Ctl<'_>, fut: F) -> Result<F::Output, StopRequest> {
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

/// What the operator's answer to a confirmation leads to.
pub(super) enum Answer {
    /// Confirmed (or no operator, `proceed`): on as decided.
    Go,
    /// An action other than confirm: carried out as from the stage.
    Op(Operated),
    /// A stop request while waiting.
    Stopped(StopRequest),
    /// No operator: the run ends.
    Over(RunOutcome, String),
}

impl<R: Robot, C: Clock> Io<'_, R, C> {
    /// Stops the robot for a stop request; the caller decides about home.
    pub(super) async fn stopped(
        &mut self,
        stage: &Stage,
        req: StopRequest,
    ) -> Result<StageEnd, TraceError> {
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
    pub(super) async fn interrupted(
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
    pub(super) async fn confirm(
        &mut self,
        stage: &Stage,
        c: &crate::compile::Confirmation,
        rule: Option<&str>,
    ) -> Result<Answer, TraceError> {
        use crate::spec::IfNoOperator;
        // A resumed run replays the answers the earlier run was given.
        if let Some(answer) = self.replay.as_mut().and_then(replay::Record::answer) {
            return Ok(answer);
        }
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
}
