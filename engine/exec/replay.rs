//! Resuming a run: the earlier run's decisions replayed through the same walk.
//!
//! A resumed run does not guess where to start. It walks the graph from its start exactly as
//! a fresh run does, and wherever the fresh run would run a stage, ask for a confirmation or
//! open a region, it takes what the earlier trace recorded instead: how each stage attempt
//! ended (its outcome, inferences, last `p` and outputs, its time), the operator's answers,
//! a region's branches. The guards, the edge counters (`max`), any-order progress, attempts
//! and retries are therefore those of the uninterrupted run, computed by the same code. The
//! replay records nothing and moves nothing; the run goes live, and is recorded, at the first
//! thing the earlier trace does not hold: the stage it was interrupted in (run again from its
//! start, as the same attempt), the confirmation it was waiting for (asked again), a region
//! it stopped in (its finished branches stay finished, the others go on from their first
//! stage not completed).
//!
//! The stage an earlier run ended on without a way on (no edge fired, a rule to `abort`, the
//! end) runs again: resuming an aborted run retries where it stopped.
//!
//! Invariant: where the replay reaches a different stage, attempt or region than the trace
//! recorded next (the task's decisions are not those of the earlier run), the run ends
//! `aborted` with that difference as its reason before anything moves.

use std::collections::{HashMap, VecDeque};
use std::time::Duration;

use super::*;
use crate::trace::Event;

/// An earlier run's record, as the walk replays it.
#[derive(Debug, Clone, Default)]
pub struct Replay {
    main: Record,
    /// Stages the earlier run completed, and those its ground truth (a simulator's `truth`
    /// events) says are done: the simulator's items that are done already.
    completed: Vec<String>,
    /// Where the earlier run stopped: the stage or region the resumed run goes live in.
    at: Option<String>,
    /// The earlier run's time at the point the resumed run takes it up.
    from: Duration,
    /// When the resumed run takes the earlier one up at the start of a stage attempt of the
    /// run's own walk: how many attempts the run's walk had started by then, that one included.
    live_stage: Option<usize>,
}

/// One walk's record: the run's, or one branch's in one pass through a region.
#[derive(Debug, Clone, Default)]
pub(super) struct Record {
    items: VecDeque<Item>,
    /// The item taken last, whose confirmations are answered from its answers.
    current: Option<Item>,
    /// Past the record: everything from here on runs and is recorded.
    live: bool,
}

#[derive(Debug, Clone)]
struct Item {
    what: What,
    /// How a stage attempt ended, once the trace shows it ended (`None`: it was cut short).
    end: Option<Recorded>,
    answers: VecDeque<Answered>,
    /// Confirmations asked (more than `answers`: one was pending when the run stopped).
    asked: usize,
    /// The transition that left it, if recorded, and when.
    left_to: Option<String>,
    t_left: Option<f64>,
    // What the trace showed of the attempt so far.
    t_started: f64,
    stop: Option<(String, f64)>,
    homed: bool,
    operated: Option<Operated>,
    halted: Option<String>,
    tally: Tally,
    duration_ms: Option<f64>,
}

#[derive(Debug, Clone)]
enum What {
    Stage {
        id: String,
        attempt: u32,
    },
    Region {
        id: String,
        branches: HashMap<String, Record>,
        joined: bool,
    },
}

#[derive(Debug, Clone)]
pub(super) enum Recorded {
    Done(Outcome),
    Operated(Operated),
    Halted(String),
}

#[derive(Debug, Clone)]
enum Answered {
    Go,
    Op(Operated),
}

/// A replayed stage attempt, as the walk goes on from it.
pub(super) enum Replayed {
    End(StageEnd),
    Halted(String),
}

impl Item {
    fn new(what: What, t_ms: f64) -> Item {
        Item {
            what,
            end: None,
            answers: VecDeque::new(),
            asked: 0,
            left_to: None,
            t_left: None,
            t_started: t_ms,
            stop: None,
            homed: false,
            operated: None,
            halted: None,
            tally: Tally::default(),
            duration_ms: None,
        }
    }

