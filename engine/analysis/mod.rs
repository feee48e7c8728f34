//! Post-run readers of traces: the run's summary against ground truth, `seqrun analyze`'s
//! statistics, `seqrun sweep`'s replay of other gate settings, the evidence gate's fitting,
//! plots and the HTML report.
//!
//! Everything here reads finished (or growing) traces and never runs anything: the executor
//! and the adapters below know nothing of it. Stage attempts are read from events by
//! [`attempts`] alone, and ground truth by [`crate::trace::sim_done`] alone.

pub mod analyze;
pub mod evidence;
pub mod html;
pub mod plot;
pub mod summary;
pub mod sweep;

pub use summary::Summary;

use std::time::Duration;

use crate::trace::Event;

/// One reply of a stage attempt, as its `inference` event recorded it.
#[derive(Debug, Clone, PartialEq)]
pub struct Reply {
    pub p: f64,
    /// Ground truth: whether the work was done (`None`: the trace has none).
    pub done: Option<bool>,
    /// Whether the robot worked (an `actions` event) between the reply before and this one,
    /// so between their observations: in either inference mode the actions recorded after a
    /// reply ran before the next observation.
    pub worked: bool,
    /// Time into the attempt.
    pub elapsed: Duration,
}

/// One stage attempt: from its `stage_started` to the `transition` that left it (or to the
/// next start of the same stage, or to the end of the trace).
#[derive(Debug, Clone, PartialEq)]
pub struct Attempt {
    pub stage: String,
    pub replies: Vec<Reply>,
    /// Left by a `completion` transition.
    pub completed: bool,
}

/// The stage attempts of a trace, in the order they ended. The branches of a parallel region
/// interleave their events: attempts are told apart by stage.
pub fn attempts(events: &[Event]) -> Vec<Attempt> {
    let mut out = Vec::new();
    // Each open attempt, with its start and whether the robot worked since its last reply.
    let mut open: Vec<(Attempt, f64, bool)> = Vec::new();
    let find =
        |open: &[(Attempt, f64, bool)], stage: &str| open.iter().position(|o| o.0.stage == stage);
    for e in events {
        match e {
            Event::StageStarted { stage, t_ms, .. } => {
                if let Some(k) = find(&open, stage) {
                    out.push(open.remove(k).0);
                }
                let a = Attempt {
                    stage: stage.clone(),
                    replies: Vec::new(),
                    completed: false,
                };
                open.push((a, *t_ms, false));
            }
            Event::Inference {
                stage,
                p,
                reply,
                t_ms,
                ..
            } => {
                if let Some(k) = find(&open, stage) {
                    let (a, start, worked) = &mut open[k];
                    a.replies.push(Reply {
                        p: *p,
                        done: crate::trace::sim_done(reply),
                        worked: std::mem::take(worked),
                        elapsed: Duration::from_secs_f64((t_ms - *start).max(0.0) / 1e3),
                    });
                }
            }
            Event::Actions { stage, steps, .. } if *steps > 0 => {
                if let Some(k) = find(&open, stage) {
                    open[k].2 = true;
                }
            }
            Event::Transition { from, reason, .. } => {
                if let Some(k) = find(&open, from) {
                    let mut a = open.remove(k).0;
                    a.completed = reason == "completion";
                    out.push(a);
                }
            }
            _ => {}
        }
    }
    out.extend(open.into_iter().map(|o| o.0));
    out
}
