//! The walk over the stage graph: stage after stage, a region awaited at its fork, and
//! [`Executor::leave`], the one way out of a node (its confirmations, the edges followed, what
//! the walk counts, the `transition`). [`Flow`] holds the run's counters the guards read.

use super::*;

/// How a stage's end was decided, for the transition that follows.
#[derive(Clone, Copy, PartialEq, Eq)]
pub(super) enum By {
    /// The stage's own gate, timeout or fault.
    Stage,
    /// The operator's `done` (or a confirmation's `done`): completed, reason `operator`.
    Done,
    /// The operator's `skip`: on as after a completion, the stage left undone.
    Skip,
}

/// How a node is left.
pub(super) enum Way {
    /// By the graph's edges; `By` says who decided how the node ended.
    Edges(By),
    /// By the operator's redo, goto or abort.
    Operator(Operated),
}

/// Where the walk goes after leaving a node.
pub(super) enum Next {
    /// To this node, as this attempt.
    Go(NodeIndex, u32),
    End(Reached),
}

impl<'g, V: Vla, R: Robot, C: Clock> Executor<'g, V, R, C> {
    pub(super) async fn run_inner(&mut self, mut info: RunInfo) -> Result<RunResult, ExecError> {
        let g = self.graph;
        let replay = info.replay.take();
        self.io.emit(run_started(g, info))?;
        // A resumed run walks from the start like any other, replaying the earlier run's
        // decisions until it reaches where that run stopped.
        self.io.replay = replay.map(replay::Replay::into_record);
        let flow = std::sync::Mutex::new(Flow::default());
        // A task that starts with a junction (an any-order group) decides its first stage
        // from the start, before any reply.
        let origin = g.origin();
        let tally = Tally::default();
        let at = Ended {
            node: g.start,
            stage: &origin,
            outcome: Outcome::Completed,
            attempt: 1,
            tally: &tally,
            elapsed: Duration::ZERO,
        };
        let node = match lock(&flow).follow(g, &self.io, &at)? {
            Some(walk) => walk.to,
            None => g.entry(),
        };
        let mut w = Walker::default();
        let walked = self.walk::<region::Regions>(node, 1, &mut w, &flow).await;
        // The end is recorded whatever the replay reached.
        self.io.replay = None;
        let (outcome, reason) = match walked? {
            Reached::Over(o, why) => (o, why),
            // Only a branch is halted.
            Reached::Halted(why) => (RunOutcome::Interrupted, Some(why)),
        };
        let completed = w.completed.len();
        self.io.ctl.close("the run has ended");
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

    /// Runs stages from `node` until the walk reaches an end: the task's end or abort, or, in
    /// a branch, its join. At a parallel region's fork it runs the region (as `F` says: the
    /// run's walk does, a branch's never meets one) and goes on from its join.
    pub(super) async fn walk<F: region::AtFork>(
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
                &Node::Fork(r) => {
                    let (outcome, elapsed) = match F::region(self, r, flow, w).await? {
                        region::RegionEnd::Done { outcome, elapsed } => (outcome, elapsed),
                        region::RegionEnd::Stopped(req) => return Ok(stopped_region(req)),
                        region::RegionEnd::Refused(why) => {
                            return Ok(Reached::Over(RunOutcome::Aborted, Some(why)));
                        }
                    };
                    // On from the join, as from a stage that ended so.
                    let stage = g.region_stage(r);
                    let ended = Ended {
                        node: g.regions[r].join,
                        stage: &stage,
                        outcome,
                        attempt: 1,
                        tally: &Tally::default(),
                        elapsed,
                    };
                    match self.leave(&ended, Way::Edges(By::Stage), w, flow).await? {
                        Next::Go(to, a) => (node, attempt) = (to, a),
                        Next::End(reached) => return Ok(reached),
                    }
                    continue;
                }
                Node::Start | Node::Junction(_) => {
                    unreachable!("the walk below passes junctions and never returns to the start")
                }
            };
            w.attempts.insert(node, attempt);
            let replayed = match self.io.replay.as_mut().map(|r| r.stage(&stage.id, attempt)) {
                None | Some(Ok(None)) => None,
                Some(Ok(Some(replay::Replayed::Halted(why)))) => return Ok(Reached::Halted(why)),
                Some(Ok(Some(replay::Replayed::End(end)))) => Some(end),
                Some(Err(why)) => return Ok(Reached::Over(RunOutcome::Aborted, Some(why))),
            };
            let (end, homed) = match replayed {
                // The earlier run's attempt, which ended with the robot home.
                Some(end) => (end, true),
                None => match self.run_stage_live(node, stage, attempt, flow).await? {
                    Ok(ended) => ended,
                    Err(reached) => return Ok(reached),
                },
            };
            let none = Tally::default();
            let (outcome, tally, elapsed, way) = match &end {
                // An abort that reached a branch through its stop channel.
                StageEnd::Stopped(StopRequest::Operator(op)) => (
                    Outcome::Failed,
                    &none,
                    Duration::ZERO,
                    Way::Operator(op.clone()),
                ),
                StageEnd::Stopped(_) => unreachable!("a live stage's stop ended the walk"),
                StageEnd::Operated { op, tally, elapsed } => {
                    let way = match op.action {
                        Action::Done => Way::Edges(By::Done),
                        Action::Skip => Way::Edges(By::Skip),
                        _ => Way::Operator(op.clone()),
                    };
                    (Outcome::Completed, tally, *elapsed, way)
                }
                StageEnd::Done {
                    outcome,
                    tally,
                    elapsed,
                } => (*outcome, tally, *elapsed, Way::Edges(By::Stage)),
            };
            // The operator's redo, goto or abort goes on from wherever the robot got to.
            if !homed && matches!(way, Way::Edges(_)) {
                return Ok(Reached::Over(
                    RunOutcome::Aborted,
                    Some(format!("robot could not go home after {}", stage.id)),
                ));
            }
            let ended = Ended {
                node,
                stage,
                outcome,
                attempt,
                tally,
                elapsed,
            };
            match self.leave(&ended, way, w, flow).await? {
                Next::Go(to, a) => (node, attempt) = (to, a),
                Next::End(reached) => return Ok(reached),
            }
        }
    }

    /// Runs one stage attempt on the robot and sends it home (or, where it ends the task, as
    /// the task's `end` says): how it ended and whether the robot got there, or (`Err`) how a
    /// stop request ended the walk.
    async fn run_stage_live(
        &mut self,
        node: NodeIndex,
        stage: &Stage,
        attempt: u32,
        flow: &std::sync::Mutex<Flow>,
    ) -> Result<Result<(StageEnd, bool), Reached>, TraceError> {
        let g = self.graph;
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
        match &end {
            // An abort that reached a branch through its stop channel leaves as the operator
            // said, from home.
            StageEnd::Stopped(StopRequest::Operator(_)) => {}
            StageEnd::Stopped(req) => {
                return Ok(Err(self.stopped_walk(stage, req.clone(), true).await?));
            }
            _ => {}
        }
        let homed = if self.ends_task(node, stage, attempt, &end, flow) {
            self.io.finish(stage).await?
        } else {
            self.io.go_home(stage).await?
        };
        Ok(Ok((end, homed)))
    }

    /// Whether leaving the stage as it ended leads to the task's end, where the task's `end`
    /// motion replaces its home: a completion (the operator's `done` or `skip` too) outside a
    /// region, that neither the stage nor the rule taken asks the operator to confirm (a
    /// confirmation waits with the robot home). The edges are followed as `leave` will follow
    /// them, without counting or recording anything, so both find the same way.
    fn ends_task(
        &self,
        node: NodeIndex,
        stage: &Stage,
        attempt: u32,
        end: &StageEnd,
        flow: &std::sync::Mutex<Flow>,
    ) -> bool {
        let g = self.graph;
        if g.finish == Finish::Home || self.io.branch.is_some() || stage.confirm.is_some() {
            return false;
        }
        let (tally, elapsed) = match end {
            StageEnd::Done {
                outcome: Outcome::Completed,
                tally,
                elapsed,
            } => (tally, *elapsed),
            StageEnd::Operated { op, tally, elapsed }
                if matches!(op.action, Action::Done | Action::Skip) =>
            {
                (tally, *elapsed)
            }
            _ => return false,
        };
        let ended = Ended {
            node,
            stage,
            outcome: Outcome::Completed,
            attempt,
            tally,
            elapsed,
        };
        let mut scratch = lock(flow).clone();
        matches!(
            scratch.walk_edges(g, &ended, &mut |_| Ok(())),
            Ok(Some(Walk { to, confirm: None, .. })) if to == g.end
        )
    }

    /// The one way out of a node, whatever decided it (the node's own end, the operator, a
    /// region's join): the confirmations it asks for, the edges it follows, what the walk
    /// counts, and the `transition` that says where it went. The robot is home.
    pub(super) async fn leave(
        &mut self,
        e: &Ended<'_>,
        mut way: Way,
        w: &mut Walker,
        flow: &std::sync::Mutex<Flow>,
    ) -> Result<Next, TraceError> {
        let (g, stage) = (self.graph, e.stage);
        // A completion the operator must confirm (not one the operator declared).
        if let (Outcome::Completed, Way::Edges(By::Stage), Some(c)) =
            (e.outcome, &way, stage.confirm)
        {
            match self.io.confirm(stage, &c, None).await? {
                Answer::Go => {}
                Answer::Op(op) if op.action == Action::Skip => way = Way::Edges(By::Skip),
                Answer::Op(op) => way = Way::Operator(op),
                Answer::Stopped(req) => {
                    return Ok(Next::End(self.stopped_walk(stage, req, false).await?));
                }
                Answer::Over(o, why) => return Ok(Next::End(Reached::Over(o, Some(why)))),
            }
        }
        let mut by = match way {
            Way::Operator(op) => return self.io.operator_exit(e, op, w),
            Way::Edges(by) => by,
        };
        let Some(walk) = lock(flow).follow(g, &self.io, e)? else {
            return Ok(Next::End(Reached::Over(
                RunOutcome::Aborted,
                Some(format!("{} in {}", e.outcome.as_str(), stage.id)),
            )));
        };
        // A rule whose choice the operator must confirm.
        if let (By::Stage, Some(c)) = (by, &walk.confirm) {
            match self.io.confirm(stage, c, walk.rule.as_deref()).await? {
                Answer::Go => {}
                Answer::Op(op) if op.action == Action::Skip => by = By::Skip,
                Answer::Op(op) => return self.io.operator_exit(e, op, w),
                Answer::Stopped(req) => {
                    return Ok(Next::End(self.stopped_walk(stage, req, false).await?));
                }
                Answer::Over(o, why) => return Ok(Next::End(Reached::Over(o, Some(why)))),
            }
        }
        // What the walk counts is the task's own stages (a region's stages count in their
        // branches).
        if matches!(g.graph[e.node], Node::Stage(_)) {
            if e.outcome == Outcome::Completed && by != By::Skip {
                if stage.recovers.is_none() {
                    w.completed.insert(e.node);
                }
                w.skipped.retain(|(id, _)| *id != stage.id);
            } else if walk.to != e.node || by == By::Skip {
                // Left again after a loop back: the latest way it ended counts.
                let how = if by == By::Skip {
                    "skipped by the operator"
                } else {
                    e.outcome.as_str()
                };
                match w.skipped.iter_mut().find(|(id, _)| *id == stage.id) {
                    Some(entry) => entry.1 = how,
                    None => w.skipped.push((stage.id.clone(), how)),
                }
            }
        }
        let reason = match by {
            By::Stage => walk.reason,
            // Handed over: the operator declared the stage done.
            By::Done => "operator".into(),
            By::Skip => "skipped".into(),
        };
        self.io.cross(e, walk.to, walk.again, reason, walk.rule, w)
    }

    /// How a walk ends on a stop request; `home`: the robot has not gone home yet.
    pub(super) async fn stopped_walk(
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
            // Only an abort reaches a stage as a stop request.
            StopRequest::Operator(op) => {
                if home {
                    self.io.go_home(stage).await?;
                }
                Ok(operator_abort(&op))
            }
        }
    }
}

