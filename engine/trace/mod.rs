//! Execution traces: the events of a run, written as JSON Lines.
//!
//! The executor and the simulator emit [`Event`]s through a [`Tracer`], a cheap cloneable handle
//! that serialises each event once and hands the line to every sink: the JSONL file, the
//! progress display, an in-memory collector for tests. [`JsonlFile`] writes each line with a
//! single `write` and flushes it, so a killed run leaves a file of whole lines.
//!
//! Invariants: field names and meanings of a published [`FORMAT`] never change; new fields
//! may be added. Time fields end in `_ms`; on the simulator they are virtual, so a seed fixes
//! the trace byte for byte. Sinks never see a partially serialised event.

use std::fs::File;
use std::io::{self, Write};
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::{Deserialize, Serialize};

mod status;

pub use status::{RunStatus, Running};

/// Trace format version, recorded in `run_started`.
pub const FORMAT: u32 = 1;

/// Milliseconds with microsecond resolution, as traces record times.
pub fn ms(d: Duration) -> f64 {
    (d.as_nanos() as f64 / 1_000.0).round() / 1_000.0
}

/// What the completion gate decided for one inference.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GateDecision {
    /// `p` at or above the threshold (or too early in the stage): execute the chunk.
    Continue,
    /// `p` below the threshold but not yet for `debounce` inferences in a row: do not execute,
    /// ask again.
    Hold,
    /// The stage is complete: stop, go home, move on.
    Complete,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum Event {
    RunStarted {
        format: u32,
        seqrun: String,
        task: String,
        file: String,
        file_hash: String,
        stages: Vec<String>,
        vla: String,
        robot: String,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        seed: Option<u64>,
        /// Simulator settings, when the simulator is in use.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        sim: Option<serde_json::Value>,
        /// Set when this run continues an earlier one (`seqrun resume`).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        resumed_from: Option<Resumed>,
        /// The VLA server's own description of itself (openpi's metadata frame).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        vla_metadata: Option<serde_json::Value>,
        /// `--completion budget[=S]`: the stages completed on a time budget, not on `p`.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        completion: Option<String>,
        /// `--clock steps`: the run's times are the robot's executed rows, not the wall clock.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        clock: Option<String>,
    },
    StageStarted {
        t_ms: f64,
        stage: String,
        /// The branch of a parallel region the stage runs in.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        branch: Option<String>,
        /// 1-based position in the task.
        index: usize,
        of: usize,
        prompt: String,
        arm: String,
        threshold: f64,
        attempt: u32,
    },
    Inference {
        t_ms: f64,
        stage: String,
        /// The branch of a parallel region the stage runs in.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        branch: Option<String>,
        /// 1-based count within the stage attempt.
        n: u32,
        p: f64,
        latency_ms: f64,
        /// Actions in the returned chunk.
        chunk: usize,
        gate: GateDecision,
        /// `head` when a completion head in the engine computed `p` from the reply's features.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        p_source: Option<String>,
        /// The reply's own `p`, when a head gated instead.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        p_reply: Option<f64>,
        /// Fields of the reply beyond `actions` and `p`, kept as sent.
        #[serde(default, skip_serializing_if = "serde_json::Map::is_empty")]
        reply: serde_json::Map<String, serde_json::Value>,
        /// The reply's named outputs (`outputs: {bowl_full: 0.9}`), when it had any.
        #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
        outputs: std::collections::BTreeMap<String, f64>,
        /// An evidence gate's sum after this reply (it completes at `ln(horizon / early)`).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        evidence: Option<f64>,
    },
    Actions {
        t_ms: f64,
        stage: String,
        /// The branch of a parallel region the stage runs in.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        branch: Option<String>,
        steps: usize,
        /// What the safety rules changed, when they changed anything.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        safety: Option<Interventions>,
    },
    Stop {
        t_ms: f64,
        stage: String,
        /// The branch of a parallel region the stage runs in.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        branch: Option<String>,
        reason: String,
    },
    /// Pipelined inference: a request was still in flight when the stage ended. Its reply, if
    /// it comes, is never executed.
    Dropped {
        t_ms: f64,
        stage: String,
        /// The branch of a parallel region the stage runs in.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        branch: Option<String>,
        /// How long the request had been in flight.
        waited_ms: f64,
    },
    Home {
        t_ms: f64,
        stage: String,
        /// The branch of a parallel region the stage runs in.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        branch: Option<String>,
        duration_ms: f64,
    },
    /// The task's `end` motion after its last stage, in place of its home: `stay` (the robot
    /// stays where the stage left it) or `pose` (it went to the task's last pose).
    Finish {
        t_ms: f64,
        stage: String,
        motion: String,
        duration_ms: f64,
    },
    Transition {
        t_ms: f64,
        from: String,
        to: String,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        branch: Option<String>,
        /// Why: the edge's reason (`completion`, `timeout`, `failure`, `retry`, `rule`, ...),
        /// or the operator's: `operator` (declared done), `skipped`, `redo`, `goto`.
        reason: String,
        /// Inferences and time spent in the stage attempt that ended.
        inferences: u32,
        duration_ms: f64,
        /// The `next` rule (or any-order selection) that chose where to go, if one did.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        rule: Option<String>,
    },
    /// A decision of the task's control flow: a `next` rule tried, or an any-order group's
    /// choice, with the values it read.
    Decision {
        t_ms: f64,
        /// The stage that ended and whose context was read.
        stage: String,
        /// The branch of a parallel region the stage runs in.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        branch: Option<String>,
        /// `check.next[0]`, `sweets.select`.
        rule: String,
        /// Whether its condition held.
        held: bool,
        /// What it read: `outcome`, `attempt`, named outputs (`null` when the reply lacked one),
        /// or an any-order group's scores.
        values: serde_json::Value,
        /// The rule's condition, as written in the task file (rules only).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        when: Option<serde_json::Value>,
        /// Where it leads, when it was taken.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        to: Option<String>,
        /// Set when the condition held but the rule's `max` was used up.
        #[serde(default, skip_serializing_if = "std::ops::Not::not")]
        exhausted: bool,
    },
    Fault {
        t_ms: f64,
        stage: String,
        /// The branch of a parallel region the stage runs in.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        branch: Option<String>,
        /// `vla`, `robot` or `trace`.
        source: String,
        kind: String,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        field: Option<String>,
        message: String,
        /// Faults in a row in this stage, this one included.
        #[serde(default)]
        consecutive: u32,
    },
    /// The VLA's faults reached their limit with `on_limit: hold`: the robot holds still and
    /// the engine keeps asking.
    Hold {
        t_ms: f64,
        stage: String,
        /// The branch of a parallel region the stage runs in.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        branch: Option<String>,
        faults: u32,
    },
    /// A reply that came after its request had timed out: ignored.
    LateReply {
        t_ms: f64,
        /// Which request it answered (1-based, per run).
        request: u64,
        late_by_ms: f64,
    },
    /// Ground truth the simulator knows (never emitted with real peers).
    Truth {
        t_ms: f64,
        stage: String,
        /// The branch of a parallel region the stage runs in.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        branch: Option<String>,
        /// `complete`: the stage's work is truly done; `left_undone`: the run moved on before.
        what: String,
        progress: f64,
        /// What a robot driver's own ground truth adds, as it sent it (a physics simulator's
        /// staged reward, the steps at which it was reached).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        detail: Option<serde_json::Value>,
    },
    /// A parallel region starts its branches.
    Fork {
        t_ms: f64,
        region: String,
        /// The branches, named after their arms.
        branches: Vec<String>,
        /// Branches that must complete.
        needed: usize,
    },
    /// A branch was stopped before its end (`join: any` met, a sibling failed, a stop
    /// request): its arm stopped and went home.
    Halted {
        t_ms: f64,
        branch: String,
        /// The stage it was in.
        stage: String,
        reason: String,
    },
    /// A branch reached its end, or could not go on.
    BranchFinished {
        t_ms: f64,
        branch: String,
        /// `success`, `failed`, `aborted`, `halted` or `interrupted`.
        outcome: String,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        reason: Option<String>,
    },
    /// A parallel region is done: how each branch ended, and the region's outcome.
    Join {
        t_ms: f64,
        region: String,
        /// `completion` when enough branches completed, else `failure`.
        outcome: String,
        completed: Vec<String>,
        #[serde(default, skip_serializing_if = "Vec::is_empty")]
        halted: Vec<String>,
        #[serde(default, skip_serializing_if = "Vec::is_empty")]
        failed: Vec<String>,
    },
    /// An operator's request (`seqrun ctl`, the console, `<prefix>/operator`): what was asked,
    /// by whom, and what came of it. A refused request changes nothing.
    Operator {
        t_ms: f64,
        /// `pause`, `resume`, `skip`, `redo`, `goto`, `done`, `abort`, `confirm` or `reject`.
        action: String,
        /// Where the request came from: `zenoh`, `console 127.0.0.1:50514`, with the
        /// sender's name if it gave one.
        origin: String,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        branch: Option<String>,
        /// The stage it acted on (or named).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        stage: Option<String>,
        /// `goto`'s target.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        target: Option<String>,
        accepted: bool,
        /// The state that results: `running`, `paused`, `homing`, `confirming`, `aborting`.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        state: Option<String>,
        /// Why a request was refused.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        error: Option<String>,
    },
    /// A stage with `confirm: operator` completed: the robot is home and the run waits for
    /// the operator's `confirm` or `reject`.
    Confirmation {
        t_ms: f64,
        stage: String,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        branch: Option<String>,
        /// The `next` rule whose choice is to be confirmed, when a rule asked.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        rule: Option<String>,
        timeout_ms: f64,
        /// `proceed`, `hold` or `abort`.
        if_no_operator: String,
    },
    /// No operator answered a confirmation in time (or none can answer: no operator channel).
    NoOperator {
        t_ms: f64,
        stage: String,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        branch: Option<String>,
        /// What follows: `proceed`, `hold` or `abort`.
        then: String,
        /// `timeout`, or `no operator channel`.
        reason: String,
    },
    RunFinished {
        t_ms: f64,
        outcome: RunOutcome,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        reason: Option<String>,
        completed: usize,
        of: usize,
        inferences: u64,
    },
}

