//! A run's summary, computed from its events alone: the table `seqrun run` prints at the end,
//! and the ground-truth checks (packing order, sequence errors) when the trace has truth.

use super::{Event, RunOutcome};

#[derive(Debug, Clone, PartialEq)]
pub struct StageRow {
    pub stage: String,
    pub prompt: String,
    pub attempts: u32,
    pub inferences: u32,
    pub duration_ms: f64,
    /// Why the stage ended (`completion`, `timeout`, `failure`); `None` if the run ended in it.
    pub reason: Option<String>,
    /// Whether the stage's work was truly done when it was left (simulator ground truth).
    pub truly_done: Option<bool>,
    /// What the safety rules changed in the stage's actions.
    pub safety: crate::exec::safety::Interventions,
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct Summary {
    pub task: String,
    pub stages: Vec<StageRow>,
    pub outcome: Option<RunOutcome>,
    pub reason: Option<String>,
    pub inferences: u64,
    pub t_ms: f64,
    /// Stages whose work truly completed, in the order it did (ground truth).
    pub packed: Vec<String>,
    /// Stages left by a *completion* transition before their work was done: sequence errors.
    pub sequence_errors: Vec<String>,
    /// Stages left, for any reason, before their work was done (ground truth).
    pub left_undone: Vec<String>,
    pub faults: u32,
    /// Replies that came after their request timed out (ignored).
    pub late_replies: u32,
}

/// `reply.sim.done` of an inference, when the simulator put its ground truth there.
fn truth_done(reply: &serde_json::Map<String, serde_json::Value>) -> Option<bool> {
    reply.get("sim")?.get("done")?.as_bool()
}

impl Summary {
    pub fn from_events(events: &[Event]) -> Summary {
        let mut s = Summary::default();
        let mut last_done: Option<bool> = None;
        for ev in events {
            match ev {
                Event::RunStarted { task, .. } => s.task = task.clone(),
                Event::StageStarted {
                    stage,
                    prompt,
                    attempt,
                    ..
                } => {
                    last_done = None;
                    match s.stages.iter_mut().find(|r| &r.stage == stage) {
                        Some(row) => {
                            row.attempts = *attempt;
                            row.reason = None;
                        }
                        None => s.stages.push(StageRow {
                            stage: stage.clone(),
                            prompt: prompt.clone(),
                            attempts: *attempt,
                            inferences: 0,
                            duration_ms: 0.0,
                            reason: None,
                            truly_done: None,
                            safety: Default::default(),
                        }),
                    }
                }
                Event::Inference { stage, reply, .. } => {
                    s.inferences += 1;
                    last_done = truth_done(reply).or(last_done);
                    if let Some(row) = s.stages.iter_mut().find(|r| &r.stage == stage) {
                        row.inferences += 1;
                    }
                }
                Event::Transition {
                    from,
                    reason,
                    duration_ms,
                    ..
                } => {
                    if let Some(row) = s.stages.iter_mut().find(|r| &r.stage == from) {
                        row.duration_ms += duration_ms;
                        row.reason = Some(reason.clone());
                        row.truly_done = last_done;
                        if reason == "completion" && last_done == Some(false) {
                            s.sequence_errors.push(from.clone());
                        }
                    }
                }
                Event::Fault { .. } => s.faults += 1,
                Event::LateReply { .. } => s.late_replies += 1,
                Event::Hold { .. } => {}
                Event::Truth { stage, what, .. } => match what.as_str() {
                    "complete" => s.packed.push(stage.clone()),
                    "left_undone" => s.left_undone.push(stage.clone()),
                    _ => {}
                },
                Event::RunFinished {
                    t_ms,
                    outcome,
                    reason,
                    ..
                } => {
                    s.outcome = Some(*outcome);
                    s.reason = reason.clone();
                    s.t_ms = *t_ms;
                }
                Event::Actions {
                    stage,
                    safety: Some(i),
                    ..
                } => {
                    if let Some(row) = s.stages.iter_mut().find(|r| &r.stage == stage) {
                        row.safety.add(i);
                    }
                }
                Event::Actions { .. }
                | Event::Stop { .. }
                | Event::Dropped { .. }
                | Event::Home { .. } => {}
            }
        }
        s
    }

    /// Ids of the stages that ended by completion, in order.
    pub fn completed(&self) -> Vec<&str> {
        self.stages
            .iter()
            .filter(|r| r.reason.as_deref() == Some("completion"))
            .map(|r| r.stage.as_str())
            .collect()
    }
}
