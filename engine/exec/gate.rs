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
//! of work in progress, completing at `ln(horizon / early)` (see [`EvidenceGate`]). With an
//! onset model (`onset`, `parts`) it is a change-point detector instead: the posterior over
//! when the work gets done, completing when the work is in progress with probability at most
//! `early` (see [`Onset`]).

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
    /// With an `onset` model the decision is the change-point posterior's instead of the CUSUM.
    onset: Option<Onset>,
    /// `hold: work`: a hold's chunk is executed, so the work goes on after it too.
    holds_work: bool,
}

/// The evidence gate with an `onset` model: a change-point detector. The model: the first done
/// reply of an attempt is reply `D` (counting the replies the robot worked on after, not the
/// holds), drawn from `onset`, whose last weight is spread over as many replies again with a
/// geometric tail (hazard one over its length) and then lumped as "later"; a reply `n < D` is
/// drawn from the histogram of `parts` for its part of the work, `n / D` (equal parts), a reply
/// `n >= D` from `done`, and the "later" lump's replies from `progress`. The gate keeps the
/// posterior over `D` and completes when the posterior probability that the work is still in
/// progress is at most `early`. Under the model that bounds the probability of an early
/// completion by `early`: whenever it completes, the chance that it is early is at most that.
#[derive(Debug, Clone, PartialEq)]
pub struct Onset {
    early: f64,
    /// Posterior over `D` = 0, 1, ..., and the last entry "later", before the next reply.
    post: Vec<f64>,
    /// Likelihood of each bin: once done, in each part of the work, and for "later".
    done: Vec<f64>,
    parts: Vec<Vec<f64>>,
    later: Vec<f64>,
    /// Replies so far whose observation came after the robot worked since the one before.
    n: usize,
    /// Pipelined: the robot works during a request's flight on the chunk of the reply before,
    /// so a hold stops it one observation later than in synchronous mode.
    pipelined: bool,
    /// Whether the robot went on working after each of the last two replies (the newest
    /// first): the decision was to execute its chunk.
    went_on: [bool; 2],
}

impl Onset {
    fn new(spec: &EvidenceGate, progress: &[f64], done: &[f64]) -> Self {
        let total: f64 = spec.onset.iter().sum();
        let last = spec.onset.len() - 1;
        let mut post: Vec<f64> = spec.onset[..last].iter().map(|w| w / total).collect();
        // The last weight ("that many or more"): a geometric tail as long again, then "later".
        let mut tail = spec.onset[last] / total;
        let hazard = 1.0 / spec.onset.len() as f64;
        for _ in 0..spec.onset.len() {
            post.push(tail * hazard);
            tail *= 1.0 - hazard;
        }
        post.push(tail);
        let norm = |v: &[f64]| -> Vec<f64> {
            let total: f64 = v.iter().sum();
            v.iter().map(|x| (x / total).max(FLOOR)).collect()
        };
        let parts = if spec.parts.is_empty() {
            vec![progress.to_vec()]
        } else {
            spec.parts.iter().map(|h| norm(h)).collect()
        };
        Onset {
            early: spec.early,
            post,
            done: done.to_vec(),
            parts,
            later: progress.to_vec(),
            n: 0,
            pipelined: false,
            went_on: [false; 2],
        }
    }

    /// The posterior after one more reply in bin `b`; whether the stage completes.
    /// `worked`: whether the robot worked between the previous reply's observation and this
    /// one's (`None`: as the gate's own decisions imply, see [`Onset::went_on`]).
    fn add(&mut self, b: usize, worked: Option<bool>) -> bool {
        let implied = if self.pipelined {
            self.went_on[1]
        } else {
            self.went_on[0]
        };
        if worked.unwrap_or(implied) {
            self.n += 1;
        }
        let (n, k) = (self.n, self.parts.len());
        let later = self.post.len() - 1;
        for (d, x) in self.post[..later].iter_mut().enumerate() {
            *x *= if n >= d {
                self.done[b]
            } else {
                self.parts[(n * k / d).min(k - 1)][b]
            };
        }
        self.post[later] *= self.later[b];
        let z: f64 = self.post.iter().sum();
        if z > 0.0 && z.is_finite() {
            self.post.iter_mut().for_each(|x| *x /= z);
        }
        self.not_done() <= self.early
    }

