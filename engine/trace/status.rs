//! A run at a glance, folded from its events: what an operator looks for first (the running
//! stage's prompt, stage i of N, the attempt, the latest `p` beside the threshold, the time
//! elapsed, the outcome). Each engine keeps one and answers `<prefix>/status` with it;
//! `seqrun fleet status` and the console's fleet page fold the live events into theirs, so the
//! three agree with each other and with the trace.

use serde::{Deserialize, Serialize};

use super::Event;

/// The state of one run, as its events so far tell it.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RunStatus {
    /// The task's name (`run_started.task`); empty until its `run_started` was seen.
    pub task: String,
    /// The stages of the task, as `run_started` lists them.
    pub stages: usize,
    /// The stage started last, while the run is on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stage: Option<Running>,
    /// Stage attempts ended on their completion (`transition` with reason `completion`).
    pub completed: usize,
    /// VLA and robot faults so far.
    pub faults: u64,
    /// The time of the latest event, ms since the run started.
    pub t_ms: f64,
    /// `run_finished.outcome` (`success`, `aborted`, ...); none while the run is on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub outcome: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}

/// The stage a run is in.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Running {
    pub id: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub branch: Option<String>,
    pub prompt: String,
    /// 1-based position in the task, of `of`.
    pub index: usize,
    pub of: usize,
    pub attempt: u32,
    pub threshold: f64,
    /// The latest `p` the gate read in this stage attempt.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p: Option<f64>,
    /// When the attempt started, ms since the run started.
    pub since_ms: f64,
}

impl RunStatus {
    /// Takes one more event into account. A `run_started` starts over (a new run on the same
    /// prefix).
    pub fn apply(&mut self, event: &Event) {
        match event {
            Event::RunStarted { task, stages, .. } => {
                *self = RunStatus {
                    task: task.clone(),
                    stages: stages.len(),
                    ..RunStatus::default()
                };
            }
            Event::StageStarted {
                t_ms,
                stage,
                branch,
                index,
                of,
                prompt,
                threshold,
                attempt,
                ..
            } => {
                self.t_ms = *t_ms;
                self.stage = Some(Running {
                    id: stage.clone(),
                    branch: branch.clone(),
                    prompt: prompt.clone(),
                    index: *index,
                    of: *of,
                    attempt: *attempt,
                    threshold: *threshold,
                    p: None,
                    since_ms: *t_ms,
                });
            }
            Event::Inference {
                t_ms,
                stage,
                branch,
                p,
                ..
            } => {
                self.t_ms = *t_ms;
                if let Some(s) = self
                    .stage
                    .as_mut()
                    .filter(|s| &s.id == stage && &s.branch == branch)
                {
                    s.p = Some(*p);
                }
            }
            Event::Transition { t_ms, reason, .. } => {
                self.t_ms = *t_ms;
                if reason == "completion" {
                    self.completed += 1;
                }
            }
            Event::Fault { t_ms, .. } => {
                self.t_ms = *t_ms;
                self.faults += 1;
            }
            Event::RunFinished {
                t_ms,
                outcome,
                reason,
                ..
            } => {
                self.t_ms = *t_ms;
                self.stage = None;
                self.outcome = Some(outcome.as_str().to_owned());
                self.reason.clone_from(reason);
            }
            _ => {}
        }
    }

    /// The status after `events`.
    pub fn of(events: &[Event]) -> RunStatus {
        let mut s = RunStatus::default();
        for e in events {
            s.apply(e);
        }
        s
    }
}
