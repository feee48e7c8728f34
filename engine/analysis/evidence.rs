//! Calibrating the evidence gate from recorded traces (`seqrun sweep --fit-gate`).
//!
//! The evidence gate's model (see [`crate::spec::EvidenceGate`]) is one histogram of `p` per
//! phase: replies while the work is in progress, and replies once it is done. Here both are
//! counted from traces: with ground truth (`reply.sim.done`, the simulator's) each reply goes to
//! its true phase; without it, a stage attempt's replies before the one that completed it count
//! as in progress and that one as done (a robot's traces: the operator's or the recorded
//! transition's word stands in for the truth). Counts get half a count per bin (Jeffreys), so
//! a bin never seen in a phase has a small weight rather than none. The horizon is the longest
//! run of in-progress replies of one attempt in the traces.
//!
//! The onset model (`--onset`) is counted from the same attempts: the first done reply's
//! place (counting only replies after which the robot worked: an `actions` event between them)
//! and each earlier reply's `p` in its part of the work.
//!
//! Replies after the first done one of an attempt are what says how fast a gate can be: a
//! recording whose stages ended at the first low `p` holds few of them. Record the traces to
//! fit from with a lenient gate or fixed budgets (`--completion budget=S`) so that each stage
//! runs on after its work is done.

use serde::Serialize;

use crate::exec::gate::Evidence;
use crate::spec::EvidenceGate;
use crate::trace::Event;

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Fit {
    pub bins: usize,
    /// Replies counted in each phase.
    pub progress_replies: u64,
    pub done_replies: u64,
    /// Whether the phases came from ground truth (else from the recorded transitions).
    pub from_truth: bool,
    /// The longest run of in-progress replies in one stage attempt.
    pub longest_progress: u32,
    /// The histograms, normalised, six decimals.
    pub progress: Vec<f64>,
    pub done: Vec<f64>,
    /// The onset model (see [`crate::exec::gate::Onset`]): how many replies the robot worked
    /// on came before the first done one in each attempt that got done (the last bin: more
    /// than any seen), and `p` in each of [`PARTS`] equal parts of the work before done,
    /// normalised, six decimals.
    pub onset: Vec<f64>,
    pub parts: Vec<Vec<f64>>,
}

impl Fit {
    /// The task file's gate for this model and error rate.
    pub fn gate(&self, early: f64) -> EvidenceGate {
        EvidenceGate {
            early,
            horizon: self.longest_progress.max(1),
            progress: self.progress.clone(),
            done: self.done.clone(),
            onset: Vec::new(),
            parts: Vec::new(),
        }
    }

    /// The gate with its onset model: a change-point detector (see
    /// [`crate::exec::gate::Onset`]).
    pub fn onset_gate(&self, early: f64) -> EvidenceGate {
        EvidenceGate {
            onset: self.onset.clone(),
            parts: self.parts.clone(),
            ..self.gate(early)
        }
    }

