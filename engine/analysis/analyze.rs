//! `seqrun analyze`: per-stage statistics of `p` from traces, as in the paper's Table I.
//!
//! For each stage (and over all stages): inferences, duration, how the stage ended, the entropy
//! of its `p` values, and the two-sample Kolmogorov–Smirnov statistic with its p-value between
//! the execution-phase and the completion-phase `p`.
//!
//! Definitions. Entropy: the `p` values are counted in `bins` equal bins of [0, 1] (the last one
//! closed, like numpy's `histogram`), and `−Σ q·log(q)` is taken over the non-empty bins, in
//! base `base` (`scipy.stats.entropy` of the counts). Phases: from the simulator's ground truth
//! when the trace has it (`reply.sim.done`: false is execution, true is completion), else from
//! the transition: the inferences that completed the stage (the last `debounce` ones, those with
//! `gate: complete` or `hold`) are the completion phase, the others the execution phase. KS: the
//! largest gap between the two empirical CDFs; its p-value is `P(D ≥ d)` under the null, computed
//! exactly by counting lattice paths (the method `scipy.stats.ks_2samp` uses by default for
//! samples of up to 10,000 values).

use serde::Serialize;

use crate::stats::{entropy, ks_pvalue, ks_statistic};
use crate::trace::{Event, GateDecision};

#[derive(Debug, Clone, Copy)]
pub struct Options {
    pub bins: usize,
    pub base: f64,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            bins: 10,
            base: 2.0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StageStats {
    pub stage: String,
    pub inferences: usize,
    pub duration_ms: f64,
    pub transition: Option<String>,
    pub entropy: f64,
    /// Inferences in the execution and the completion phase.
    pub execution: usize,
    pub completion: usize,
    pub ks: Option<f64>,
    pub ks_pvalue: Option<f64>,
    /// `truth` (simulator labels) or `transition`.
    pub phases_from: String,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Analysis {
    pub traces: usize,
    pub bins: usize,
    pub base: f64,
    pub stages: Vec<StageStats>,
    pub overall: StageStats,
}

struct Sample {
    p: f64,
    /// `Some(true)`: completion phase per ground truth.
    done: Option<bool>,
    gate: GateDecision,
}

#[derive(Default)]
struct Acc {
    samples: Vec<Sample>,
    duration_ms: f64,
    transition: Option<String>,
}

/// Analyses the events of one or more traces; stages with the same id are pooled.
pub fn analyze(traces: &[Vec<Event>], opts: Options) -> Analysis {
    let mut order: Vec<String> = Vec::new();
    let mut accs: std::collections::HashMap<String, Acc> = Default::default();
    for events in traces {
        for e in events {
            match e {
                Event::Inference {
                    stage,
                    p,
                    gate,
                    reply,
                    ..
                } => {
                    if !accs.contains_key(stage) {
                        order.push(stage.clone());
                    }
                    let done = crate::trace::sim_done(reply);
                    accs.entry(stage.clone()).or_default().samples.push(Sample {
                        p: *p,
                        done,
                        gate: *gate,
                    });
                }
                Event::Transition {
                    from,
                    reason,
                    duration_ms,
                    ..
                } => {
                    let acc = accs.entry(from.clone()).or_default();
                    acc.duration_ms += duration_ms;
                    acc.transition = Some(reason.clone());
                }
                _ => {}
            }
        }
    }
    let stages: Vec<StageStats> = order.iter().map(|id| stats(id, &accs[id], opts)).collect();
    let mut all = Acc::default();
    for id in &order {
        let a = &accs[id];
        all.duration_ms += a.duration_ms;
        all.samples.extend(a.samples.iter().map(|s| Sample {
            p: s.p,
            done: s.done,
            gate: s.gate,
        }));
    }
    let mut overall = stats("overall", &all, opts);
    overall.transition = None;
    Analysis {
        traces: traces.len(),
        bins: opts.bins,
        base: opts.base,
        stages,
        overall,
    }
}

fn stats(id: &str, acc: &Acc, opts: Options) -> StageStats {
    let ps: Vec<f64> = acc.samples.iter().map(|s| s.p).collect();
    let truth = acc.samples.iter().all(|s| s.done.is_some()) && !acc.samples.is_empty();
    let (mut exec, mut comp) = (Vec::new(), Vec::new());
    for s in &acc.samples {
        let completion = if truth {
            s.done == Some(true)
        } else {
            matches!(s.gate, GateDecision::Complete | GateDecision::Hold)
        };
        if completion {
            comp.push(s.p);
        } else {
            exec.push(s.p);
        }
    }
    let (ks, ks_pvalue) = if exec.is_empty() || comp.is_empty() {
        (None, None)
    } else {
        let d = ks_statistic(&exec, &comp);
        (Some(d), Some(ks_pvalue(exec.len(), comp.len(), d)))
    };
    StageStats {
        stage: id.to_owned(),
        inferences: ps.len(),
        duration_ms: acc.duration_ms,
        transition: acc.transition.clone(),
        entropy: entropy(&ps, opts.bins, opts.base),
        execution: exec.len(),
        completion: comp.len(),
        ks,
        ks_pvalue,
        phases_from: if truth { "truth" } else { "transition" }.into(),
    }
}
