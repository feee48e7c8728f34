//! The operator in the loop: the actions a person next to the robot can take, the requests
//! that carry them into a run and the acknowledgements that come back.
//!
//! A request reaches the executor on an unbounded channel (whoever serves `<prefix>/operator`
//! or the console sends it) and is answered as soon as the stage loop reads it: accepted with
//! the state that results, or refused with the reason. The stage loop reads requests wherever
//! it waits (observation, inference, execution, a backoff, a pause, a confirmation, going
//! home), so a request waits at most for a stop command or a transition between stages. What a
//! request may do depends on the [`Phase`] of the lane it reaches (a run, or one branch of a
//! parallel region); one that does not fit changes nothing.
//!
//! Invariants: every request is answered exactly once (a dropped reply sender answers nothing,
//! which the sender sees as the run having ended); every request, accepted or refused, is an
//! `operator` trace event with its origin.

use serde::{Deserialize, Serialize};
use tokio::sync::{mpsc, oneshot};

use crate::compile::{Node, TaskGraph};

/// What the operator asks.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Action {
    /// Stop the robot where it is, no home; inference stops; the attempt and its gate wait.
    Pause,
    /// The paused attempt goes on, from a fresh observation.
    Resume,
    /// Leave the stage undone and go on as after its completion (the run cannot succeed
    /// unless the stage completes later).
    Skip,
    /// The stage again, from home.
    Redo,
    /// Go to this stage, from home.
    Goto(String),
    /// Handover: the operator declares the stage done (transition reason `operator`).
    Done,
    /// Stop, go home, end the run `aborted`.
    Abort,
    /// A confirmation is given: the run goes on.
    Confirm,
    /// A confirmation is refused: the stage again, from home.
    Reject,
    /// A request that could not be read (unknown action, a field of the wrong type): refused
    /// with this error wherever it arrives, so that it is recorded like any other.
    Invalid { name: String, error: String },
}

/// Every action's name, as requests and the trace spell them.
pub const ACTIONS: &[&str] = &[
    "pause", "resume", "skip", "redo", "goto", "done", "abort", "confirm", "reject",
];

impl Action {
    pub fn name(&self) -> &str {
        match self {
            Action::Invalid { name, .. } => name,
            Action::Pause => "pause",
            Action::Resume => "resume",
            Action::Skip => "skip",
            Action::Redo => "redo",
            Action::Goto(_) => "goto",
            Action::Done => "done",
            Action::Abort => "abort",
            Action::Confirm => "confirm",
            Action::Reject => "reject",
        }
    }

    /// The action named `name`; `goto` needs its `target`.
    pub fn parse(name: &str, target: Option<&str>) -> Result<Action, String> {
        Ok(match name {
            "pause" => Action::Pause,
            "resume" => Action::Resume,
            "skip" => Action::Skip,
            "redo" => Action::Redo,
            "done" => Action::Done,
            "abort" => Action::Abort,
            "confirm" => Action::Confirm,
            "reject" => Action::Reject,
            "goto" => match target {
                Some(t) if !t.is_empty() => Action::Goto(t.to_owned()),
                _ => return Err("`goto` needs a `target` stage".into()),
            },
            other => {
                let mut msg = format!("unknown action `{other}`");
                if let Some(s) = crate::spec::diag::did_you_mean(other, ACTIONS) {
                    msg.push_str(&format!(" (did you mean `{s}`?)"));
                }
                msg.push_str(&format!("; the actions are {}", ACTIONS.join(", ")));
                return Err(msg);
            }
        })
    }

    pub fn target(&self) -> Option<&str> {
        match self {
            Action::Goto(t) => Some(t),
            _ => None,
        }
    }
}

impl Request {
    /// Reads a request as the operator protocol sends it: a JSON object `{"action": "goto",
    /// "target": "kinder#2", "branch": "left", "stage": "gummies", "who": "ana"}` (all but
    /// `action` optional). A request that cannot be read is still a request, of the action
    /// [`Action::Invalid`], so that the run refuses and records it; its error names the field.
    pub fn from_json(bytes: &[u8], channel: &str) -> (Request, oneshot::Receiver<Ack>) {
        // The action with its branch, stage and sender; or the action's name and the error.
        type Read = (Action, Option<String>, Option<String>, Option<String>);
        let read = || -> Result<Read, (String, String)> {
            let v: serde_json::Value = serde_json::from_slice(bytes)
                .map_err(|e| ("?".to_owned(), format!("not a JSON object: {e}")))?;
            let obj = v
                .as_object()
                .ok_or_else(|| ("?".to_owned(), "not a JSON object".to_owned()))?;
            let text = |k: &str| -> Result<Option<String>, String> {
                match obj.get(k) {
                    None | Some(serde_json::Value::Null) => Ok(None),
                    Some(serde_json::Value::String(s)) => Ok(Some(s.clone())),
                    Some(other) => Err(format!("`{k}`: must be a string, found {other}")),
                }
            };
            let name = text("action")
                .map_err(|e| ("?".to_owned(), e))?
                .ok_or_else(|| ("?".to_owned(), "`action`: missing".to_owned()))?;
            let fail = |e: String| (name.clone(), e);
            for k in obj.keys() {
                if !["action", "target", "branch", "stage", "who"].contains(&k.as_str()) {
                    return Err(fail(format!(
                        "`{k}`: unknown field (the fields are action, target, branch, stage, who)"
                    )));
                }
            }
            let target = text("target").map_err(fail)?;
            let action = Action::parse(&name, target.as_deref())
                .map_err(|e| fail(format!("`action`: {e}")))?;
            Ok((
                action,
                text("branch").map_err(fail)?,
                text("stage").map_err(fail)?,
                text("who").map_err(fail)?,
            ))
        };
        let (action, branch, stage, who) = match read() {
            Ok(r) => r,
            Err((name, error)) => (Action::Invalid { name, error }, None, None, None),
        };
        let origin = match who {
            Some(w) => format!("{channel} ({w})"),
            None => channel.to_owned(),
        };
        let (mut req, rx) = Request::new(action, origin);
        req.branch = branch;
        req.stage = stage;
        (req, rx)
    }
}