    /// The `gate:` block for a task file, with the onset model or without it.
    pub fn yaml(&self, early: f64, with_onset: bool) -> String {
        let list = |v: &[f64]| {
            v.iter()
                .map(|x| format!("{x}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        let g = if with_onset {
            self.onset_gate(early)
        } else {
            self.gate(early)
        };
        let mut out = format!(
            "gate:\n  kind: evidence\n  early: {early}\n  horizon: {}\n  # {} replies in progress, {} done ({}); {} bins over [0, 1]\n  progress: [{}]\n  done: [{}]\n",
            g.horizon,
            self.progress_replies,
            self.done_replies,
            if self.from_truth {
                "phases from ground truth"
            } else {
                "phases from the recorded transitions"
            },
            self.bins,
            list(&g.progress),
            list(&g.done)
        );
        if with_onset {
            out.push_str(&format!(
                "  # replies worked on before the first done one: 0, 1, ... {}, more\n  onset: [{}]\n  # p in {} equal parts of the work before done\n  parts:\n",
                g.onset.len().saturating_sub(2),
                list(&g.onset),
                g.parts.len()
            ));
            for h in &g.parts {
                out.push_str(&format!("    - [{}]\n", list(h)));
            }
        }
        out
    }
}

/// One stage attempt's replies: `p`, its phase (`Some(true)`: done; `None`: not known) and
/// whether the robot worked between the reply before and this one (see [`super::Reply`]).
type Replies = Vec<(f64, Option<bool>, bool)>;

/// The replies of each stage attempt, in order. Without ground truth the reply that completed
/// an attempt stands for its done phase.
fn attempts(events: &[Event]) -> Vec<Replies> {
    super::attempts(events)
        .into_iter()
        .map(|a| {
            let mut r: Replies = a.replies.iter().map(|r| (r.p, r.done, r.worked)).collect();
            if a.completed {
                if let Some(last) = r.last_mut().filter(|l| l.1.is_none()) {
                    last.1 = Some(true);
                }
            }
            r
        })
        .collect()
}

/// Parts of the work the onset model's histograms of `p` are fitted for.
pub const PARTS: usize = 20;

fn bin(p: f64, bins: usize) -> usize {
    ((p.clamp(0.0, 1.0) * bins as f64) as usize).min(bins - 1)
}

/// Fits the two histograms from traces.
pub fn fit(traces: &[Vec<Event>], bins: usize) -> Result<Fit, String> {
    if !(2..=200).contains(&bins) {
        return Err(format!("--bins must be 2 to 200, got {bins}"));
    }
    let mut prog = vec![0u64; bins];
    let mut done = vec![0u64; bins];
    let mut parts = vec![vec![0u64; bins]; PARTS];
    // Replies of attempts never done: of no known part, so in `progress` only.
    let mut onsets: Vec<usize> = Vec::new();
    let mut truth = true;
    let mut longest = 0u32;
    for t in traces {
        for a in attempts(t) {
            // The onset counts the replies whose observation came after the robot worked
            // since the one before (not after a hold), as the gate does.
            let mut worked = Vec::with_capacity(a.len());
            let mut count = 0usize;
            for r in &a {
                count += usize::from(r.2);
                worked.push(count);
            }
            let first_done = a.iter().position(|r| r.1 == Some(true));
            onsets.extend(first_done.map(|d| worked[d]));
            if let Some(d) = first_done {
                for (n, (p, ..)) in a.iter().enumerate().take(d) {
                    let part = (worked[n] * PARTS / worked[d].max(1)).min(PARTS - 1);
                    parts[part][bin(*p, bins)] += 1;
                }
            }
            let mut run = 0u32;
            for (p, phase, _) in a {
                if phase.is_none() {
                    truth = false;
                }
                if phase == Some(true) {
                    done[bin(p, bins)] += 1;
                } else {
                    prog[bin(p, bins)] += 1;
                    run += 1;
                    longest = longest.max(run);
                }
            }
        }
    }
    let (np, nd): (u64, u64) = (prog.iter().sum(), done.iter().sum());
    if np == 0 || nd == 0 {
        return Err(format!(
            "the traces hold {np} replies of work in progress and {nd} of work done: \
             both phases are needed"
        ));
    }
    let norm = |c: &[u64]| -> Vec<f64> {
        let total = c.iter().sum::<u64>() as f64 + 0.5 * c.len() as f64;
        c.iter()
            .map(|&x| ((x as f64 + 0.5) / total * 1e6).round() / 1e6)
            .collect()
    };
    // Bins 0 to the latest onset seen, and one for later ones.
    let mut onset = vec![0u64; onsets.iter().max().map_or(0, |&m| m + 1) + 1];
    for d in onsets {
        onset[d] += 1;
    }
    Ok(Fit {
        bins,
        progress_replies: np,
        done_replies: nd,
        from_truth: truth,
        longest_progress: longest,
        progress: norm(&prog),
        done: norm(&done),
        onset: norm(&onset),
        parts: parts.iter().map(|h| norm(h)).collect(),
    })
}

/// One evidence setting replayed over the recorded attempts.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Replayed {
    pub early_setting: f64,
    pub boundary: f64,
    /// Replies of a steady done `p` (the done histogram's most likely bin) to complete.
    pub replies_when_done: Option<u32>,
    pub early: u32,
    pub on_time: u32,
    pub late: u32,
    pub mean_late: f64,
    pub never: u32,
    pub recommended: bool,
}

/// Replays the evidence gate of `fit` at each `early` setting over the traces' attempts,
/// judged like the threshold sweep (early before the first done reply, late after it, never
/// within the recording); the fastest setting with no early transition is recommended.
pub fn replay(traces: &[Vec<Event>], fit: &Fit, settings: &[f64], onset: bool) -> Vec<Replayed> {
    let all: Vec<Replies> = traces.iter().flat_map(|t| attempts(t)).collect();
    let mut rows: Vec<Replayed> = settings
        .iter()
        .map(|&early| {
            let spec = if onset {
                fit.onset_gate(early)
            } else {
                fit.gate(early)
            };
            let probe = Evidence::new(&spec);
            let peak = fit
                .done
                .iter()
                .enumerate()
                .max_by(|a, b| a.1.total_cmp(b.1))
                .map_or(0, |(i, _)| i);
            let mut r = Replayed {
                early_setting: early,
                boundary: probe.boundary(),
                replies_when_done: probe.replies_when_done((peak as f64 + 0.5) / fit.bins as f64),
                early: 0,
                on_time: 0,
                late: 0,
                mean_late: 0.0,
                never: 0,
                recommended: false,
            };
            let mut j = super::sweep::Judged::default();
            for a in &all {
                let mut g = crate::exec::Gate::evidence(&spec, std::time::Duration::ZERO);
                let at = a.iter().position(|(p, _, worked)| {
                    g.replay(*p, std::time::Duration::from_secs(1), *worked)
                        == crate::trace::GateDecision::Complete
                });
                j.add(at, a.iter().position(|r| r.1 == Some(true)));
            }
            (r.early, r.on_time, r.late, r.never) = (j.early, j.on_time, j.late, j.never);
            r.mean_late = j.mean_late();
            r
        })
        .collect();
    let best = rows
        .iter()
        .enumerate()
        .filter(|(_, r)| r.early == 0)
        .min_by(|(_, a), (_, b)| {
            let cost = |r: &Replayed| (r.never, r.mean_late * f64::from(r.late));
            cost(a)
                .partial_cmp(&cost(b))
                .unwrap_or(std::cmp::Ordering::Equal)
        })
        .map(|(i, _)| i);
    if let Some(i) = best {
        rows[i].recommended = true;
    }
    rows
}
