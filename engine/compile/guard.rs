//! Edge guards: when a stage has ended, which edge the run follows.
//!
//! A guard sees how the stage ended ([`Outcome`]) and a few facts about it ([`GuardContext`]).
//! The executor only calls [`Guard::fires`] and records [`Guard::reason`] in the trace, so a new
//! kind of branch is a new type implementing this trait, never a change to the executor loop.

use std::collections::BTreeMap;
use std::fmt;
use std::time::Duration;

use petgraph::graph::NodeIndex;
use serde_json::{Value, json};

use super::stage::Stage;
use crate::spec::{Cond, OutcomeName};

/// How a stage ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Outcome {
    /// The completion gate fired (`p` below the threshold).
    Completed,
    /// The stage ran past its timeout.
    TimedOut,
    /// The VLA or the robot reported an error.
    Failed,
}

impl Outcome {
    pub fn as_str(self) -> &'static str {
        match self {
            Outcome::Completed => "completion",
            Outcome::TimedOut => "timeout",
            Outcome::Failed => "failure",
        }
    }
}

/// What a guard can look at.
#[derive(Clone)]
pub struct GuardContext<'a> {
    pub stage: &'a Stage,
    pub outcome: Outcome,
    /// 1 for the first attempt at this stage, 2 after one retry, ...
    pub attempt: u32,
    /// Inferences made in this attempt.
    pub inferences: u32,
    /// `p` of the last valid reply in this attempt.
    pub last_p: Option<f64>,
    /// Time spent in this attempt.
    pub elapsed: Duration,
    /// Named outputs of the last valid reply in this attempt.
    pub outputs: &'a BTreeMap<String, f64>,
    /// When each node was last left in this run (a step count that grows with every edge
    /// taken): what guards of any-order groups read to know which members are done.
    pub left: &'a dyn Fn(NodeIndex) -> Option<u64>,
}

impl fmt::Debug for GuardContext<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("GuardContext")
            .field("stage", &self.stage.id)
            .field("outcome", &self.outcome)
            .field("attempt", &self.attempt)
            .field("inferences", &self.inferences)
            .field("last_p", &self.last_p)
            .field("elapsed", &self.elapsed)
            .field("outputs", &self.outputs)
            .finish_non_exhaustive()
    }
}

/// For contexts without history (tests, tools): no node was ever left.
pub fn never_left(_: NodeIndex) -> Option<u64> {
    None
}

impl Outcome {
    /// From a trace's `reason`/`outcome` text.
    pub fn parse(s: &str) -> Option<Outcome> {
        match s {
            "completion" => Some(Outcome::Completed),
            "timeout" => Some(Outcome::TimedOut),
            "failure" => Some(Outcome::Failed),
            _ => None,
        }
    }

    fn matches(self, name: OutcomeName) -> bool {
        matches!(
            (self, name),
            (Outcome::Completed, OutcomeName::Completion)
                | (Outcome::TimedOut, OutcomeName::Timeout)
                | (Outcome::Failed, OutcomeName::Failure)
        )
    }

    pub fn from_name(name: OutcomeName) -> Outcome {
        match name {
            OutcomeName::Completion => Outcome::Completed,
            OutcomeName::Timeout => Outcome::TimedOut,
            OutcomeName::Failure => Outcome::Failed,
        }
    }
}