    fn name(&self) -> String {
        match &self.what {
            What::Stage { id, attempt: 1 } => format!("`{id}`"),
            What::Stage { id, attempt } => format!("`{id}` (attempt {attempt})"),
            What::Region { id, .. } => format!("region `{id}`"),
        }
    }

    /// Decides, from what the trace showed, whether and how the attempt ended.
    fn close(&mut self) {
        if let Some(why) = &self.halted {
            self.end = Some(Recorded::Halted(why.clone()));
            return;
        }
        if let Some(op) = &self.operated {
            if self.left_to.is_some() {
                self.end = Some(Recorded::Operated(op.clone()));
            }
            return;
        }
        let outcome = match self.stop.as_ref().map(|(r, _)| r.as_str()) {
            Some("completion" | "budget") => Outcome::Completed,
            Some("timeout") => Outcome::TimedOut,
            Some("fault") => Outcome::Failed,
            _ => return,
        };
        if self.homed {
            self.end = Some(Recorded::Done(outcome));
        }
    }

    /// Whether the walk would run this again rather than replay it: an attempt the earlier
    /// run ended on, with no way on (no edge fired, a rule to `abort` or the end) and no
    /// confirmation pending.
    fn ended_the_run(&self) -> bool {
        let pending = self.asked > self.answers.len();
        !pending && matches!(self.left_to.as_deref(), None | Some("abort" | "end"))
    }
}

impl Record {
    /// The item the walk reaches next, which must be `what`; `Ok(None)`: run it live.
    fn take(
        &mut self,
        expect: &str,
        matches: impl Fn(&What) -> bool,
    ) -> Result<Option<Item>, String> {
        if self.live {
            return Ok(None);
        }
        let Some(item) = self.items.pop_front() else {
            self.live = true;
            return Ok(None);
        };
        if !matches(&item.what) {
            self.live = true;
            return Err(format!(
                "cannot resume: the earlier run went on to {} here, but this run's decisions lead to {expect}",
                item.name()
            ));
        }
        Ok(Some(item))
    }

    /// The recorded end of this stage attempt, or `Ok(None)` to run it (from here on the walk
    /// is live).
    pub(super) fn stage(&mut self, id: &str, attempt: u32) -> Result<Option<Replayed>, String> {
        let expect = if attempt == 1 {
            format!("`{id}`")
        } else {
            format!("`{id}` (attempt {attempt})")
        };
        let same =
            |w: &What| matches!(w, What::Stage { id: i, attempt: a } if i == id && *a == attempt);
        let Some(item) = self.take(&expect, same)? else {
            return Ok(None);
        };
        let end = match &item.end {
            None => None,
            Some(Recorded::Halted(why)) => Some(Replayed::Halted(why.clone())),
            Some(Recorded::Done(o)) => Some(Replayed::End(StageEnd::Done {
                outcome: *o,
                tally: item.tally.clone(),
                elapsed: item.elapsed(),
            })),
            Some(Recorded::Operated(op)) => Some(Replayed::End(StageEnd::Operated {
                op: op.clone(),
                tally: item.tally.clone(),
                elapsed: item.elapsed(),
            })),
        };
        if end.is_none() {
            self.live = true;
        }
        self.current = Some(item);
        Ok(end)
    }

    /// The record of each branch of region `id` when it is replayed; `Ok(None)`: it runs live.
    /// A region the earlier run did not finish is live from its fork (its branches replay).
    pub(super) fn region(&mut self, id: &str) -> Result<Option<HashMap<String, Record>>, String> {
        let same = |w: &What| matches!(w, What::Region { id: i, .. } if i == id);
        let Some(mut item) = self.take(&format!("region `{id}`"), same)? else {
            return Ok(None);
        };
        let What::Region {
            branches, joined, ..
        } = &mut item.what
        else {
            unreachable!("matched a region")
        };
        let branches = std::mem::take(branches);
        if !*joined {
            self.live = true;
        }
        self.current = Some(item);
        Ok(Some(branches))
    }