    /// The gate's decision on the last reply: whether the robot goes on working (its chunk is
    /// executed; not after a hold, when the robot stands still).
    fn went_on(&mut self, yes: bool) {
        self.went_on = [yes, self.went_on[0]];
    }

    /// The posterior probability that the work is still in progress (`D` after the last
    /// reply).
    fn not_done(&self) -> f64 {
        let later = self.post.len() - 1;
        self.post[(self.n + 1).min(later)..].iter().sum()
    }

    /// The log-odds that the work is done, as the trace records it.
    fn log_odds(&self) -> f64 {
        let nd = self.not_done();
        let d = (1.0 - nd).max(f64::MIN_POSITIVE);
        (d / nd.max(f64::MIN_POSITIVE)).ln()
    }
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
        let onset = (spec.onset.len() >= 2).then(|| Onset::new(spec, &prog, &done));
        Evidence {
            llr: done.iter().zip(&prog).map(|(d, p)| (d / p).ln()).collect(),
            done: done.clone(),
            boundary: (f64::from(spec.horizon.max(1)) / spec.early).ln().max(0.0),
            sum: 0.0,
            onset,
            holds_work: false,
        }
    }

    fn bin(&self, p: f64) -> usize {
        let k = self.llr.len();
        ((p.clamp(0.0, 1.0) * k as f64) as usize).min(k - 1)
    }

    /// `ln(horizon / early)`: the sum at which the stage completes; with an onset model the
    /// log-odds of done at which it completes, `ln((1 - early) / early)`.
    pub fn boundary(&self) -> f64 {
        match &self.onset {
            Some(o) => ((1.0 - o.early) / o.early).ln(),
            None => self.boundary,
        }
    }

    /// Replies of a steady done `p` to complete: from no evidence, or with an onset model
    /// after [`Evidence::onset_prefix`] (the timing the model expects). `None`: such a stream
    /// does not complete within 100,000 replies.
    pub fn replies_when_done(&self, p: f64) -> Option<u32> {
        if self.onset.is_none() {
            return self.replies_to_complete(p);
        }
        let (mut e, _) = self.onset_prefix();
        (1..=100_000).find(|_| e.add(p, true, Some(true)).1)
    }

    /// An onset model's gate after the replies before its most likely onset, each of the most
    /// likely `p` of the first part of the work: the state in which work done on time finds
    /// it, and that `p`.
    pub fn onset_prefix(&self) -> (Evidence, f64) {
        let mode = |v: &[f64]| {
            v.iter()
                .enumerate()
                .max_by(|a, b| a.1.total_cmp(b.1))
                .map_or(0, |(i, _)| i)
        };
        let mut e = self.clone();
        let Some(o) = &self.onset else {
            return (e, 0.0);
        };
        let later = o.post.len() - 1;
        let far = (mode(&o.parts[0]) as f64 + 0.5) / self.llr.len() as f64;
        for _ in 0..mode(&o.post[..later]) {
            e.add(far, true, Some(true));
        }
        (e, far)
    }

    /// The evidence one reply of this `p` adds: `ln(done / progress)` of its bin.
    pub fn llr(&self, p: f64) -> f64 {
        self.llr[self.bin(p)]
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
    ///
    /// With an onset model the bound is for work that gets done at the model's most likely
    /// onset after replies of the most likely `p` far from done: each done reply raises the
    /// log-odds of done by at least `ln(done / the largest in-progress histogram)` of its bin
    /// (hypotheses turning done on the way only raise it more), so by Wald's identity the mean
    /// is at most `(boundary - log-odds before + largest term) / mean term`.
    pub fn done_replies_bound(&self) -> Option<f64> {
        if let Some(o) = &self.onset {
            let (before, _) = self.onset_prefix();
            let terms: Vec<f64> = (0..self.done.len())
                .map(|b| {
                    let worst = o.parts.iter().map(|h| h[b]).fold(o.later[b], f64::max);
                    (self.done[b] / worst).ln()
                })
                .collect();
            let total: f64 = self.done.iter().sum();
            let mean: f64 = self
                .done
                .iter()
                .zip(&terms)
                .map(|(q, l)| q / total * l)
                .sum();
            let top = terms.iter().copied().fold(0.0f64, f64::max);
            return (mean > 0.0).then(|| (self.boundary() - before.sum + top) / mean);
        }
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

    /// The evidence after one more reply: the reply's own log-likelihood ratio, and whether
    /// the stage completes (the CUSUM reached the boundary, or with an onset model the
    /// posterior of work in progress fell to `early`). Before the minimum stage time
    /// (`counts: false`) the onset model still counts the reply, since its prior is in
    /// replies from the start, but nothing completes.
    fn add(&mut self, p: f64, counts: bool, worked: Option<bool>) -> (f64, bool) {
        let (b, l) = (self.bin(p), self.llr(p));
        if let Some(o) = &mut self.onset {
            let complete = o.add(b, worked) && counts;
            self.sum = o.log_odds();
            // Only a reply whose chunk is executed moves the work on (not a hold, unless
            // holds work).
            o.went_on(!complete && (self.holds_work || l <= 0.0 || !counts));
            return (l, complete);
        }
        if !counts {
            return (l, false);
        }
        self.sum = (self.sum + l).max(0.0);
        (l, self.sum >= self.boundary)
    }

    /// One more reply after the robot worked since the last one, at or after the minimum
    /// stage time: whether the stage completes.
    pub fn observe(&mut self, p: f64) -> bool {
        self.add(p, true, Some(true)).1
    }

    /// Whether the gate decides by an onset model.
    pub fn has_onset(&self) -> bool {
        self.onset.is_some()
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

    /// For a pipelined stage: the robot works during a request's flight on the reply before
    /// (an onset model counts the work by it).
    pub fn pipelined(mut self, yes: bool) -> Self {
        if let Rule::Evidence(Evidence { onset: Some(o), .. }) = &mut self.rule {
            o.pipelined = yes;
        }
        self
    }

    /// `hold: work`: the robot works on a hold's chunk (the executor executes it), which an
    /// onset model counts as work.
    pub fn holds_work(mut self, yes: bool) -> Self {
        if let Rule::Evidence(e) = &mut self.rule {
            e.holds_work = yes;
        }
        self
    }

    /// The gate of a stage: on a time budget (`completion: {budget_s}`) `p` never completes
    /// it, since the budget does.
    pub fn for_stage(stage: &crate::compile::Stage) -> Self {
        match (&stage.evidence, stage.budget) {
            (Some(e), None) => Gate::evidence(e, stage.min_stage_time)
                .pipelined(stage.inference == crate::spec::Inference::Pipelined)
                .holds_work(stage.hold == crate::spec::Hold::Work),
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
        self.decide(p, elapsed, None)
    }

    /// Decides on a recorded reply, `worked`: whether the robot worked between the previous
    /// reply's observation and this one's in the recording (an onset model counts the work by
    /// it instead of by its own decisions, which may differ from the recorded ones).
    pub fn replay(&mut self, p: f64, elapsed: Duration, worked: bool) -> GateDecision {
        self.decide(p, elapsed, Some(worked))
    }

    fn decide(&mut self, p: f64, elapsed: Duration, worked: Option<bool>) -> GateDecision {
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
            // Before the minimum stage time no evidence is gathered (an onset model counts
            // the reply, and nothing is held).
            Rule::Evidence(e) if early => {
                if e.onset.is_some() {
                    e.add(p, false, worked);
                }
                GateDecision::Continue
            }
            Rule::Evidence(e) => match e.add(p, true, worked) {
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
            onset: Vec::new(),
            parts: Vec::new(),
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

    /// An onset model: done at reply 4 (or, rarely, later), `p` high in both parts of the
    /// work.
    fn onset_spec() -> EvidenceGate {
        EvidenceGate {
            onset: vec![0.001, 0.001, 0.001, 0.001, 1.0, 0.001],
            parts: vec![spec().progress, spec().progress],
            ..spec()
        }
    }

    fn worked(g: &Gate) -> usize {
        match &g.rule {
            Rule::Evidence(Evidence { onset: Some(o), .. }) => o.n,
            _ => panic!("not an onset gate"),
        }
    }

    #[test]
    fn onset_completes_when_the_posterior_of_work_in_progress_is_at_most_early() {
        let mut g = Gate::evidence(&onset_spec(), Duration::ZERO);
        let t = Duration::from_secs(1);
        // Done by the fifth reply (four worked on before it): a low one there completes
        // at once, the prior being sure of the timing.
        let got: Vec<GateDecision> = [0.97, 0.97, 0.97, 0.97, 0.02]
            .iter()
            .map(|&p| g.observe(p, t))
            .collect();
        assert_eq!(got, [Continue, Continue, Continue, Continue, Complete]);
        let boundary = Evidence::new(&onset_spec()).boundary();
        assert!((boundary - (0.999f64 / 0.001).ln()).abs() < 1e-12);
        assert!(g.sum().unwrap() >= boundary);
        // A low `p` long before the onset only holds.
        let mut g = Gate::evidence(&onset_spec(), Duration::ZERO);
        assert_eq!(g.observe(0.97, t), Continue);
        assert_eq!(g.observe(0.02, t), Hold);
        assert_eq!(g.observe(0.02, t), Hold);
        assert_eq!(g.observe(0.97, t), Continue);
    }

    #[test]
    fn onset_counts_the_work_the_robot_did_after_each_reply() {
        let t = Duration::from_secs(1);
        // Synchronous: a hold's chunk is not executed, so the next observation is of the same
        // scene.
        let mut g = Gate::evidence(&onset_spec(), Duration::ZERO);
        let mut counts = Vec::new();
        for p in [0.97, 0.97, 0.02, 0.97, 0.97] {
            g.observe(p, t);
            counts.push(worked(&g));
        }
        assert_eq!(counts, [0, 1, 2, 2, 3]);
        // Pipelined: the robot works during a request's flight on the reply before, so a
        // hold stops it one observation later, and the second reply is of the start too.
        let mut g = Gate::evidence(&onset_spec(), Duration::ZERO).pipelined(true);
        let mut counts = Vec::new();
        for p in [0.97, 0.97, 0.02, 0.97, 0.97, 0.97] {
            g.observe(p, t);
            counts.push(worked(&g));
        }
        assert_eq!(counts, [0, 0, 1, 2, 2, 3]);
        // With `hold: work` a hold's chunk is executed: the reply after it is of work done.
        let mut g = Gate::evidence(&onset_spec(), Duration::ZERO).holds_work(true);
        let mut counts = Vec::new();
        for p in [0.97, 0.97, 0.02, 0.97, 0.97] {
            assert_ne!(g.observe(p, t), Complete);
            counts.push(worked(&g));
        }
        assert_eq!(counts, [0, 1, 2, 3, 4]);
        // Replayed on a recording, the recording says.
        let mut g = Gate::evidence(&onset_spec(), Duration::ZERO);
        g.replay(0.97, t, false);
        g.replay(0.02, t, true);
        g.replay(0.97, t, true);
        assert_eq!(worked(&g), 2);
    }

    #[test]
    fn onset_counts_replies_before_the_minimum_stage_time_without_completing() {
        let mut g = Gate::evidence(&onset_spec(), Duration::from_secs(5));
        for _ in 0..8 {
            assert_eq!(g.observe(0.01, Duration::from_secs(1)), Continue);
        }
        assert_eq!(worked(&g), 7);
        assert_eq!(g.observe(0.01, Duration::from_secs(5)), Complete);
    }

    #[test]
    fn a_threshold_gate_has_no_evidence() {
        assert_eq!(Gate::new(0.2, 1, Duration::ZERO).sum(), None);
    }
}