pub trait Guard: fmt::Debug + Send + Sync {
    /// Whether the edge is taken.
    fn fires(&self, ctx: &GuardContext<'_>) -> bool;
    /// The `reason` of the `transition` event when this edge is taken.
    fn reason(&self) -> &str;
    /// The `reason` for this context: by default [`Guard::reason`]; edges that are not about
    /// how the stage ended (rules, junctions) give the stage's outcome.
    fn transition_reason(&self, _ctx: &GuardContext<'_>) -> &str {
        self.reason()
    }
    /// Edge label in `seqrun graph`.
    fn label(&self) -> String {
        self.reason().to_owned()
    }
    /// Most times this edge may be taken in one run; the executor enforces it. Every cycle of
    /// the graph must contain an edge with a bound, so that every run terminates.
    fn bound(&self) -> Option<u32> {
        None
    }
    /// Whether the edge's target runs again as a further attempt (a retry, the return from a
    /// recovery) rather than as a first one.
    fn again(&self) -> bool {
        false
    }
    /// For a decision the trace records (a `next` rule, an any-order selection): the rule's
    /// name and the values it read. `fired` says whether the edge is being taken.
    fn explain(&self, _ctx: &GuardContext<'_>, _fired: bool) -> Option<Explained> {
        None
    }
    /// Output names this guard reads from the last reply.
    fn reads(&self) -> Vec<String> {
        Vec::new()
    }
    /// How `seqrun graph` draws the edge.
    /// The operator's confirmation taking this edge asks for (`confirm: operator`).
    fn confirm(&self) -> Option<super::Confirmation> {
        None
    }

    fn style(&self) -> EdgeStyle {
        EdgeStyle::Plain
    }
}

/// A decision as the trace records it.
#[derive(Debug, Clone, PartialEq)]
pub struct Explained {
    pub rule: String,
    pub values: Value,
    /// The condition as written, for rules.
    pub when: Option<Value>,
}

/// How an edge is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EdgeStyle {
    /// The normal way on (completion, pass-through).
    Plain,
    /// A policy: retry or skip.
    Policy,
    /// A conditional edge (`next`), with its condition.
    Rule,
    /// Into or out of a recovery.
    Recovery,
}

/// The start's edge.
#[derive(Debug)]
pub struct Always;

impl Guard for Always {
    fn fires(&self, _: &GuardContext<'_>) -> bool {
        true
    }
    fn reason(&self) -> &str {
        "start"
    }
    fn label(&self) -> String {
        String::new()
    }
}

/// Fires when the stage ended with the given outcome.
#[derive(Debug)]
pub struct OnOutcome(pub Outcome);

impl Guard for OnOutcome {
    fn fires(&self, ctx: &GuardContext<'_>) -> bool {
        ctx.outcome == self.0
    }
    fn reason(&self) -> &str {
        self.0.as_str()
    }
    fn label(&self) -> String {
        match self.0 {
            Outcome::Completed => "completion".into(),
            o => format!("{} (skip)", o.as_str()),
        }
    }
    fn style(&self) -> EdgeStyle {
        match self.0 {
            Outcome::Completed => EdgeStyle::Plain,
            _ => EdgeStyle::Policy,
        }
    }
}

/// Fires on the given outcome while attempts remain: the edge back to the same stage.
#[derive(Debug)]
pub struct Retry {
    pub on: Outcome,
    /// Retries after the first attempt.
    pub max: u32,
}

impl Guard for Retry {
    fn fires(&self, ctx: &GuardContext<'_>) -> bool {
        ctx.outcome == self.on && ctx.attempt <= self.max
    }
    fn reason(&self) -> &str {
        self.on.as_str()
    }
    fn label(&self) -> String {
        format!("{} (retry ≤{})", self.on.as_str(), self.max)
    }
    fn bound(&self) -> Option<u32> {
        Some(self.max)
    }
    fn again(&self) -> bool {
        true
    }
    fn style(&self) -> EdgeStyle {
        EdgeStyle::Policy
    }
}

/// Always fires: the way through a junction (a group's entry, exit or member end).
#[derive(Debug)]
pub struct Pass;

impl Guard for Pass {
    fn fires(&self, _: &GuardContext<'_>) -> bool {
        true
    }
    fn reason(&self) -> &str {
        "rule"
    }
    fn transition_reason(&self, ctx: &GuardContext<'_>) -> &str {
        ctx.outcome.as_str()
    }
    fn label(&self) -> String {
        String::new()
    }
}

/// A parallel region's fork to one of its branches: never taken by a walk (the executor
/// starts every branch at once from the region's data); it is there so that the graph shows,
/// and validation sees, the way into each branch.
#[derive(Debug)]
pub struct Fork {
    pub branch: String,
}

impl Guard for Fork {
    fn fires(&self, _: &GuardContext<'_>) -> bool {
        false
    }
    fn reason(&self) -> &str {
        "fork"
    }
    fn label(&self) -> String {
        self.branch.clone()
    }
}

/// Fires on any of these outcomes: into a recovery's junction, or on to an enclosing one.
#[derive(Debug)]
pub struct OnAny(pub Vec<Outcome>);