/// An accepted action as the executor carries it out: what, and who asked.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Operated {
    pub action: Action,
    pub origin: String,
}

/// One operator request.
#[derive(Debug)]
pub struct Request {
    pub action: Action,
    /// The branch of a parallel region it is for; `None`: the run (in a region: every
    /// branch for `pause` and `resume`, the only running branch otherwise).
    pub branch: Option<String>,
    /// The stage the operator sees running: the request is refused if another one is.
    pub stage: Option<String>,
    /// Who sent it (`zenoh`, `console 127.0.0.1:50514`, with a name if the sender gave one).
    pub origin: String,
    /// Where the acknowledgement goes.
    pub reply: Option<oneshot::Sender<Ack>>,
}

impl Request {
    pub fn new(action: Action, origin: impl Into<String>) -> (Request, oneshot::Receiver<Ack>) {
        let (tx, rx) = oneshot::channel();
        (
            Request {
                action,
                branch: None,
                stage: None,
                origin: origin.into(),
                reply: Some(tx),
            },
            rx,
        )
    }

    /// Answers the request (once; later answers are ignored).
    pub(crate) fn answer(&mut self, ack: Ack) {
        if let Some(tx) = self.reply.take() {
            let _ = tx.send(ack);
        }
    }

    /// Records the request as an `operator` event and answers it: `Ok(state)` accepted, with
    /// the state that results, `Err((state, why))` refused. A trace that fails here fails at
    /// the executor's next event.
    pub(crate) fn settle(
        &mut self,
        tracer: &crate::trace::Tracer,
        t_ms: f64,
        branch: Option<String>,
        stage: Option<String>,
        result: Result<&str, (Option<&str>, String)>,
    ) {
        let (ok, state, error) = match result {
            Ok(state) => (true, Some(state.to_owned()), None),
            Err((state, why)) => (false, state.map(str::to_owned), Some(why)),
        };
        let _ = tracer.emit(crate::trace::Event::Operator {
            t_ms,
            action: self.action.name().into(),
            origin: self.origin.clone(),
            branch: branch.clone(),
            stage: stage.clone(),
            target: self.action.target().map(str::to_owned),
            accepted: ok,
            state: state.clone(),
            error: error.clone(),
        });
        let ack = Ack {
            ok,
            action: self.action.name().into(),
            state,
            stage,
            branch,
            error,
        };
        self.answer(ack);
    }
}

/// An action's name on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum ActionName {
    Pause,
    Resume,
    Skip,
    Redo,
    Goto,
    Done,
    Abort,
    Confirm,
    Reject,
}

/// A request on `<prefix>/operator` (and the console's `POST /api/operator`), JSON. This is the
/// shape the schema describes; [`Request::from_json`] reads it field by field, so that its
/// errors name the field.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RequestMessage {
    pub action: ActionName,
    /// The stage of `goto` (required there).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target: Option<String>,
    /// The branch of a parallel region.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub branch: Option<String>,
    /// Refused unless this stage is the one running.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stage: Option<String>,
    /// The sender's name, recorded in the trace.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub who: Option<String>,
}

/// What travels on `<prefix>/operator`: a request, or the answer to one.
#[derive(schemars::JsonSchema)]
#[serde(untagged)]
#[allow(dead_code)]
enum OperatorMessage {
    Request(RequestMessage),
    Ack(Ack),
}

/// The JSON Schema of the operator protocol's messages, as `schema/operator.schema.json` holds
/// it (pretty, with a final newline).
pub fn json_schema_text() -> String {
    let schema = schemars::generate::SchemaSettings::draft2020_12()
        .into_generator()
        .into_root_schema_for::<OperatorMessage>();
    let mut s = serde_json::to_string_pretty(&schema).expect("a schema is JSON");
    s.push('\n');
    s
}

/// The answer to a request: JSON on the wire.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Ack {
    pub ok: bool,
    pub action: String,
    /// The state that results (`running`, `paused`, `homing`, `confirming`, `aborting`); for a
    /// refused request, the state that stays.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stage: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub branch: Option<String>,
    /// Why it was refused.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// The sending half: what the zenoh queryable and the console hold.
