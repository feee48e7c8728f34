//! A run's summary, computed from its events alone: the table `seqrun run` prints at the end,
//! and the ground-truth checks (packing order, sequence errors) when the trace has truth.

use std::collections::BTreeMap;

use crate::compile::Outcome;
use crate::compile::guard::cond_holds;
use crate::trace::{Event, RunOutcome};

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
    pub safety: crate::trace::Interventions,
    /// The branch of a parallel region it ran in.
    pub branch: Option<String>,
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
    /// Control-flow decisions taken (`next` rules that held, any-order choices).
    pub decisions: u32,
    /// Decisions taken on named outputs that ground truth would have taken otherwise: the
    /// rule (or selection) and the stage whose reply it read, as `rule@stage`.
    pub wrong_decisions: Vec<String>,
    /// Decisions the ground truth could judge (the reply carried true outputs).
    pub judged_decisions: u32,
    /// Items that slipped, items a recovery put back, stages prompted while blocked (truth).
    pub dropped: Vec<String>,
    pub recovered: Vec<String>,
    pub prompted_blocked: Vec<String>,
    /// Operator requests carried out, and refused.
    pub operator_actions: u32,
    pub operator_refused: u32,
    /// Confirmations no operator answered in time.
    pub unanswered_confirmations: u32,
}

/// `reply.sim.outputs` of an inference: the true values of its named outputs.
fn truth_outputs(
    reply: &serde_json::Map<String, serde_json::Value>,
) -> Option<BTreeMap<String, f64>> {
    let map = reply.get("sim")?.get("outputs")?.as_object()?;
    Some(
        map.iter()
            .filter_map(|(k, v)| Some((k.clone(), v.as_f64()?)))
            .collect(),
    )
}

/// Whether ground truth would have decided as this decision did; `None` when it cannot say.
fn judge(
    values: &serde_json::Value,
    when: Option<&serde_json::Value>,
    held: bool,
    truth: &BTreeMap<String, f64>,
) -> Option<bool> {
    if let Some(scores) = values.get("scores").and_then(|s| s.as_object()) {
        // An any-order choice by state: right when the chosen member is truly among the best.
        let chosen = values.get("chosen")?.as_str()?;
        let best = scores
            .keys()
            .filter_map(|k| truth.get(k))
            .copied()
            .fold(f64::NEG_INFINITY, f64::max);
        return Some(truth.get(chosen).is_some_and(|&v| v == best));
    }
    let cond: crate::spec::Cond = serde_json::from_value(when?.clone()).ok()?;
    let obj = values.as_object()?;
    if !obj.keys().any(|k| truth.contains_key(k)) {
        return None;
    }
    let outcome = obj
        .get("outcome")
        .and_then(|o| o.as_str())
        .and_then(Outcome::parse)
        .unwrap_or(Outcome::Completed);
    let attempt = obj
        .get("attempt")
        .and_then(|a| a.as_u64())
        .map_or(1, |a| a as u32);
    Some(cond_holds(&cond, outcome, attempt, truth) == held)
}

impl Summary {
    pub fn from_events(events: &[Event]) -> Summary {
        let mut s = Summary::default();
        // Per stage: whether the simulator said its work was done at the last reply (branches
        // of a parallel region interleave their events).
        let mut last_dones: BTreeMap<String, Option<bool>> = BTreeMap::new();
        let mut last_truth: BTreeMap<String, BTreeMap<String, f64>> = BTreeMap::new();
        // Stages whose work the simulator saw done: the last reply may predate it (a chunk
        // executed after it, or a pipelined reply about an earlier moment).
        let mut truly_complete: std::collections::BTreeSet<String> = Default::default();
        for ev in events {
            match ev {
                Event::RunStarted { task, .. } => s.task = task.clone(),
                Event::StageStarted {
                    stage,
                    prompt,
                    attempt,
                    branch,
                    ..
                } => {
                    last_dones.insert(stage.clone(), None);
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
                            branch: branch.clone(),
                        }),
                    }
                }
                Event::Inference { stage, reply, .. } => {
                    s.inferences += 1;
                    let last_done = last_dones.entry(stage.clone()).or_default();
                    *last_done = crate::trace::sim_done(reply).or(*last_done);
                    match truth_outputs(reply) {
                        Some(t) => last_truth.insert(stage.clone(), t),
                        None => last_truth.remove(stage),
                    };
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
                        let last_done = last_dones.get(from).copied().flatten();
                        let done = last_done.map(|d| d || truly_complete.contains(from));
                        row.truly_done = done;
                        let last_done = done;
                        if reason == "completion" && last_done == Some(false) {
                            s.sequence_errors.push(from.clone());
                        }
                    }
                }
                Event::Fault { .. } => s.faults += 1,
                Event::LateReply { .. } => s.late_replies += 1,
                Event::Hold { .. } => {}
                Event::Truth { stage, what, .. } => match what.as_str() {
                    "complete" => {
                        truly_complete.insert(stage.clone());
                        s.packed.push(stage.clone());
                    }
                    "left_undone" => s.left_undone.push(stage.clone()),
                    "dropped" => s.dropped.push(stage.clone()),
                    "recovered" => s.recovered.push(stage.clone()),
                    "blocked" => s.prompted_blocked.push(stage.clone()),
                    _ => {}
                },
                Event::Decision {
                    stage,
                    rule,
                    held,
                    values,
                    when,
                    to,
                    ..
                } => {
                    if to.is_some() {
                        s.decisions += 1;
                    }
                    let truth = last_truth.get(stage);
                    if let Some(right) = truth.and_then(|t| judge(values, when.as_ref(), *held, t))
                    {
                        s.judged_decisions += 1;
                        if !right {
                            s.wrong_decisions.push(format!("{rule}@{stage}"));
                        }
                    }
                }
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
                Event::Operator { accepted, .. } => {
                    if *accepted {
                        s.operator_actions += 1;
                    } else {
                        s.operator_refused += 1;
                    }
                }
                Event::NoOperator { .. } => s.unanswered_confirmations += 1,
                Event::Halted { stage, .. } => {
                    if let Some(row) = s.stages.iter_mut().find(|r| &r.stage == stage) {
                        row.reason = Some("halted".into());
                    }
                }
                Event::Actions { .. }
                | Event::Stop { .. }
                | Event::Dropped { .. }
                | Event::Home { .. }
                | Event::Finish { .. }
                | Event::Fork { .. }
                | Event::BranchFinished { .. }
                | Event::Join { .. }
                | Event::Confirmation { .. } => {}
            }
        }
        s
    }

    /// Ids of the stages that ended by completion (or that the operator declared done), in
    /// order.
    pub fn completed(&self) -> Vec<&str> {
        self.stages
            .iter()
            .filter(|r| matches!(r.reason.as_deref(), Some("completion" | "operator")))
            .map(|r| r.stage.as_str())
            .collect()
    }
}