impl Guard for OnAny {
    fn fires(&self, ctx: &GuardContext<'_>) -> bool {
        self.0.contains(&ctx.outcome)
    }
    fn reason(&self) -> &str {
        "rule"
    }
    fn transition_reason(&self, ctx: &GuardContext<'_>) -> &str {
        ctx.outcome.as_str()
    }
    fn label(&self) -> String {
        let names: Vec<&str> = self.0.iter().map(|o| o.as_str()).collect();
        names.join(" | ")
    }
    fn style(&self) -> EdgeStyle {
        EdgeStyle::Recovery
    }
}

/// Into a recovery: at most `max` times per run (Nav2's RecoveryNode retries).
#[derive(Debug)]
pub struct Recover {
    /// `meatball.recover`: the main part's path.
    pub name: String,
    pub on: Vec<Outcome>,
    pub max: u32,
}

impl Guard for Recover {
    fn fires(&self, ctx: &GuardContext<'_>) -> bool {
        self.on.contains(&ctx.outcome)
    }
    fn reason(&self) -> &str {
        "rule"
    }
    fn transition_reason(&self, ctx: &GuardContext<'_>) -> &str {
        ctx.outcome.as_str()
    }
    fn label(&self) -> String {
        format!("recover ≤{}", self.max)
    }
    fn bound(&self) -> Option<u32> {
        Some(self.max)
    }
    fn explain(&self, ctx: &GuardContext<'_>, _fired: bool) -> Option<Explained> {
        Some(Explained {
            rule: self.name.clone(),
            values: json!({"outcome": ctx.outcome.as_str(), "retries": self.max}),
            when: None,
        })
    }
    fn style(&self) -> EdgeStyle {
        EdgeStyle::Recovery
    }
}

/// From a recovery's last item back to its main part, which runs again as a further attempt.
#[derive(Debug)]
pub struct Recovered;

impl Guard for Recovered {
    fn fires(&self, ctx: &GuardContext<'_>) -> bool {
        ctx.outcome == Outcome::Completed
    }
    fn reason(&self) -> &str {
        "completion"
    }
    fn label(&self) -> String {
        "recovered".into()
    }
    fn again(&self) -> bool {
        true
    }
    fn style(&self) -> EdgeStyle {
        EdgeStyle::Recovery
    }
}

/// A `next` rule: fires when its condition holds; `max` bounds it per run.
#[derive(Debug)]
pub struct Rule {
    /// `check.next[0]`: the item's path and the rule's index.
    pub name: String,
    pub when: Option<Cond>,
    pub max: Option<u32>,
    /// The target as written, for labels.
    pub goto: String,
    /// `confirm: operator`: the operator confirms the choice before it is taken.
    pub confirm: Option<super::Confirmation>,
}

impl Rule {
    fn holds(c: &Cond, ctx: &GuardContext<'_>) -> bool {
        cond_holds(c, ctx.outcome, ctx.attempt, ctx.outputs)
    }

    /// What a condition reads, in the order it is written.
    fn read(c: &Cond, ctx: &GuardContext<'_>, out: &mut serde_json::Map<String, Value>) {
        match c {
            Cond::Outcome(_) => {
                out.insert("outcome".into(), json!(ctx.outcome.as_str()));
            }
            Cond::Attempt(_) => {
                out.insert("attempt".into(), json!(ctx.attempt));
            }
            Cond::Output(o) => {
                out.insert(o.output.clone(), json!(ctx.outputs.get(&o.output)));
            }
            Cond::All(a) => a.all.iter().for_each(|c| Rule::read(c, ctx, out)),
            Cond::Any(a) => a.any.iter().for_each(|c| Rule::read(c, ctx, out)),
            Cond::Not(n) => Rule::read(&n.not, ctx, out),
        }
    }

    fn show(c: &Cond) -> String {
        match c {
            Cond::Outcome(o) => format!("{:?}", o.outcome).to_lowercase(),
            Cond::Attempt(a) => {
                let mut parts = Vec::new();
                if let Some(n) = a.attempt.at_least {
                    parts.push(format!("attempt ≥ {n}"));
                }
                if let Some(n) = a.attempt.at_most {
                    parts.push(format!("attempt ≤ {n}"));
                }
                if let Some(n) = a.attempt.equals {
                    parts.push(format!("attempt = {n}"));
                }
                parts.join(" ∧ ")
            }
            Cond::Output(o) => match (o.above, o.below) {
                (Some(b), _) => format!("{} > {b}", o.output),
                (_, Some(b)) => format!("{} < {b}", o.output),
                _ => o.output.clone(),
            },
            Cond::All(a) => format!(
                "({})",
                a.all.iter().map(Rule::show).collect::<Vec<_>>().join(" ∧ ")
            ),
            Cond::Any(a) => format!(
                "({})",
                a.any.iter().map(Rule::show).collect::<Vec<_>>().join(" ∨ ")
            ),
            Cond::Not(n) => format!("¬{}", Rule::show(&n.not)),
        }
    }
}