#[derive(Debug, Clone)]
pub struct OperatorHandle(mpsc::UnboundedSender<Request>);

impl OperatorHandle {
    /// Sends a request; `Err` when the run has ended (the request is dropped: its sender
    /// sees no answer).
    pub fn send(&self, r: Request) -> Result<(), RunEnded> {
        self.0.send(r).map_err(|_| RunEnded)
    }
}

/// The run a request was sent to has ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the run has ended")]
pub struct RunEnded;

/// The receiving half, for [`crate::exec::Executor::with_operator`].
pub type Requests = mpsc::UnboundedReceiver<Request>;

pub fn channel() -> (OperatorHandle, Requests) {
    let (tx, rx) = mpsc::unbounded_channel();
    (OperatorHandle(tx), rx)
}

/// Where a lane is, as operator requests see it.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub(crate) enum Phase {
    /// Between stages, or before the first: a request waits until a stage reads it.
    #[default]
    Idle,
    Running(String),
    Paused(String),
    Homing(String),
    Confirming(String),
}

impl Phase {
    pub(crate) fn state(&self) -> &'static str {
        match self {
            Phase::Idle => "idle",
            Phase::Running(_) => "running",
            Phase::Paused(_) => "paused",
            Phase::Homing(_) => "homing",
            Phase::Confirming(_) => "confirming",
        }
    }

    pub(crate) fn stage(&self) -> Option<&str> {
        match self {
            Phase::Idle => None,
            Phase::Running(s) | Phase::Paused(s) | Phase::Homing(s) | Phase::Confirming(s) => {
                Some(s)
            }
        }
    }

    /// Whether `action` fits this phase, and the state it leads to.
    pub(crate) fn admit(
        &self,
        r: &Request,
        graph: &TaskGraph,
        branch: Option<&str>,
    ) -> Result<&'static str, String> {
        if let Action::Invalid { error, .. } = &r.action {
            return Err(error.clone());
        }
        let here = self.stage().unwrap_or_default();
        if let Some(s) = r.stage.as_deref().filter(|s| *s != here) {
            return Err(match self.stage() {
                Some(cur) => format!("stage `{s}` is not the current stage (`{cur}` is)"),
                None => format!("stage `{s}` is not running"),
            });
        }
        if let Action::Goto(t) = &r.action {
            check_target(graph, t, branch)?;
        }
        let a = &r.action;
        match (self, a) {
            // An abort while going home is carried out once home.
            (_, Action::Abort) => Ok("aborting"),
            (Phase::Running(_), Action::Pause) => Ok("paused"),
            (
                Phase::Running(_) | Phase::Paused(_),
                Action::Skip | Action::Redo | Action::Goto(_),
            )
            | (Phase::Running(_) | Phase::Paused(_), Action::Done) => Ok("homing"),
            (Phase::Paused(_), Action::Resume) => Ok("running"),
            (Phase::Confirming(_), Action::Confirm | Action::Done) => Ok("running"),
            (Phase::Confirming(_), Action::Reject | Action::Redo | Action::Skip) => Ok("running"),
            (Phase::Confirming(_), Action::Goto(_)) => Ok("running"),
            (Phase::Homing(s), _) => Err(format!("`{s}` is going home; ask again once it is home")),
            (Phase::Idle, _) => Err("no stage is running".into()),
            (Phase::Running(s), Action::Resume) => Err(format!("`{s}` is not paused")),
            (Phase::Paused(s), Action::Pause) => Err(format!("`{s}` is already paused")),
            (Phase::Running(s) | Phase::Paused(s), Action::Confirm | Action::Reject) => {
                Err(format!("`{s}` is not waiting for a confirmation"))
            }
            (_, Action::Invalid { error, .. }) => Err(error.clone()),
            (Phase::Confirming(s), _) => Err(format!(
                "`{s}` is waiting for a confirmation: confirm, reject, skip, goto or abort"
            )),
        }
    }
}

/// A `goto` target must be a stage of the lane: a stage of the branch in a region, a stage
/// outside every region otherwise.
fn check_target(graph: &TaskGraph, target: &str, branch: Option<&str>) -> Result<(), String> {
    let Some(n) = graph.node_by_id(target) else {
        let ids: Vec<&str> = graph.stage_list().map(|s| s.id.as_str()).collect();
        let mut msg = format!("no stage `{target}`");
        if let Some(s) = crate::spec::diag::did_you_mean(target, &ids) {
            msg.push_str(&format!("; did you mean `{s}`?"));
        }
        return Err(msg);
    };
    let Node::Stage(s) = &graph.graph[n] else {
        return Err(format!("`{target}` is not a stage"));
    };
    match (s.branch.as_deref(), branch) {
        (a, b) if a == b => Ok(()),
        (None, None) => Ok(()),
        (Some(a), None) => Err(format!(
            "`{target}` is inside a parallel region (branch `{a}`): it runs when the region runs"
        )),
        (_, Some(b)) => Err(format!(
            "`{target}` is not a stage of branch `{b}`: a branch's goto stays in its branch"
        )),
    }
}
