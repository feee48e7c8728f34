//! A region's join as data: from how its branches have ended so far, whether the ones still
//! running are halted (and why), and the region's outcome. Pure (no robot, clock or trace),
//! so that every policy is a unit test and a new one is a change here and in the compiler.

use crate::compile::{Outcome, Region};
use crate::spec::BranchFailure;

/// How a branch ended, as the join counts it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ending {
    /// Its walk reached the region's join with every stage done.
    Completed,
    /// It aborted, failed, or its trace failed.
    Failed,
    /// The region halted it.
    Halted,
}

/// Why the branches still running are halted: the reason their `halted` events give.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Halt {
    /// Enough branches completed (`join all met`).
    Met(String),
    /// A branch failed under `on_failure: halt`.
    BranchFailed(String),
    /// Too few branches are left to meet the join.
    Unmeetable(String),
}

impl std::fmt::Display for Halt {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Halt::Met(rule) => write!(f, "join {rule} met"),
            Halt::BranchFailed(name) => write!(f, "branch `{name}` failed"),
            Halt::Unmeetable(rule) => write!(f, "join {rule} can no longer be met"),
        }
    }
}

/// The join of one run of a region.
#[derive(Debug, Clone)]
pub struct Join {
    needed: usize,
    rule: String,
    on_failure: BranchFailure,
    names: Vec<String>,
    ended: Vec<Option<Ending>>,
}

impl Join {
    pub fn of(region: &Region) -> Self {
        Join::new(
            region.needed,
            region.join_rule.describe(),
            region.on_failure,
            region.branches.iter().map(|b| b.name.clone()).collect(),
        )
    }

    /// `needed` of the branches `names` must complete; `rule` is how the task file said so.
    pub fn new(needed: usize, rule: String, on_failure: BranchFailure, names: Vec<String>) -> Self {
        let n = names.len();
        Join {
            needed,
            rule,
            on_failure,
            names,
            ended: vec![None; n],
        }
    }

    /// Branch `k` ended so: whether the branches still running are to be halted, and why.
    /// `None` also once no branch is running.
    pub fn ended(&mut self, k: usize, how: Ending) -> Option<Halt> {
        self.ended[k] = Some(how);
        let running = self.ended.iter().filter(|e| e.is_none()).count();
        if running == 0 {
            return None;
        }
        let done = self.completed();
        if done >= self.needed {
            Some(Halt::Met(self.rule.clone()))
        } else if how == Ending::Failed && self.on_failure == BranchFailure::Halt {
            Some(Halt::BranchFailed(self.names[k].clone()))
        } else if done + running < self.needed {
            Some(Halt::Unmeetable(self.rule.clone()))
        } else {
            None
        }
    }

    /// The region's outcome: completed when enough of its branches did.
    pub fn outcome(&self) -> Outcome {
        if self.completed() >= self.needed {
            Outcome::Completed
        } else {
            Outcome::Failed
        }
    }

    fn completed(&self) -> usize {
        self.ended
            .iter()
            .filter(|e| **e == Some(Ending::Completed))
            .count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn join(needed: usize, rule: &str, on_failure: BranchFailure, n: usize) -> Join {
        let names = (0..n).map(|k| format!("b{k}")).collect();
        Join::new(needed, rule.into(), on_failure, names)
    }

    #[test]
    fn all_waits_for_every_branch_and_halts_the_rest_when_one_fails() {
        let mut j = join(2, "all", BranchFailure::Halt, 2);
        assert_eq!(j.ended(1, Ending::Completed), None);
        // The last one: nothing left to halt.
        assert_eq!(j.ended(0, Ending::Completed), None);
        assert_eq!(j.outcome(), Outcome::Completed);

        let mut j = join(2, "all", BranchFailure::Halt, 2);
        let halt = j.ended(0, Ending::Failed).unwrap();
        assert_eq!(halt, Halt::BranchFailed("b0".into()));
        assert_eq!(halt.to_string(), "branch `b0` failed");
        assert_eq!(j.ended(1, Ending::Halted), None);
        assert_eq!(j.outcome(), Outcome::Failed);
    }

    #[test]
    fn all_with_continue_halts_once_the_join_cannot_be_met() {
        // `continue` does not halt for the failure itself, but `all` can no longer be met.
        let mut j = join(2, "all", BranchFailure::Continue, 2);
        let halt = j.ended(0, Ending::Failed).unwrap();
        assert_eq!(halt.to_string(), "join all can no longer be met");
    }

    #[test]
    fn any_is_met_by_the_first_branch_to_complete() {
        let mut j = join(1, "any", BranchFailure::Continue, 3);
        // A failure leaves two that may still complete.
        assert_eq!(j.ended(2, Ending::Failed), None);
        let halt = j.ended(1, Ending::Completed).unwrap();
        assert_eq!(halt.to_string(), "join any met");
        assert_eq!(j.ended(0, Ending::Halted), None);
        assert_eq!(j.outcome(), Outcome::Completed);
    }

    #[test]
    fn at_least_counts_completions_and_the_branches_still_running() {
        let mut j = join(2, "at_least 2", BranchFailure::Continue, 3);
        assert_eq!(j.ended(0, Ending::Completed), None);
        // One done, one failed, one running: two are still possible.
        assert_eq!(j.ended(1, Ending::Failed), None);
        assert_eq!(j.ended(2, Ending::Failed), None);
        assert_eq!(j.outcome(), Outcome::Failed);

        let mut j = join(2, "at_least 2", BranchFailure::Continue, 3);
        assert_eq!(j.ended(0, Ending::Failed), None);
        let halt = j.ended(1, Ending::Failed).unwrap();
        assert_eq!(halt, Halt::Unmeetable("at_least 2".into()));
        // Under `halt` too, a completion that meets the join halts the rest as met.
        let mut j = join(1, "any", BranchFailure::Halt, 3);
        assert_eq!(j.ended(0, Ending::Completed), Some(Halt::Met("any".into())));
    }
}