impl Guard for Rule {
    fn fires(&self, ctx: &GuardContext<'_>) -> bool {
        self.when.as_ref().is_none_or(|c| Rule::holds(c, ctx))
    }
    fn confirm(&self) -> Option<super::Confirmation> {
        self.confirm
    }
    fn reason(&self) -> &str {
        "rule"
    }
    fn transition_reason(&self, ctx: &GuardContext<'_>) -> &str {
        ctx.outcome.as_str()
    }
    fn label(&self) -> String {
        let cond = self.when.as_ref().map_or("always".into(), Rule::show);
        match self.max {
            Some(m) => format!("{cond} (≤{m})"),
            None => cond,
        }
    }
    fn bound(&self) -> Option<u32> {
        self.max
    }
    fn explain(&self, ctx: &GuardContext<'_>, _fired: bool) -> Option<Explained> {
        let mut values = serde_json::Map::new();
        if let Some(c) = &self.when {
            Rule::read(c, ctx, &mut values);
        }
        Some(Explained {
            rule: self.name.clone(),
            values: Value::Object(values),
            when: self
                .when
                .as_ref()
                .and_then(|c| serde_json::to_value(c).ok()),
        })
    }
    fn reads(&self) -> Vec<String> {
        self.when.as_ref().map_or_else(Vec::new, |c| {
            c.outputs().into_iter().map(|o| o.output.clone()).collect()
        })
    }
    fn style(&self) -> EdgeStyle {
        EdgeStyle::Rule
    }
}

/// Whether a condition holds for a stage that ended with `outcome` on `attempt`, its last
/// reply's outputs being `outputs` (a missing output makes its comparison false).
pub fn cond_holds(
    c: &Cond,
    outcome: Outcome,
    attempt: u32,
    outputs: &BTreeMap<String, f64>,
) -> bool {
    match c {
        Cond::Outcome(o) => outcome.matches(o.outcome),
        Cond::Attempt(a) => {
            a.attempt.at_least.is_none_or(|n| attempt >= n)
                && a.attempt.at_most.is_none_or(|n| attempt <= n)
                && a.attempt.equals.is_none_or(|n| attempt == n)
        }
        Cond::Output(o) => outputs
            .get(&o.output)
            .is_some_and(|&v| o.above.is_none_or(|b| v > b) && o.below.is_none_or(|b| v < b)),
        Cond::All(a) => a
            .all
            .iter()
            .all(|c| cond_holds(c, outcome, attempt, outputs)),
        Cond::Any(a) => a
            .any
            .iter()
            .any(|c| cond_holds(c, outcome, attempt, outputs)),
        Cond::Not(n) => !cond_holds(&n.not, outcome, attempt, outputs),
    }
}

/// The members of an any-order group, shared by its selection edges.
#[derive(Debug)]
pub struct Members {
    /// The group's path, naming its selection in the trace.
    pub group: String,
    /// The group's entry junction: a member is done when its end junction was left after it.
    pub entry: NodeIndex,
    /// Member ids (the scores' names) and their end junctions, in listed order.
    pub members: Vec<(String, NodeIndex)>,
    /// The members as the trace names them (`kinder#2` for a repetition).
    pub names: Vec<String>,
    /// `select: state`: by the last reply's scores.
    pub by_state: bool,
}

/// How an any-order group picked its next member.
#[derive(Debug, Clone, PartialEq)]
pub struct Choice {
    pub member: Option<usize>,
    /// `state`, or why listed order applied: `listed`, `tie`, `missing`.
    pub by: &'static str,
}

