//! What compiling finds wrong in a task file that the checks before it let through, and where
//! in the file it must change ([`CompileError::diagnostic`]).

use crate::spec::TaskFile;
use crate::spec::flow::Plan;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CompileError {
    #[error("stage `{0}` cannot be reached from the start")]
    Unreachable(String),
    #[error("the end cannot be reached from stage `{0}`")]
    NoWayOut(String),
    #[error("stages {0:?} form a cycle with an unbounded edge `{1}`")]
    UnboundedCycle(Vec<String>, String),
    #[error("no stage `{0}`")]
    UnknownStage(String),
    #[error("the start must have exactly one edge, found {0}")]
    BadStart(usize),
}

impl CompileError {
    /// The error as a diagnostic located where the task file must change: the stage it names
    /// (for a cycle, the rule without `max` on it, else its first stage); the file's start when
    /// it names nothing in the file. The checks before compiling catch what they can with
    /// their own locations; these are what is left.
    pub fn diagnostic(&self, task: &TaskFile) -> crate::spec::diag::Diagnostic {
        use crate::spec::diag::{Diagnostic, Span};
        let plan = Plan::new(&task.subtasks);
        let inst = |path: &str| plan.insts.iter().position(|i| i.path == path);
        let item_at = |path: &str| inst(path).map(|i| plan.insts[i].item.at());
        let message = self.to_string();
        let (span, label, help) = match self {
            CompileError::Unreachable(s) => (
                item_at(s),
                "never reached",
                "no edge leads here: a recovery whose `on` outcomes this stage cannot end with, or a rule that always goes elsewhere before it",
            ),
            CompileError::NoWayOut(s) => (
                item_at(s),
                "no way to the end",
                "every way from here loops back: give a rule `goto: end`, or a way on",
            ),
            CompileError::UnboundedCycle(stages, _) => {
                // The rule on the cycle that has no bound, where a `max` goes.
                let rule = stages.iter().find_map(|s| {
                    let i = inst(s)?;
                    let rules = plan.insts[i].item.next();
                    rules
                        .iter()
                        .zip(&plan.insts[i].targets)
                        .find_map(|(r, t)| match t {
                            Ok(crate::spec::flow::Target::Inst(t))
                                if r.max.is_none()
                                    && stages.iter().any(|s| {
                                        plan.insts[*t].path == *s
                                            || s.starts_with(&format!("{}/", plan.insts[*t].path))
                                    }) =>
                            {
                                Some(r.goto_at.0)
                            }
                            _ => None,
                        })
                });
                (
                    rule.or_else(|| stages.first().and_then(|s| item_at(s))),
                    "loops without a bound",
                    "add `max: N` to a rule on the loop: it is taken at most N times per run, so the run always ends",
                )
            }
            CompileError::UnknownStage(s) => (
                item_at(s),
                "unknown stage",
                "a target is a stage or group id, a path such as `dish#2/spinach`, `end` or `abort`",
            ),
            CompileError::BadStart(_) => (None, "here", "the task must start with one subtask"),
        };
        Diagnostic::new("graph", message, span.unwrap_or(Span::new(0, 0)), label).with_help(help)
    }
}