/// What one walk over the graph counted: the run's sequence, or one branch of a region.
#[derive(Default)]
pub(super) struct Walker {
    /// The task's own stages completed at least once (a recovery's do not count: a run need
    /// not use them; a stage done again after a loop back counts once).
    pub(super) completed: std::collections::BTreeSet<NodeIndex>,
    /// The attempt each node last started with: what retries and recoveries count on.
    pub(super) attempts: HashMap<NodeIndex, u32>,
    /// Stages left without completing and not completed since: the walk reaches its end but
    /// does not succeed.
    pub(super) skipped: Vec<(String, &'static str)>,
    pub(super) abort_rule: Option<String>,
}

/// Where a walk stopped.
pub(super) enum Reached {
    /// The end, an abort, or a stop request: how the walk ends.
    Over(RunOutcome, Option<String>),
    /// A branch was halted; its arm went home.
    Halted(String),
}

/// How the run ends when a stop request ended a region (every arm was stopped).
pub(super) fn stopped_region(req: StopRequest) -> Reached {
    match req {
        StopRequest::Estop(_) => Reached::Over(RunOutcome::Aborted, Some("estop".into())),
        StopRequest::Interrupt(why) | StopRequest::Halt(why) => {
            Reached::Over(RunOutcome::Interrupted, Some(why))
        }
        StopRequest::Operator(op) => operator_abort(&op),
    }
}

pub(super) fn operator_abort(op: &Operated) -> Reached {
    Reached::Over(
        RunOutcome::Aborted,
        Some(format!("operator abort ({})", op.origin)),
    )
}

/// The run's counters, shared by the branches of a region (edge bounds hold per run).
pub(super) fn lock(flow: &std::sync::Mutex<Flow>) -> std::sync::MutexGuard<'_, Flow> {
    flow.lock().unwrap_or_else(|p| p.into_inner())
}

