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

use super::{Event, GateDecision};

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
                    let done = reply
                        .get("sim")
                        .and_then(|s| s.get("done"))
                        .and_then(|d| d.as_bool());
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

/// Entropy of values in [0, 1] over `bins` equal bins (numpy's edges: the last bin is closed).
pub fn entropy(values: &[f64], bins: usize, base: f64) -> f64 {
    if values.is_empty() || bins == 0 {
        return 0.0;
    }
    let mut counts = vec![0usize; bins];
    for &v in values {
        let v = v.clamp(0.0, 1.0);
        // numpy places a value on an edge in the bin to its right, except the last edge.
        let edges = |k: usize| k as f64 / bins as f64;
        let mut i = ((v * bins as f64) as usize).min(bins - 1);
        while i > 0 && v < edges(i) {
            i -= 1;
        }
        while i + 1 < bins && v >= edges(i + 1) {
            i += 1;
        }
        counts[i] += 1;
    }
    let n = values.len() as f64;
    let h: f64 = counts
        .iter()
        .filter(|&&c| c > 0)
        .map(|&c| {
            let q = c as f64 / n;
            -q * q.ln()
        })
        .sum();
    h / base.ln()
}

/// Two-sample KS statistic: the largest gap between the two empirical CDFs.
pub fn ks_statistic(a: &[f64], b: &[f64]) -> f64 {
    let mut a = a.to_vec();
    let mut b = b.to_vec();
    a.sort_by(f64::total_cmp);
    b.sort_by(f64::total_cmp);
    let (mut i, mut j, mut d) = (0usize, 0usize, 0f64);
    while i < a.len() && j < b.len() {
        let x = a[i].min(b[j]);
        while i < a.len() && a[i] <= x {
            i += 1;
        }
        while j < b.len() && b[j] <= x {
            j += 1;
        }
        d = d.max((i as f64 / a.len() as f64 - j as f64 / b.len() as f64).abs());
    }
    d
}

fn gcd(a: usize, b: usize) -> usize {
    if b == 0 { a } else { gcd(b, a % b) }
}

/// `P(D ≥ d)` for samples of sizes `m` and `n` under the null hypothesis: one minus the
/// fraction of the monotone lattice paths from (0, 0) to (m, n) that stay strictly inside
/// `|i/m − j/n| < d`. The fraction is carried as a probability (each step weighs the two ways
/// in), so no binomial coefficient ever overflows.
pub fn ks_pvalue(m: usize, n: usize, d: f64) -> f64 {
    if m == 0 || n == 0 {
        return 1.0;
    }
    let g = gcd(m, n);
    let lcm = (m / g) * n;
    // d is a multiple of 1/lcm; work with the integer h = d·lcm, as |i·n − j·m| < h·g.
    let h = (d * lcm as f64).round() as i64;
    if h <= 0 {
        return 1.0;
    }
    let limit = h * g as i64;
    let inside = |i: usize, j: usize| ((i * n) as i64 - (j * m) as i64).abs() < limit;
    // f[j]: fraction of paths to (i, j) that stayed inside, for the current column i.
    let mut f = vec![0.0f64; n + 1];
    f[0] = 1.0;
    for j in 1..=n {
        f[j] = if inside(0, j) { f[j - 1] } else { 0.0 };
    }
    for i in 1..=m {
        f[0] = if inside(i, 0) { f[0] } else { 0.0 };
        for j in 1..=n {
            f[j] = if inside(i, j) {
                let w = (i + j) as f64;
                (i as f64 / w) * f[j] + (j as f64 / w) * f[j - 1]
            } else {
                0.0
            };
        }
    }
    (1.0 - f[n]).clamp(0.0, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ks_pvalue_small_cases_by_hand() {
        // One value each: D is 1 whenever they differ, and every path touches the corner.
        assert_eq!(ks_pvalue(1, 1, 1.0), 1.0);
        // m = n = 2, D = 1: the paths that go all the way one way first: 2 of 6.
        assert!((ks_pvalue(2, 2, 1.0) - 2.0 / 6.0).abs() < 1e-15);
        assert_eq!(ks_pvalue(3, 4, 0.0), 1.0);
    }

    #[test]
    fn entropy_follows_numpy_edges() {
        // 0.1 sits on an edge: numpy puts it in the second bin.
        assert!((entropy(&[0.05, 0.1], 10, 2.0) - 1.0).abs() < 1e-12);
        assert_eq!(entropy(&[1.0, 0.95], 10, 2.0), 0.0);
    }
}
