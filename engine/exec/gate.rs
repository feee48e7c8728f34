//! The completion gate: turns the stream of `p` values of a stage into decisions.
//!
//! `p` is the probability that the subtask is still in progress. The gate completes the stage
//! when `p < threshold` for `debounce` inferences in a row (1: the first one, as in the paper),
//! counting only inferences made after `min_stage_time`. A low `p` that does not complete the
//! stage yet (debounce) is a *hold*: its chunk is not executed, since the model believes the
//! subtask is done. A low `p` before `min_stage_time` is ignored: the chunk is executed.
//!
//! The evidence gate (`gate: {kind: evidence}`) weighs every reply instead of counting low
//! ones: a CUSUM of the log-likelihood ratio of `p` between a phase model of work done and one
//! of work in progress, completing at `ln(horizon / early)` (see [`EvidenceGate`]).

use std::time::Duration;

use crate::spec::EvidenceGate;
use crate::trace::GateDecision;

#[derive(Debug, Clone)]
pub struct Gate {
    min_time: Duration,
    rule: Rule,
}

#[derive(Debug, Clone)]
enum Rule {
    Threshold {
        threshold: f64,
        debounce: u32,
        below: u32,
    },
    Evidence(Evidence),
}

/// The evidence gate's state: the log-likelihood ratio of each bin of `p`, the boundary and
/// the CUSUM so far (see [`EvidenceGate`] for the model).
#[derive(Debug, Clone, PartialEq)]
pub struct Evidence {
    llr: Vec<f64>,
    /// The done histogram, normalised: what the model says replies look like once done.
    done: Vec<f64>,
    boundary: f64,
    sum: f64,
}

/// Weight below which a bin counts as this much (a bin never seen in a phase would otherwise
/// give an infinite ratio).
const FLOOR: f64 = 1e-6;

impl Evidence {
    pub fn new(spec: &EvidenceGate) -> Self {
        let norm = |v: &[f64]| -> Vec<f64> {
            let total: f64 = v.iter().sum();
            v.iter().map(|x| (x / total).max(FLOOR)).collect()
        };
        let (prog, done) = (norm(&spec.progress), norm(&spec.done));
        Evidence {
            llr: done.iter().zip(&prog).map(|(d, p)| (d / p).ln()).collect(),
            done: done.clone(),
            boundary: (f64::from(spec.horizon.max(1)) / spec.early).ln().max(0.0),
            sum: 0.0,
        }
    }

    /// `ln(horizon / early)`: the sum at which the stage completes.
    pub fn boundary(&self) -> f64 {
        self.boundary
    }

    /// The evidence one reply of this `p` adds: `ln(done / progress)` of its bin.
    pub fn llr(&self, p: f64) -> f64 {
        let k = self.llr.len();
        let bin = ((p.clamp(0.0, 1.0) * k as f64) as usize).min(k - 1);
        self.llr[bin]
    }

    /// Replies of a constant `p` after which the stage completes, from no evidence: the bound
    /// the gate states for a stream that is done. `None`: such a stream never completes it.
    pub fn replies_to_complete(&self, p: f64) -> Option<u32> {
        let l = self.llr(p);
        (l > 0.0).then(|| (self.boundary / l).ceil().max(1.0) as u32)
    }

    /// The bound the gate states for work that is done, under its own model: the mean number
    /// of replies to complete is at most `(boundary + largest term) / mean term` (Wald's
    /// identity; the CUSUM stops no later than the plain sum would). `None` when done replies
    /// do not gather evidence on average (a model that cannot tell the phases apart).
    pub fn done_replies_bound(&self) -> Option<f64> {
        let total: f64 = self.done.iter().sum();
        let mean: f64 = self
            .done
            .iter()
            .zip(&self.llr)
            .map(|(q, l)| q / total * l)
            .sum();
        let top = self.llr.iter().copied().fold(0.0f64, f64::max);
        (mean > 0.0).then(|| (self.boundary + top) / mean)
    }

    /// The probability of each bin once the work is done (the model's).
    pub fn done_bins(&self) -> &[f64] {
        &self.done
    }

    /// The CUSUM after one more reply; whether it reached the boundary.
    fn add(&mut self, p: f64) -> (f64, bool) {
        let l = self.llr(p);
        self.sum = (self.sum + l).max(0.0);
        (l, self.sum >= self.boundary)
    }
}

impl Gate {
    pub fn new(threshold: f64, debounce: u32, min_time: Duration) -> Self {
        Gate {
            min_time,
            rule: Rule::Threshold {
                threshold,
                debounce: debounce.max(1),
                below: 0,
            },
        }
    }