impl Members {
    fn done(&self, k: usize, ctx: &GuardContext<'_>) -> bool {
        match ((ctx.left)(self.members[k].1), (ctx.left)(self.entry)) {
            (Some(end), Some(entry)) => end > entry,
            _ => false,
        }
    }

    /// The members still to do, in listed order.
    pub fn remaining(&self, ctx: &GuardContext<'_>) -> Vec<usize> {
        (0..self.members.len())
            .filter(|&k| !self.done(k, ctx))
            .collect()
    }

    pub fn choose(&self, ctx: &GuardContext<'_>) -> Choice {
        let left = self.remaining(ctx);
        let Some(&first) = left.first() else {
            return Choice {
                member: None,
                by: "listed",
            };
        };
        if !self.by_state {
            return Choice {
                member: Some(first),
                by: "listed",
            };
        }
        let scores: Option<Vec<f64>> = left
            .iter()
            .map(|&k| ctx.outputs.get(&self.members[k].0).copied())
            .collect();
        let Some(scores) = scores else {
            return Choice {
                member: Some(first),
                by: "missing",
            };
        };
        let best = scores.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let top: Vec<usize> = left
            .iter()
            .zip(&scores)
            .filter(|(_, s)| **s == best)
            .map(|(&k, _)| k)
            .collect();
        // Repetitions of one item share its id and score: a tie is between different ids.
        let tied = top
            .iter()
            .any(|&k| self.members[k].0 != self.members[top[0]].0);
        Choice {
            member: Some(top[0]),
            by: if tied { "tie" } else { "state" },
        }
    }
}

/// Into member `k` of an any-order group, when it is the one chosen.
#[derive(Debug)]
pub struct Select {
    pub members: std::sync::Arc<Members>,
    pub k: usize,
    /// Bounds the edge for the graph's termination check: a member runs at most once per
    /// entry of its group, and the group is entered at most this often.
    pub max: u32,
}

impl Guard for Select {
    fn fires(&self, ctx: &GuardContext<'_>) -> bool {
        self.members.choose(ctx).member == Some(self.k)
    }
    fn reason(&self) -> &str {
        "rule"
    }
    fn transition_reason(&self, ctx: &GuardContext<'_>) -> &str {
        ctx.outcome.as_str()
    }
    fn label(&self) -> String {
        if self.members.by_state {
            format!("select: {} highest", self.members.members[self.k].0)
        } else {
            "select: next listed".into()
        }
    }
    fn bound(&self) -> Option<u32> {
        Some(self.max)
    }
    fn explain(&self, ctx: &GuardContext<'_>, fired: bool) -> Option<Explained> {
        if !fired {
            return None;
        }
        let m = &self.members;
        let choice = m.choose(ctx);
        let left = m.remaining(ctx);
        let mut values = serde_json::Map::new();
        values.insert(
            "remaining".into(),
            json!(left.iter().map(|&k| &m.names[k]).collect::<Vec<_>>()),
        );
        if m.by_state {
            let scores: serde_json::Map<String, Value> = left
                .iter()
                .map(|&k| {
                    let id = &m.members[k].0;
                    (id.clone(), json!(ctx.outputs.get(id)))
                })
                .collect();
            values.insert("scores".into(), Value::Object(scores));
        }
        values.insert("by".into(), json!(choice.by));
        values.insert("chosen".into(), json!(m.members[self.k].0));
        values.insert("member".into(), json!(m.names[self.k]));
        Some(Explained {
            rule: format!("{}.select", m.group),
            values: Value::Object(values),
            when: None,
        })
    }
    fn reads(&self) -> Vec<String> {
        if self.members.by_state {
            self.members
                .members
                .iter()
                .map(|(id, _)| id.clone())
                .collect()
        } else {
            Vec::new()
        }
    }
    fn style(&self) -> EdgeStyle {
        EdgeStyle::Rule
    }
}

/// Out of an any-order group once every member is done.
#[derive(Debug)]
pub struct AllDone(pub std::sync::Arc<Members>);

impl Guard for AllDone {
    fn fires(&self, ctx: &GuardContext<'_>) -> bool {
        self.0.remaining(ctx).is_empty()
    }
    fn reason(&self) -> &str {
        "rule"
    }
    fn transition_reason(&self, ctx: &GuardContext<'_>) -> &str {
        ctx.outcome.as_str()
    }
    fn label(&self) -> String {
        "all done".into()
    }
}