/// How the node that just ended ended: what the guards after it read.
pub(super) struct Ended<'s> {
    /// The node whose edges lead on: a stage, or a region's join.
    pub(super) node: NodeIndex,
    /// The stage the events name (for a region, [`TaskGraph::region_stage`]).
    pub(super) stage: &'s Stage,
    pub(super) outcome: Outcome,
    pub(super) attempt: u32,
    pub(super) tally: &'s Tally,
    pub(super) elapsed: Duration,
}

/// Where a walk over the graph's edges led.
pub(super) struct Walk {
    /// A stage, the end or the abort node.
    pub(super) to: NodeIndex,
    /// Whether the target runs again as a further attempt.
    pub(super) again: bool,
    /// The `reason` of the first edge taken.
    pub(super) reason: String,
    /// The first rule that chose the way, if any.
    pub(super) rule: Option<String>,
    /// The operator's confirmation a rule taken asks for.
    pub(super) confirm: Option<crate::compile::Confirmation>,
}

/// The run's counters the graph's guards depend on.
#[derive(Default, Clone)]
pub(super) struct Flow {
    /// How often each edge was taken (bounded edges stop firing at their bound).
    pub(super) taken: HashMap<EdgeIndex, u32>,
    /// When each node was last left, as a step count that grows with every edge taken.
    pub(super) left: HashMap<NodeIndex, u64>,
    pub(super) step: u64,
}