    /// An evidence gate (see [`EvidenceGate`]).
    pub fn evidence(spec: &EvidenceGate, min_time: Duration) -> Self {
        Gate {
            min_time,
            rule: Rule::Evidence(Evidence::new(spec)),
        }
    }

    /// The gate of a stage: on a time budget (`completion: {budget_s}`) `p` never completes
    /// it, since the budget does.
    pub fn for_stage(stage: &crate::compile::Stage) -> Self {
        match (&stage.evidence, stage.budget) {
            (Some(e), None) => Gate::evidence(e, stage.min_stage_time),
            (_, Some(_)) => Gate::new(0.0, stage.debounce, stage.min_stage_time),
            (None, None) => Gate::new(stage.threshold, stage.debounce, stage.min_stage_time),
        }
    }

    /// The evidence gathered so far, for an evidence gate.
    pub fn sum(&self) -> Option<f64> {
        match &self.rule {
            Rule::Evidence(e) => Some(e.sum),
            Rule::Threshold { .. } => None,
        }
    }

    /// Decides on one inference's `p`, made `elapsed` into the stage.
    pub fn observe(&mut self, p: f64, elapsed: Duration) -> GateDecision {
        let early = elapsed < self.min_time;
        match &mut self.rule {
            Rule::Threshold {
                threshold,
                debounce,
                below,
            } => {
                if p >= *threshold || early {
                    *below = 0;
                    return GateDecision::Continue;
                }
                *below += 1;
                if *below >= *debounce {
                    GateDecision::Complete
                } else {
                    GateDecision::Hold
                }
            }
            // Before the minimum stage time no evidence is gathered.
            Rule::Evidence(_) if early => GateDecision::Continue,
            Rule::Evidence(e) => match e.add(p) {
                (_, true) => GateDecision::Complete,
                // This reply says done, the evidence is not yet enough: hold.
                (l, false) if l > 0.0 => GateDecision::Hold,
                _ => GateDecision::Continue,
            },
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

    /// Ten bins: in progress `p` is high (a few dips near 0), done it is low.
    fn spec() -> EvidenceGate {
        EvidenceGate {
            early: 0.001,
            horizon: 250,
            progress: vec![5.0, 1.0, 1.0, 1.0, 1.0, 1.0, 2.0, 5.0, 20.0, 63.0],
            done: vec![70.0, 20.0, 5.0, 2.0, 1.0, 1.0, 0.5, 0.25, 0.125, 0.125],
        }
    }

    #[test]
    fn evidence_completes_when_the_sum_reaches_the_boundary_it_states() {
        let e = Evidence::new(&spec());
        assert!((e.boundary() - (250.0f64 / 0.001).ln()).abs() < 1e-12);
        // A reply in the lowest bin adds ln(0.7 / 0.05).
        assert!((e.llr(0.03) - (0.70f64 / 0.05).ln()).abs() < 1e-9);
        let n = e.replies_to_complete(0.03).unwrap();
        assert_eq!(n, (e.boundary() / e.llr(0.03)).ceil() as u32);
        let mut g = Gate::evidence(&spec(), Duration::ZERO);
        let got: Vec<GateDecision> = (0..n)
            .map(|_| g.observe(0.03, Duration::from_secs(1)))
            .collect();
        assert!(got[..n as usize - 1].iter().all(|d| *d == Hold), "{got:?}");
        assert_eq!(got[n as usize - 1], Complete);
        assert_eq!(e.replies_to_complete(0.97), None);
    }

    #[test]
    fn evidence_of_a_dip_is_held_and_undone_by_the_replies_after_it() {
        let mut g = Gate::evidence(&spec(), Duration::ZERO);
        let t = Duration::from_secs(1);
        assert_eq!(g.observe(0.97, t), Continue);
        assert_eq!(g.sum(), Some(0.0), "the sum never goes below 0");
        assert_eq!(g.observe(0.02, t), Hold);
        assert!(g.sum().unwrap() > 0.0);
        assert_eq!(g.observe(0.95, t), Continue);
        assert_eq!(g.observe(0.96, t), Continue);
        assert_eq!(g.sum(), Some(0.0));
    }

    #[test]
    fn no_evidence_is_gathered_before_the_minimum_stage_time() {
        let mut g = Gate::evidence(&spec(), Duration::from_secs(2));
        for _ in 0..50 {
            assert_eq!(g.observe(0.01, Duration::from_secs(1)), Continue);
        }
        assert_eq!(g.sum(), Some(0.0));
    }

    #[test]
    fn a_threshold_gate_has_no_evidence() {
        assert_eq!(Gate::new(0.2, 1, Duration::ZERO).sum(), None);
    }
}