/// The events about a stage, which carry its branch in a parallel region: `$body` with
/// `$b` bound to the event's `branch` field, `$other` for every other event.
macro_rules! stage_branch {
    ($event:expr, $b:ident => $body:expr, _ => $other:expr) => {
        match $event {
            Event::StageStarted { branch: $b, .. }
            | Event::Inference { branch: $b, .. }
            | Event::Actions { branch: $b, .. }
            | Event::Stop { branch: $b, .. }
            | Event::Dropped { branch: $b, .. }
            | Event::Home { branch: $b, .. }
            | Event::Transition { branch: $b, .. }
            | Event::Decision { branch: $b, .. }
            | Event::Fault { branch: $b, .. }
            | Event::Hold { branch: $b, .. }
            | Event::Truth { branch: $b, .. }
            | Event::Operator { branch: $b, .. }
            | Event::Confirmation { branch: $b, .. }
            | Event::NoOperator { branch: $b, .. } => $body,
            _ => $other,
        }
    };
}

impl Event {
    /// Tags an event about a stage with its branch.
    pub fn set_branch(&mut self, name: Option<&str>) {
        let Some(name) = name else { return };
        stage_branch!(self, branch => *branch = Some(name.to_owned()), _ => {});
    }

    /// The branch an event belongs to, if any.
    pub fn branch(&self) -> Option<&str> {
        match self {
            Event::Halted { branch, .. } | Event::BranchFinished { branch, .. } => Some(branch),
            other => stage_branch!(other, branch => branch.as_deref(), _ => None),
        }
    }
}

