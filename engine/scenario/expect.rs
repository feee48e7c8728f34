//! A scenario's expectations, checked against one run: each broken one is a sentence that
//! names the expectation, what the run did and what was expected.

use super::{Case, Expect};
use crate::compile::TaskGraph;
use crate::trace::Event;

/// Every expectation the run breaks, in the order the scenario lists its fields.
pub fn check(expect: &Expect, case: &Case, graph: &TaskGraph) -> Vec<String> {
    let mut out = Vec::new();
    let s = &case.summary;
    if let Some(want) = expect.outcome {
        let got = case.result.outcome.as_str();
        if got != want.as_str() {
            let why = case
                .result
                .reason
                .as_deref()
                .map_or(String::new(), |r| format!(" ({r})"));
            out.push(format!(
                "outcome: the run ended `{got}`{why}, expected `{}`",
                want.as_str()
            ));
        }
    }
    if let Some(want) = &expect.stages {
        let got = s.completed();
        if got != *want {
            let at = got
                .iter()
                .zip(want)
                .position(|(g, w)| g != w)
                .unwrap_or(got.len().min(want.len()));
            let detail = match (got.get(at), want.get(at)) {
                (Some(g), Some(w)) => format!("stage {} is `{g}`, expected `{w}`", at + 1),
                (None, Some(w)) => format!("the run completed {at}, the next expected is `{w}`"),
                (Some(g), None) => format!("`{g}` completed after the {at} expected"),
                (None, None) => String::new(),
            };
            out.push(format!(
                "stages: completed [{}], expected [{}]: {detail}",
                got.join(", "),
                want.join(", ")
            ));
        }
    }
    if expect.no_sequence_error && !s.sequence_errors.is_empty() {
        out.push(format!(
            "no_sequence_error: {} completed before the work was done (by ground truth)",
            s.sequence_errors
                .iter()
                .map(|x| format!("`{x}`"))
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    if expect.truly_done {
        let undone: Vec<String> = graph
            .stage_list()
            .filter(|st| st.recovers.is_none() && !case.truth.packed.contains(&st.id))
            .map(|st| format!("`{}`", st.id))
            .collect();
        if !undone.is_empty() {
            out.push(format!(
                "truly_done: the work of {} was never done (by ground truth)",
                undone.join(", ")
            ));
        }
    }
    let started = |id: &str| {
        case.events
            .iter()
            .filter(|e| matches!(e, Event::StageStarted { stage, .. } if stage == id))
            .count()
    };
    for id in &expect.visits {
        if started(id) == 0 {
            out.push(format!("visits: `{id}` never started"));
        }
    }
    for id in &expect.never_visits {
        let n = started(id);
        if n > 0 {
            out.push(format!(
                "never_visits: `{id}` started {}",
                if n == 1 {
                    "once".to_owned()
                } else {
                    format!("{n} times")
                }
            ));
        }
    }
    let taken: Vec<(&str, &str)> = case
        .events
        .iter()
        .filter_map(|e| match e {
            Event::Transition { from, to, .. } => Some((from.as_str(), to.as_str())),
            _ => None,
        })
        .collect();
    for t in &expect.transitions {
        let (from, to) = t.split_once(" -> ").unwrap_or((t, ""));
        if !taken.contains(&(from, to)) {
            let went: Vec<&str> = taken
                .iter()
                .filter(|(f, _)| *f == from)
                .map(|(_, to)| *to)
                .collect();
            let instead = if went.is_empty() {
                format!("no transition left `{from}`")
            } else {
                format!("`{from}` went to {}", quoted(&went))
            };
            out.push(format!("transitions: `{t}` was never taken; {instead}"));
        }
    }
    if !expect.max_inferences.is_empty() {
        let mut attempts: std::collections::HashMap<&str, u32> = Default::default();
        for e in &case.events {
            let Event::Transition {
                from, inferences, ..
            } = e
            else {
                continue;
            };
            let k = attempts.entry(from.as_str()).or_default();
            *k += 1;
            let limit = expect
                .max_inferences
                .get(from.as_str())
                .or_else(|| expect.max_inferences.get("*"));
            if let Some(&limit) = limit {
                if *inferences > limit {
                    out.push(format!(
                        "max_inferences: `{from}` took {inferences} inferences in attempt {k}, \
                         at most {limit} expected"
                    ));
                }
            }
        }
    }
    out
}

fn quoted(ids: &[&str]) -> String {
    ids.iter()
        .map(|x| format!("`{x}`"))
        .collect::<Vec<_>>()
        .join(", ")
}
