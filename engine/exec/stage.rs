//! The synchronous stage loop (observe, infer, gate, execute) and the steps every stage loop
//! shares through [`Io`]: stopping and homing the robot, faults, checkpoints, and recording an
//! inference.

use super::*;

/// The robot, the clock, the trace and the stop channel.
pub(super) struct Io<'g, R, C> {
    pub(super) graph: &'g TaskGraph,
    pub(super) robot: R,
    pub(super) clock: C,
    pub(super) tracer: Tracer,
    /// The stop channel and the operator's requests.
    pub(super) ctl: Ctl<'g>,
    /// The branch of a parallel region this stage loop runs, which tags its events.
    pub(super) branch: Option<String>,
    /// A resumed run's record of this walk: while it lasts, nothing is recorded or moved.
    pub(super) replay: Option<replay::Record>,
    /// The last row sent to the robot (the home pose after a homing), where it is known: what
    /// the safety rules measure from with `robot.step_from: command`.
    pub(super) commanded: Option<Vec<f32>>,
}

/// How one stage attempt ended.
pub(super) enum StageEnd {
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

impl<'g, V: Vla, R: Robot, C: Clock> Executor<'g, V, R, C> {
    pub(super) async fn run_stage(&mut self, stage: &Stage) -> Result<StageEnd, TraceError> {
        match stage.inference {
            Inference::Synchronous => self.run_stage_synchronous(stage).await,
            Inference::Pipelined => self.run_stage_pipelined(stage).await,
        }
    }

    /// Observe, infer, gate, execute the chunk's first `actions_per_chunk` actions, repeat.
    pub(super) async fn run_stage_synchronous(
        &mut self,
        stage: &Stage,
    ) -> Result<StageEnd, TraceError> {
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
                GateDecision::Hold if stage.hold == crate::spec::Hold::Still => {}
                // `hold: work`: a hold's chunk is executed like a passing one's.
                GateDecision::Hold | GateDecision::Continue => {
                    let steps = stage.actions_per_chunk.min(reply.actions.horizon);
                    command.clear();
                    command.extend_from_slice(reply.actions.first(steps));
                    // The rules measure from the observed state (or the last command); without
                    // a usable one, from home.
                    let current = self.io.measured_from(obs.positions(dof));
                    let interventions = guard.apply(current, &mut command);
                    let executed =
                        race(&mut self.io.ctl, self.io.robot.execute(&command, dof)).await;
                    match executed {
                        Err(req) => {
                            // Stopped mid-chunk: where the robot got to is not known.
                            self.io.commanded = None;
                            match self.io.interrupted(stage, req, &mut t0, &tally).await? {
                                Some(end) => return Ok(end),
                                None => continue,
                            }
                        }
                        Ok(Err(e)) => {
                            self.io.commanded = None;
                            return self.io.robot_failed(stage, &e, t0, &tally).await;
                        }
                        Ok(Ok(())) => {
                            if let Some(row) = command.rchunks_exact(dof).next() {
                                self.io.sent(row);
                            }
                        }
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

/// What a stage attempt has counted so far.
#[derive(Debug, Default, Clone)]
pub(super) struct Tally {
    pub(super) inferences: u32,
    pub(super) last_p: Option<f64>,
    /// Named outputs of the last valid reply.
    pub(super) outputs: BTreeMap<String, f64>,
    /// VLA faults in a row; the robot was stopped at the first of them.
    pub(super) streak: u32,
}

impl Tally {
    pub(super) fn end(&self, outcome: Outcome, elapsed: Duration) -> StageEnd {
        StageEnd::Done {
            outcome,
            tally: self.clone(),
            elapsed,
        }
    }
}

impl<R: Robot, C: Clock> Io<'_, R, C> {
    pub(super) fn t(&self) -> f64 {
        ms(self.clock.now())
    }

    pub(super) fn emit(&self, mut e: Event) -> Result<(), TraceError> {
        if self.replaying() {
            return Ok(());
        }
        e.set_branch(self.branch.as_deref());
        self.tracer.emit(e)
    }

    /// Whether this walk is still replaying an earlier run's record.
    pub(super) fn replaying(&self) -> bool {
        self.replay.as_ref().is_some_and(|r| !r.live())
    }

    pub(super) fn stop_requested(&self) -> Option<StopRequest> {
        self.ctl.stop_requested()
    }

    /// The positions the safety rules measure a chunk from: the last command with
    /// `robot.step_from: command` where it is known, else the observed ones, else home.
    pub(super) fn measured_from<'a>(&'a self, observed: Option<&'a [f32]>) -> &'a [f32] {
        match (&self.commanded, observed) {
            (Some(c), _) if self.graph.robot.step_from == StepFrom::Command => c,
            (_, Some(o)) => o,
            _ => &self.graph.robot.home,
        }
    }

    /// The robot executed `row` last (kept only where the rules measure from commands).
    pub(super) fn sent(&mut self, row: &[f32]) {
        if self.graph.robot.step_from == StepFrom::Command {
            match &mut self.commanded {
                Some(c) => c.copy_from_slice(row),
                None => self.commanded = Some(row.to_vec()),
            }
        }
    }

    pub(super) async fn stop_robot(
        &mut self,
        stage: &Stage,
        reason: &str,
    ) -> Result<(), TraceError> {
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
    pub(super) async fn go_home(&mut self, stage: &Stage) -> Result<bool, TraceError> {
        let t0 = self.clock.now();
        let homing = Phase::Homing(stage.id.clone());
        match self
            .ctl
            .serve(homing, self.robot.home(&self.graph.robot.home))
            .await
        {
            Ok(()) => {
                let g = self.graph;
                self.sent(&g.robot.home);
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
                self.commanded = None;
                self.fault_robot(stage, &e)?;
                Ok(false)
            }
        }
    }

    /// The task's `end` motion after its last stage, in place of its home (`Finish`); `false`
    /// if the robot could not get there.
    pub(super) async fn finish(&mut self, stage: &Stage) -> Result<bool, TraceError> {
        let g = self.graph;
        let t0 = self.clock.now();
        let motion = match &g.finish {
            Finish::Home => return self.go_home(stage).await,
            Finish::Stay => "stay",
            Finish::Pose(pose) => {
                let homing = Phase::Homing(stage.id.clone());
                if let Err(e) = self.ctl.serve(homing, self.robot.home(pose)).await {
                    self.commanded = None;
                    self.fault_robot(stage, &e)?;
                    return Ok(false);
                }
                self.sent(pose);
                "pose"
            }
        };
        let now = self.clock.now();
        self.emit(Event::Finish {
            t_ms: ms(now),
            stage: stage.id.clone(),
            motion: motion.into(),
            duration_ms: ms(now.saturating_sub(t0)),
        })?;
        Ok(true)
    }

    pub(super) fn fault_robot(&self, stage: &Stage, e: &RobotError) -> Result<(), TraceError> {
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

    /// Whether a stop request or the stage's timeout will end the stage at the next checkpoint.
    pub(super) fn ending(&self, stage: &Stage, t0: Duration) -> bool {
        let elapsed = self.clock.now().saturating_sub(t0);
        self.stop_requested().is_some()
            || elapsed >= stage.timeout
            || stage.budget.is_some_and(|b| elapsed >= b)
    }

    /// Between two steps of a stage: a stop request, the stage's time budget or its timeout
    /// ends it.
    pub(super) async fn checkpoint(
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
    pub(super) async fn robot_failed(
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
    pub(super) async fn vla_fault(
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
    pub(super) fn inference(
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