impl Flow {
    /// Follows edges from `from`, through junctions, to the next stage or an end, recording
    /// each decision consulted. `None`: no edge fired.
    pub(super) fn follow<R: Robot, C: Clock>(
        &mut self,
        g: &TaskGraph,
        io: &Io<'_, R, C>,
        e: &Ended<'_>,
    ) -> Result<Option<Walk>, TraceError> {
        self.walk_edges(g, e, &mut |mut d| {
            if let Event::Decision { t_ms, .. } = &mut d {
                *t_ms = io.t();
            }
            io.emit(d)
        })
    }

    /// [`Flow::follow`], handing each decision to `decided` (which stamps its time).
    fn walk_edges(
        &mut self,
        g: &TaskGraph,
        e: &Ended<'_>,
        decided: &mut dyn FnMut(Event) -> Result<(), TraceError>,
    ) -> Result<Option<Walk>, TraceError> {
        let mut at = e.node;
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
                decided(Event::Decision {
                    branch: None,
                    t_ms: 0.0,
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

impl<R: Robot, C: Clock> Io<'_, R, C> {
    /// The last of leaving a node: records the `transition` to `to` and says which attempt
    /// of it runs (`again`: one more than its last; else the first).
    pub(super) fn cross(
        &self,
        e: &Ended<'_>,
        to: NodeIndex,
        again: bool,
        reason: String,
        rule: Option<String>,
        w: &mut Walker,
    ) -> Result<Next, TraceError> {
        if matches!(self.graph.graph[to], Node::Abort) {
            w.abort_rule.clone_from(&rule);
        }
        self.emit(Event::Transition {
            t_ms: self.t(),
            from: e.stage.id.clone(),
            to: self.graph.name(to),
            branch: None,
            reason,
            inferences: e.tally.inferences,
            duration_ms: ms(e.elapsed),
            rule,
        })?;
        let attempt = match again {
            false => 1,
            true if to == e.node => e.attempt + 1,
            true => w.attempts.get(&to).copied().unwrap_or(0) + 1,
        };
        Ok(Next::Go(to, attempt))
    }

    /// Leaving a node as the operator said: an abort ends the walk; a redo runs the node
    /// again (a region from its fork), a goto runs the stage named.
    pub(super) fn operator_exit(
        &self,
        e: &Ended<'_>,
        op: Operated,
        w: &mut Walker,
    ) -> Result<Next, TraceError> {
        let g = self.graph;
        let (to, reason) = match &op.action {
            Action::Abort => return Ok(Next::End(operator_abort(&op))),
            Action::Goto(t) => (g.node_by_id(t).unwrap_or(e.node), "goto"),
            // Redo, and a confirmation's reject.
            _ => match g.graph[e.node] {
                Node::Join(r) => (g.regions[r].fork, "redo"),
                _ => (e.node, "redo"),
            },
        };
        self.cross(e, to, true, reason.into(), None, w)
    }
}
