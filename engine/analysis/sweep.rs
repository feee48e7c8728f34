//! `seqrun sweep`: replays the recorded `p` of every stage attempt under other thresholds and
//! debounce settings, and counts the transitions that would have come early, late or never.
//!
//! The reference point of an attempt is the first inference whose ground truth says the work is
//! done (`reply.sim.done`), or, without ground truth, the inference that completed the stage in
//! the recording. A setting `(τ, k)` transitions where the executor's own [`Gate`] would have:
//! at the first inference that ends a run of `k` inferences in a row with `p < τ`. Before the reference it is *early* (a sequence error), after
//! it *late* by that many inferences, and if the recording ends first, *never* (within what was
//! recorded: the robot stopped at the recorded transition, so nothing later is known).

use serde::Serialize;

use std::time::Duration;

use crate::exec::Gate;
use crate::trace::{Event, GateDecision};

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Setting {
    pub threshold: f64,
    pub debounce: u32,
    pub early: u32,
    pub late: u32,
    /// Mean lateness of the late transitions, in inferences.
    pub mean_late: f64,
    pub never: u32,
    pub on_time: u32,
    pub recommended: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Sweep {
    /// Stage attempts replayed.
    pub attempts: usize,
    /// Of those, how many had ground truth.
    pub with_truth: usize,
    pub settings: Vec<Setting>,
}

/// An attempt as the sweep replays it: its replies and its reference inference.
struct Attempt {
    replies: Vec<super::Reply>,
    reference: Option<usize>,
}

/// The stage attempts of a trace that have replies, with their reference inference; and how
/// many of them have ground truth for every reply.
fn attempts(events: &[Event]) -> (Vec<Attempt>, usize) {
    let mut truth = 0;
    let out = super::attempts(events)
        .into_iter()
        .filter(|a| !a.replies.is_empty())
        .map(|a| {
            let has_truth = a.replies.iter().all(|r| r.done.is_some());
            truth += usize::from(has_truth);
            let reference = if has_truth {
                a.replies.iter().position(|r| r.done == Some(true))
            } else if a.completed {
                Some(a.replies.len() - 1)
            } else {
                None
            };
            Attempt {
                replies: a.replies,
                reference,
            }
        })
        .collect();
    (out, truth)
}

/// Counts replayed transitions against their reference inference, as every replay judges
/// them: early (before the work was done, or with no reference at all), on time, late (by how
/// many inferences) or never (within what was recorded).
#[derive(Debug, Default, Clone, Copy, PartialEq)]
pub struct Judged {
    pub early: u32,
    pub on_time: u32,
    pub late: u32,
    pub never: u32,
    lateness: usize,
}

impl Judged {
    pub fn add(&mut self, at: Option<usize>, reference: Option<usize>) {
        match (at, reference) {
            (None, _) => self.never += 1,
            // Left before the work was ever done.
            (Some(_), None) => self.early += 1,
            (Some(t), Some(r)) if t < r => self.early += 1,
            (Some(t), Some(r)) if t == r => self.on_time += 1,
            (Some(t), Some(r)) => {
                self.late += 1;
                self.lateness += t - r;
            }
        }
    }

    /// Mean lateness of the late transitions, in inferences.
    pub fn mean_late(&self) -> f64 {
        if self.late == 0 {
            0.0
        } else {
            self.lateness as f64 / f64::from(self.late)
        }
    }
}

/// Where the executor's own gate at `(τ, k)` would have completed the attempt.
fn transition_at(replies: &[super::Reply], threshold: f64, debounce: u32) -> Option<usize> {
    let mut gate = Gate::new(threshold, debounce, Duration::ZERO);
    replies
        .iter()
        .position(|r| gate.replay(r.p, r.elapsed, r.worked) == GateDecision::Complete)
}

pub fn sweep(traces: &[Vec<Event>], thresholds: &[f64], debounces: &[u32]) -> Sweep {
    let mut all = Vec::new();
    let mut with_truth = 0;
    for t in traces {
        let (a, truth) = attempts(t);
        with_truth += truth;
        all.extend(a);
    }
    let mut settings = Vec::new();
    for &k in debounces {
        for &tau in thresholds {
            let mut s = Setting {
                threshold: tau,
                debounce: k,
                early: 0,
                late: 0,
                mean_late: 0.0,
                never: 0,
                on_time: 0,
                recommended: false,
            };
            let mut j = Judged::default();
            for a in &all {
                j.add(transition_at(&a.replies, tau, k), a.reference);
            }
            (s.early, s.on_time, s.late, s.never) = (j.early, j.on_time, j.late, j.never);
            s.mean_late = j.mean_late();
            settings.push(s);
        }
    }
    // No early transitions first, then the fewest that never come, then the least lateness.
    let best = settings
        .iter()
        .enumerate()
        .filter(|(_, s)| s.early == 0)
        .min_by(|(_, a), (_, b)| {
            let total = |s: &Setting| s.mean_late * f64::from(s.late);
            (a.never, total(a))
                .partial_cmp(&(b.never, total(b)))
                .unwrap_or(std::cmp::Ordering::Equal)
        })
        .map(|(i, _)| i);
    if let Some(i) = best {
        settings[i].recommended = true;
    }
    Sweep {
        attempts: all.len(),
        with_truth,
        settings,
    }
}

/// `0.05..0.5:0.05` (inclusive, with a step) or a single value.
pub fn parse_thresholds(s: &str) -> Result<Vec<f64>, String> {
    let bad = || format!("`{s}`: expected START..END:STEP (such as 0.05..0.5:0.05) or one value");
    let Some((range, step)) = s.split_once(':') else {
        let v: f64 = s.parse().map_err(|_| bad())?;
        return Ok(vec![v]);
    };
    let (a, b) = range.split_once("..").ok_or_else(bad)?;
    let (a, b, step): (f64, f64, f64) = (
        a.parse().map_err(|_| bad())?,
        b.parse().map_err(|_| bad())?,
        step.parse().map_err(|_| bad())?,
    );
    if step.is_nan() || step <= 0.0 || a > b || !(0.0..=1.0).contains(&a) || b > 1.0 {
        return Err(bad());
    }
    let n = ((b - a) / step + 1e-9).floor() as usize;
    // Rounded so that 0.1 + 0.2 prints as 0.3.
    Ok((0..=n)
        .map(|i| ((a + step * i as f64) * 1e9).round() / 1e9)
        .collect())
}

/// `1..3` (inclusive) or a single value.
pub fn parse_debounce(s: &str) -> Result<Vec<u32>, String> {
    let bad = || format!("`{s}`: expected START..END (such as 1..3) or one value");
    match s.split_once("..") {
        None => Ok(vec![s.parse().ok().filter(|&v| v > 0).ok_or_else(bad)?]),
        Some((a, b)) => {
            let (a, b): (u32, u32) = (a.parse().map_err(|_| bad())?, b.parse().map_err(|_| bad())?);
            if a == 0 || a > b || b > 100 {
                return Err(bad());
            }
            Ok((a..=b).collect())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_parse() {
        assert_eq!(parse_thresholds("0.1..0.3:0.1").unwrap(), [0.1, 0.2, 0.3]);
        assert_eq!(parse_thresholds("0.2").unwrap(), [0.2]);
        assert!(parse_thresholds("0.3..0.1:0.1").is_err());
        assert_eq!(parse_debounce("1..3").unwrap(), [1, 2, 3]);
        assert!(parse_debounce("0").is_err());
    }

    #[test]
    fn replay_finds_the_first_run_of_lows() {
        let ps: Vec<super::super::Reply> = [0.9, 0.15, 0.9, 0.1, 0.05]
            .iter()
            .map(|&p| super::super::Reply {
                p,
                done: None,
                worked: true,
                elapsed: Duration::from_secs(1),
            })
            .collect();
        assert_eq!(transition_at(&ps, 0.2, 1), Some(1));
        assert_eq!(transition_at(&ps, 0.2, 2), Some(4));
        assert_eq!(transition_at(&ps, 0.01, 1), None);
    }
}