/// Where a resumed run comes from.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Resumed {
    /// The earlier trace file.
    pub trace: String,
    /// SHA-256 of the earlier trace file.
    pub trace_hash: String,
    /// Where the earlier run stopped and this run takes it up: the stage (or region) it
    /// was in, or the stage its last transition led to.
    pub stage: String,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RunOutcome {
    Success,
    Aborted,
    Failed,
    Interrupted,
}

impl RunOutcome {
    pub fn as_str(self) -> &'static str {
        match self {
            RunOutcome::Success => "success",
            RunOutcome::Aborted => "aborted",
            RunOutcome::Failed => "failed",
            RunOutcome::Interrupted => "interrupted",
        }
    }
}

/// Receives every event with its serialised line (no trailing newline).
pub trait TraceSink: Send {
    fn record(&mut self, event: &Event, line: &str) -> io::Result<()>;

    /// Whether it reads `line`; when no sink does, events are not serialised at all.
    fn needs_line(&self) -> bool {
        true
    }
}

#[derive(Debug, thiserror::Error)]
#[error("cannot write the trace: {0}")]
pub struct TraceError(#[from] pub io::Error);

/// Shared handle to the run's sinks.
#[derive(Clone, Default)]
pub struct Tracer {
    sinks: Arc<Mutex<Vec<Box<dyn TraceSink>>>>,
}

impl Tracer {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn with(self, sink: impl TraceSink + 'static) -> Self {
        self.lock().push(Box::new(sink));
        self
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Vec<Box<dyn TraceSink>>> {
        // A sink that panicked cannot corrupt the list itself; keep tracing.
        self.sinks.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Sends the event to every sink; the first error is returned after all sinks had it.
    pub fn emit(&self, event: Event) -> Result<(), TraceError> {
        let mut sinks = self.lock();
        let line = if sinks.iter().any(|s| s.needs_line()) {
            serde_json::to_string(&event).map_err(io::Error::other)?
        } else {
            String::new()
        };
        let mut first = None;
        for sink in sinks.iter_mut() {
            if let Err(e) = sink.record(&event, &line) {
                first.get_or_insert(e);
            }
        }
        first.map_or(Ok(()), |e| Err(TraceError(e)))
    }
}

/// The trace file: one `write` and flush per line.
pub struct JsonlFile {
    file: File,
    buf: Vec<u8>,
}

impl JsonlFile {
    pub fn create(path: &Path) -> io::Result<Self> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)?;
        }
        Ok(JsonlFile {
            file: File::create(path)?,
            buf: Vec::with_capacity(512),
        })
    }
}