    /// The recorded answer to the confirmation the walk asks for now; `None`: ask it (from
    /// here on the walk is live).
    pub(super) fn answer(&mut self) -> Option<Answer> {
        if self.live {
            return None;
        }
        match self.current.as_mut().and_then(|i| i.answers.pop_front()) {
            Some(Answered::Go) => Some(Answer::Go),
            Some(Answered::Op(op)) => Some(Answer::Op(op)),
            None => {
                self.live = true;
                None
            }
        }
    }

    pub(super) fn live(&self) -> bool {
        self.live
    }

    fn last(&mut self) -> Option<&mut Item> {
        self.items.back_mut()
    }
}

impl Item {
    fn elapsed(&self) -> Duration {
        let ms = self.duration_ms.unwrap_or_else(|| {
            self.stop
                .as_ref()
                .map_or(0.0, |(_, t)| (t - self.t_started).max(0.0))
        });
        Duration::from_secs_f64(ms.max(0.0) / 1000.0)
    }
}

impl Replay {
    /// Reads an earlier run's trace.
    pub fn from_events(events: &[Event]) -> Replay {
        let mut main = Record::default();
        let mut completed = Vec::new();
        // The region pass the run is in, by index into `main.items`.
        let mut pass: Option<usize> = None;
        for e in events {
            let branch = e.branch().map(str::to_owned);
            // The record an event belongs to: the run's, or a branch's in the open pass.
            let rec: &mut Record = match (&branch, pass) {
                (Some(b), Some(k)) => match &mut main.items[k].what {
                    What::Region { branches, .. } => branches.entry(b.clone()).or_default(),
                    What::Stage { .. } => &mut main,
                },
                _ => &mut main,
            };
            match e {
                Event::StageStarted {
                    t_ms,
                    stage,
                    attempt,
                    ..
                } => rec.items.push_back(Item::new(
                    What::Stage {
                        id: stage.clone(),
                        attempt: *attempt,
                    },
                    *t_ms,
                )),
                Event::Inference { n, p, outputs, .. } => {
                    if let Some(i) = rec.last() {
                        i.tally.inferences = *n;
                        i.tally.last_p = Some(*p);
                        i.tally.outputs.clone_from(outputs);
                    }
                }
                Event::Stop { t_ms, reason, .. } => {
                    if let Some(i) = rec.last() {
                        i.stop = Some((reason.clone(), *t_ms));
                        i.homed = false;
                    }
                }
                // The task's `end` motion leaves the robot where the task leaves it.
                Event::Home { .. } | Event::Finish { .. } => {
                    if let Some(i) = rec.last() {
                        i.homed = true;
                    }
                }
                Event::Halted { reason, .. } => {
                    if let Some(i) = rec.last() {
                        i.halted = Some(reason.clone());
                    }
                }
                Event::Confirmation { .. } => {
                    if let Some(i) = rec.last() {
                        i.asked += 1;
                    }
                }
                Event::NoOperator { then, .. } if then == "proceed" => {
                    if let Some(i) = rec.last() {
                        i.answers.push_back(Answered::Go);
                    }
                }
                Event::Operator {
                    action,
                    origin,
                    target,
                    accepted: true,
                    ..
                } => {
                    let Ok(action) = Action::parse(action, target.as_deref()) else {
                        continue;
                    };
                    let Some(i) = rec.last() else { continue };
                    let op = Operated {
                        action,
                        origin: origin.clone(),
                    };
                    if i.asked > i.answers.len() {
                        // The answer to the confirmation asked.
                        i.answers.push_back(match op.action {
                            Action::Confirm | Action::Done => Answered::Go,
                            _ => Answered::Op(op),
                        });
                    } else if matches!(
                        op.action,
                        Action::Done | Action::Skip | Action::Redo | Action::Goto(_)
                    ) && i.end.is_none()
                        && i.operated.is_none()
                    {
                        i.operated = Some(op);
                    }
                }
                Event::Transition {
                    t_ms,
                    from,
                    to,
                    reason,
                    duration_ms,
                    ..
                } => {
                    if matches!(reason.as_str(), "completion" | "operator") {
                        completed.push(from.clone());
                    }
                    if let Some(i) = rec.last() {
                        i.left_to = Some(to.clone());
                        i.t_left = Some(*t_ms);
                        i.duration_ms = Some(*duration_ms);
                        i.close();
                    }
                }
                Event::Truth { stage, what, .. } if what == "complete" => {
                    completed.push(stage.clone());
                }
                Event::Fork { t_ms, region, .. } if branch.is_none() => {
                    main.items.push_back(Item::new(
                        What::Region {
                            id: region.clone(),
                            branches: HashMap::new(),
                            joined: false,
                        },
                        *t_ms,
                    ));
                    pass = Some(main.items.len() - 1);
                }
                Event::Join { .. } => {
                    if let Some(k) = pass.take() {
                        if let What::Region { joined, .. } = &mut main.items[k].what {
                            *joined = true;
                        }
                    }
                }
                _ => {}
            }
        }
        // Attempts the trace shows ended but never left (a branch that failed, halted, or
        // stopped at a confirmation) are closed as far as the trace shows.
        let close_all = |r: &mut Record| {
            for i in &mut r.items {
                if i.end.is_none() {
                    i.close();
                }
            }
        };
        close_all(&mut main);
        let mut at = None;
        let mut from = 0.0;
        if let Some(last) = main.items.back_mut() {
            if last.ended_the_run() {
                // Run again: a stage from its start, a region from its fork (its branches'
                // finished work kept).
                last.end = None;
                last.left_to = None;
                if let What::Region { joined, .. } = &mut last.what {
                    *joined = false;
                }
            }
            from = match (&last.end, last.t_left) {
                (Some(_), Some(t)) => t,
                _ => last.t_started,
            };
            at = Some(match (&last.what, &last.left_to) {
                (What::Stage { .. }, Some(to)) if last.end.is_some() => {
                    to.trim_end_matches(":fork").to_owned()
                }
                (What::Region { joined: true, .. }, Some(to)) => {
                    to.trim_end_matches(":fork").to_owned()
                }
                (What::Stage { id, .. } | What::Region { id, .. }, _) => id.clone(),
            });
        }
        for i in &mut main.items {
            let What::Region {
                branches, joined, ..
            } = &mut i.what
            else {
                continue;
            };
            for b in branches.values_mut() {
                close_all(b);
                // In a region the run stopped in, a branch's last attempt without a way on
                // runs again; a finished region keeps its branches' endings.
                let Some(last) = b.items.back_mut() else {
                    continue;
                };
                let halted = matches!(last.end, Some(Recorded::Halted(_)));
                if !*joined && !halted && last.ended_the_run() {
                    last.end = None;
                }
            }
        }
        completed.sort();
        completed.dedup();
        let live_stage = match main.items.back() {
            Some(Item {
                what: What::Stage { .. },
                end: None,
                ..
            }) => Some(
                main.items
                    .iter()
                    .filter(|i| matches!(i.what, What::Stage { .. }))
                    .count(),
            ),
            _ => None,
        };
        Replay {
            main,
            completed,
            at,
            live_stage,
            from: Duration::from_secs_f64(from.max(0.0) / 1000.0),
        }
    }

    /// The earlier run's time at the point this run takes it up: the start of the stage
    /// attempt (or region) it runs again, or its last transition.
    pub fn from(&self) -> Duration {
        self.from
    }

    /// When this run takes the earlier one up at the start of a stage attempt of the run's
    /// own walk (not in a region, not at a confirmation): the number of stage attempts the
    /// run's walk had started by then, that one included.
    pub fn live_stage(&self) -> Option<usize> {
        self.live_stage
    }

    /// The stages the earlier run completed, and those its ground truth says were done
    /// (work a stage did before the run stopped in it); each once.
    pub fn completed(&self) -> &[String] {
        &self.completed
    }

    /// Where the resumed run goes live: the stage (or region) the earlier run stopped in, or
    /// the stage its last transition led to. `None`: the earlier run did nothing.
    pub fn resumes_at(&self) -> Option<&str> {
        self.at.as_deref()
    }

    pub(super) fn into_record(self) -> Record {
        self.main
    }
}
