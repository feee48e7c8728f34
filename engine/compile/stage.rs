//! One stage of the compiled graph ([`Stage`]): a subtask or one repetition of it, with every
//! setting resolved, its fault handling and its operator confirmation.

use std::time::Duration;

use crate::spec::{ConfirmBy, Faults, IfNoOperator, Inference, OnLimit, Policy};

/// A confirmation the operator must give (`confirm: operator`), and what happens without one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Confirmation {
    pub timeout: Duration,
    pub if_no_operator: IfNoOperator,
}

impl Confirmation {
    /// The default wait for an operator's answer.
    pub const TIMEOUT: Duration = Duration::from_secs(60);

    pub(super) fn resolve(
        confirm: Option<ConfirmBy>,
        timeout_s: Option<f64>,
        if_no_operator: Option<IfNoOperator>,
    ) -> Option<Confirmation> {
        confirm.map(|ConfirmBy::Operator| Confirmation {
            timeout: timeout_s.map_or(Self::TIMEOUT, Duration::from_secs_f64),
            if_no_operator: if_no_operator.unwrap_or_default(),
        })
    }
}

/// One stage of the run: a subtask, or one repetition of it.
#[derive(Debug, Clone, PartialEq)]
pub struct Stage {
    /// `gummies`, or `kinder#2` for the second repetition of `kinder`.
    pub id: String,
    /// The subtask id it comes from (`kinder`).
    pub subtask: String,
    /// 0-based position in execution order.
    pub index: usize,
    pub prompt: String,
    pub arm: String,
    /// Action dimensions the stage's arm owns, ascending.
    pub dims: Vec<usize>,
    pub threshold: f64,
    pub debounce: u32,
    /// `hold: work`: a hold's chunk is executed (see [`crate::spec::Hold`]).
    pub hold: crate::spec::Hold,
    pub min_stage_time: Duration,
    pub timeout: Duration,
    pub actions_per_chunk: usize,
    pub inference: Inference,
    pub faults: FaultHandling,
    /// The completion head file, as the task file names it (relative to the task file).
    pub head: Option<String>,
    /// The completion detector file, as the task file names it (relative to the task file).
    pub detector: Option<String>,
    pub on_timeout: Policy,
    pub on_failure: Policy,
    /// Named outputs its replies are expected to carry: those it declares and those the
    /// decisions after it read (an any-order group's scores).
    pub outputs: Vec<String>,
    /// The main part (a stage or group path) whose recovery this stage is in.
    pub recovers: Option<String>,
    /// `completion: {budget_s}`: the stage completes after this long, whatever `p` says.
    pub budget: Option<Duration>,
    /// `confirm: operator`: the operator confirms the completion before the run goes on.
    pub confirm: Option<Confirmation>,
    /// The branch of a parallel region the stage runs in (named after its arms).
    pub branch: Option<String>,
    /// `gate: {kind: evidence, ...}`: the evidence gate instead of threshold and debounce
    /// (boxed: it is rare, and its size would be in each of up to 100,000 stages).
    pub evidence: Option<Box<crate::spec::EvidenceGate>>,
}

/// How VLA faults are handled in a stage, resolved from the task file.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FaultHandling {
    pub reply_timeout: Duration,
    pub max_consecutive: u32,
    pub backoff: Duration,
    pub backoff_max: Duration,
    pub hold_at_limit: bool,
}

impl FaultHandling {
    pub(super) fn resolve(f: Faults) -> Self {
        let secs = |v: Option<f64>, d: f64| Duration::from_secs_f64(v.unwrap_or(d));
        FaultHandling {
            reply_timeout: secs(f.reply_timeout_s, 5.0),
            max_consecutive: f.max_consecutive.unwrap_or(3),
            backoff: secs(f.backoff_s, 0.2),
            backoff_max: secs(f.backoff_max_s, 2.0),
            hold_at_limit: f.on_limit == Some(OnLimit::Hold),
        }
    }

    /// The wait after the `n`-th fault in a row (1-based): doubling, capped.
    pub fn backoff_after(&self, n: u32) -> Duration {
        let factor = 2f64.powi(n.saturating_sub(1).min(30) as i32);
        self.backoff
            .mul_f64(factor)
            .min(self.backoff_max.max(self.backoff))
    }
}