impl TraceSink for JsonlFile {
    fn record(&mut self, _: &Event, line: &str) -> io::Result<()> {
        self.buf.clear();
        self.buf.extend_from_slice(line.as_bytes());
        self.buf.push(b'\n');
        // One write of the whole line, so a kill leaves no torn line behind.
        self.file.write_all(&self.buf)?;
        self.file.flush()
    }
}

/// Keeps events in memory (tests, summaries).
#[derive(Clone, Default)]
pub struct Memory {
    pub events: Arc<Mutex<Vec<Event>>>,
    pub lines: Arc<Mutex<Vec<String>>>,
}

impl Memory {
    pub fn events(&self) -> Vec<Event> {
        self.events
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// The trace as a JSONL file would hold it.
    pub fn jsonl(&self) -> String {
        let lines = self.lines.lock().unwrap_or_else(|p| p.into_inner());
        let mut s = lines.join("\n");
        s.push('\n');
        s
    }
}

impl TraceSink for Memory {
    fn record(&mut self, event: &Event, line: &str) -> io::Result<()> {
        self.events
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(event.clone());
        self.lines
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(line.to_owned());
        Ok(())
    }
}

/// Reads a JSONL trace; errors name the line.
pub fn read_jsonl(text: &str) -> Result<Vec<Event>, String> {
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| serde_json::from_str(l).map_err(|e| format!("line {}: {e}", i + 1)))
        .collect()
}

/// The simulator's ground truth of a reply (`reply.sim.done`): whether the subtask was done
/// when the reply's observation was taken. `None`: the reply has none (a real VLA's).
pub fn sim_done(reply: &serde_json::Map<String, serde_json::Value>) -> Option<bool> {
    reply.get("sim")?.get("done")?.as_bool()
}

/// What the safety rules changed in one chunk.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Interventions {
    /// Steps in which a joint was clamped to its limits or its step limit.
    pub clamped_steps: u32,
    /// Largest change made to any joint by clamping.
    pub max_clamp: f64,
    /// Steps in which the arm the stage does not own was held against the VLA's command.
    pub held_steps: u32,
}

impl Interventions {
    pub fn any(&self) -> bool {
        self.clamped_steps > 0 || self.held_steps > 0
    }

    pub fn add(&mut self, other: &Interventions) {
        self.clamped_steps += other.clamped_steps;
        self.held_steps += other.held_steps;
        self.max_clamp = self.max_clamp.max(other.max_clamp);
    }
}
