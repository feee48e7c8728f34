//! The completion gate: turns the stream of `p` values of a stage into decisions.
//!
//! `p` is the probability that the subtask is still in progress. The gate completes the stage
//! when `p < threshold` for `debounce` inferences in a row (1: the first one, as in the paper),
//! counting only inferences made after `min_stage_time`. A low `p` that does not complete the
//! stage yet (debounce) is a *hold*: its chunk is not executed, since the model believes the
//! subtask is done. A low `p` before `min_stage_time` is ignored: the chunk is executed.

use std::time::Duration;

use crate::trace::GateDecision;

#[derive(Debug, Clone)]
pub struct Gate {
    threshold: f64,
    debounce: u32,
    min_time: Duration,
    below: u32,
}

impl Gate {
    pub fn new(threshold: f64, debounce: u32, min_time: Duration) -> Self {
        Gate {
            threshold,
            debounce: debounce.max(1),
            min_time,
            below: 0,
        }
    }

    /// The gate of a stage: on a time budget (`completion: {budget_s}`) `p` never completes
    /// it, since the budget does.
    pub fn for_stage(stage: &crate::compile::Stage) -> Self {
        let threshold = if stage.budget.is_some() {
            0.0
        } else {
            stage.threshold
        };
        Gate::new(threshold, stage.debounce, stage.min_stage_time)
    }

    /// Decides on one inference's `p`, made `elapsed` into the stage.
    pub fn observe(&mut self, p: f64, elapsed: Duration) -> GateDecision {
        if p >= self.threshold || elapsed < self.min_time {
            self.below = 0;
            return GateDecision::Continue;
        }
        self.below += 1;
        if self.below >= self.debounce {
            GateDecision::Complete
        } else {
            GateDecision::Hold
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use GateDecision::*;

    fn run(g: &mut Gate, ps: &[f64]) -> Vec<GateDecision> {
        ps.iter()
            .map(|&p| g.observe(p, Duration::from_secs(10)))
            .collect()
    }

    #[test]
    fn single_low_p_completes_by_default() {
        let mut g = Gate::new(0.2, 1, Duration::ZERO);
        assert_eq!(
            run(&mut g, &[0.9, 0.5, 0.19]),
            [Continue, Continue, Complete]
        );
    }

    #[test]
    fn threshold_is_strict() {
        let mut g = Gate::new(0.2, 1, Duration::ZERO);
        assert_eq!(run(&mut g, &[0.2]), [Continue]);
    }

    #[test]
    fn debounce_needs_consecutive_lows_and_a_high_resets() {
        let mut g = Gate::new(0.2, 3, Duration::ZERO);
        assert_eq!(
            run(&mut g, &[0.1, 0.1, 0.9, 0.1, 0.1, 0.1]),
            [Hold, Hold, Continue, Hold, Hold, Complete]
        );
    }

    #[test]
    fn low_p_before_min_stage_time_is_ignored() {
        let mut g = Gate::new(0.2, 1, Duration::from_secs(2));
        assert_eq!(g.observe(0.05, Duration::from_secs(1)), Continue);
        assert_eq!(g.observe(0.05, Duration::from_secs(2)), Complete);
    }
}
