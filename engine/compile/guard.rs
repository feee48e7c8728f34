//! Edge guards: when a stage has ended, which edge the run follows.
//!
//! A guard sees how the stage ended ([`Outcome`]) and a few facts about it ([`GuardContext`]).
//! The executor only calls [`Guard::fires`] and records [`Guard::reason`] in the trace, so a new
//! kind of branch is a new type implementing this trait, never a change to the executor loop.

use std::fmt;
use std::time::Duration;

use super::Stage;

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
#[derive(Debug, Clone)]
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
}

pub trait Guard: fmt::Debug + Send + Sync {
    /// Whether the edge is taken.
    fn fires(&self, ctx: &GuardContext<'_>) -> bool;
    /// The `reason` of the `transition` event when this edge is taken.
    fn reason(&self) -> &str;
    /// Edge label in `seqrun graph`.
    fn label(&self) -> String {
        self.reason().to_owned()
    }
    /// Most times this edge may be taken in one run; the executor enforces it. Every cycle of
    /// the graph must contain an edge with a bound, so that every run terminates.
    fn bound(&self) -> Option<u32> {
        None
    }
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
}
