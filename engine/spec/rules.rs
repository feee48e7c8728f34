//! The types of `order`, `select`, `next` rules, their conditions, and `recover`.

use super::*;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Order {
    #[default]
    Listed,
    Any,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Select {
    #[default]
    Listed,
    State,
}

/// A conditional edge: when the item ends and `when` holds, go to `goto`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Rule {
    /// The condition; without one the rule always holds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub when: Option<Cond>,
    /// A stage or group id (or a path such as `dish#2/spinach`), `end` or `abort`.
    pub goto: String,
    /// Most times the rule may be taken in one run; required when it can jump backwards.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(range(min = 1, max = 1000))]
    pub max: Option<u32>,
    /// `confirm: operator`: when this rule is chosen the run waits, the robot at home, for the operator's `confirm` (go on) or `reject` (the stage again).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub confirm: Option<ConfirmBy>,
    /// Seconds a confirmation waits for the operator [default: 60].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(range(min = 0.0))]
    pub confirm_timeout_s: Option<f64>,
    /// What a confirmation does when no operator answers in time [default: abort].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub if_no_operator: Option<IfNoOperator>,
    #[serde(skip)]
    pub at: At,
    #[serde(skip)]
    pub goto_at: At,
}

/// A condition on how an item ended: its outcome, the attempt, the last reply's outputs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(untagged)]
pub enum Cond {
    Outcome(OutcomeCond),
    Attempt(AttemptCond),
    Output(OutputCond),
    All(AllCond),
    Any(AnyCond),
    Not(NotCond),
}

impl Cond {
    /// The conditions on outputs inside it, in the order written.
    pub fn outputs(&self) -> Vec<&OutputCond> {
        fn walk<'c>(c: &'c Cond, out: &mut Vec<&'c OutputCond>) {
            match c {
                Cond::Output(o) => out.push(o),
                Cond::All(a) => a.all.iter().for_each(|c| walk(c, out)),
                Cond::Any(a) => a.any.iter().for_each(|c| walk(c, out)),
                Cond::Not(n) => walk(&n.not, out),
                Cond::Outcome(_) | Cond::Attempt(_) => {}
            }
        }
        let mut out = Vec::new();
        walk(self, &mut out);
        out
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct OutcomeCond {
    pub outcome: OutcomeName,
}

/// How a stage ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum OutcomeName {
    Completion,
    Timeout,
    Failure,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct AttemptCond {
    pub attempt: Compare,
}

/// A comparison of an attempt number (1 for the first attempt); at least one bound.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Compare {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(range(min = 1, max = 1000))]
    pub at_least: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(range(min = 1, max = 1000))]
    pub at_most: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(range(min = 1, max = 1000))]
    pub equals: Option<u32>,
}

/// A named output of the stage's last reply against a bound: `{output: bowl_full, above: 0.5}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct OutputCond {
    pub output: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub above: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub below: Option<f64>,
    #[serde(skip)]
    pub at: At,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct AllCond {
    #[schemars(length(min = 1))]
    pub all: Vec<Cond>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct AnyCond {
    #[schemars(length(min = 1))]
    pub any: Vec<Cond>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct NotCond {
    pub not: Box<Cond>,
}

/// Recovery (Nav2's RecoveryNode): when the main part ends with one of `on`, `with` runs, then
/// the main part again; a successful recovery uses one retry, a failed one fails the main part.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Recover {
    /// The outcomes that start the recovery [default: timeout and failure].
    #[serde(default = "recover_on")]
    pub on: Vec<OutcomeName>,
    /// How many times the recovery may run [default: 1].
    #[serde(default = "one")]
    #[schemars(range(min = 1, max = 100))]
    pub retries: u32,
    /// The recovery: subtasks or groups, whose ids live under the main part's.
    #[schemars(length(min = 1))]
    pub with: Vec<Item>,
    #[serde(skip)]
    pub at: At,
}

pub(super) fn recover_on() -> Vec<OutcomeName> {
    vec![OutcomeName::Timeout, OutcomeName::Failure]
}
