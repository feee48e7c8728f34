//! How two traces differ, in a task author's terms: the simulator's settings, the order of
//! stage attempts, how each attempt ended (at which inference, why, where to), the run's
//! outcome; and, when all of that is the same, the first events that differ, field by field.
//!
//! It reads both traces as JSON lines rather than as [`crate::trace::Event`]s, so that a
//! snapshot written by another version of seqrun, with events or fields this one does not
//! know, is still compared rather than rejected.

use serde_json::Value;

/// At most this many lines: the first differences are the ones that explain the rest.
const MAX_LINES: usize = 12;

/// The differences between an accepted trace (`old`) and a new one, one sentence each, the
/// new value first: "kinder#2 completed at inference 12, was 11". Empty when they are equal.
pub fn diff(old: &str, new: &str) -> Vec<String> {
    if old == new {
        return Vec::new();
    }
    let (a, b) = (View::read(old), View::read(new));
    let mut out = Vec::new();
    settings(&a, &b, &mut out);
    attempts(&a, &b, &mut out);
    outcome(&a, &b, &mut out);
    if out.is_empty() {
        events(&a, &b, &mut out);
    }
    if out.is_empty() {
        // Equal as JSON, different as text (spacing, an unparsable line): say where.
        let at = old
            .lines()
            .zip(new.lines())
            .position(|(x, y)| x != y)
            .unwrap_or(old.lines().count().min(new.lines().count()));
        out.push(format!("line {} of the trace differs", at + 1));
    }
    if out.len() > MAX_LINES {
        let more = out.len() - MAX_LINES;
        out.truncate(MAX_LINES);
        out.push(format!("... and {more} more differences"));
    }
    out
}

/// A trace, as the parts the comparison looks at.
struct View {
    events: Vec<Value>,
    attempts: Vec<Attempt>,
}

/// One attempt of a stage: from its `stage_started` to its `transition`.
struct Attempt {
    stage: String,
    branch: Option<String>,
    attempt: u64,
    threshold: Option<f64>,
    prompt: Option<String>,
    /// The inferences counted in the trace while it ran.
    inferences: u64,
    end: Option<End>,
}

struct End {
    reason: String,
    to: String,
    inferences: u64,
    duration_ms: Option<f64>,
}

fn text(v: &Value, k: &str) -> Option<String> {
    v.get(k).and_then(Value::as_str).map(str::to_owned)
}

impl View {
    fn read(trace: &str) -> View {
        let events: Vec<Value> = trace
            .lines()
            .filter(|l| !l.trim().is_empty())
            .map(|l| serde_json::from_str(l).unwrap_or(Value::Null))
            .collect();
        let mut attempts: Vec<Attempt> = Vec::new();
        let open = |attempts: &Vec<Attempt>, stage: &str, branch: &Option<String>| {
            attempts
                .iter()
                .rposition(|a| a.stage == stage && a.branch == *branch && a.end.is_none())
        };
        for e in &events {
            let branch = text(e, "branch");
            match e.get("event").and_then(Value::as_str) {
                Some("stage_started") => attempts.push(Attempt {
                    stage: text(e, "stage").unwrap_or_default(),
                    branch,
                    attempt: e.get("attempt").and_then(Value::as_u64).unwrap_or(1),
                    threshold: e.get("threshold").and_then(Value::as_f64),
                    prompt: text(e, "prompt"),
                    inferences: 0,
                    end: None,
                }),
                Some("inference") => {
                    let stage = text(e, "stage").unwrap_or_default();
                    if let Some(i) = open(&attempts, &stage, &branch) {
                        attempts[i].inferences += 1;
                    }
                }
                Some("transition") => {
                    let from = text(e, "from").unwrap_or_default();
                    if let Some(i) = open(&attempts, &from, &branch) {
                        let inferences = e
                            .get("inferences")
                            .and_then(Value::as_u64)
                            .unwrap_or(attempts[i].inferences);
                        attempts[i].end = Some(End {
                            reason: text(e, "reason").unwrap_or_default(),
                            to: text(e, "to").unwrap_or_default(),
                            inferences,
                            duration_ms: e.get("duration_ms").and_then(Value::as_f64),
                        });
                    }
                }
                _ => {}
            }
        }
        View { events, attempts }
    }

    fn first(&self, kind: &str) -> Option<&Value> {
        self.events
            .iter()
            .find(|e| e.get("event").and_then(Value::as_str) == Some(kind))
    }
}

/// The task's stages and the simulator's settings, from `run_started`.
fn settings(a: &View, b: &View, out: &mut Vec<String>) {
    let (Some(x), Some(y)) = (a.first("run_started"), b.first("run_started")) else {
        return;
    };
    if x.get("stages") != y.get("stages") {
        let list = |v: &Value| {
            v.get("stages")
                .and_then(Value::as_array)
                .map(|s| {
                    s.iter()
                        .filter_map(Value::as_str)
                        .collect::<Vec<_>>()
                        .join(", ")
                })
                .unwrap_or_default()
        };
        out.push(format!(
            "the task's stages are [{}], were [{}]",
            list(y),
            list(x)
        ));
    }
    for k in ["task", "file", "seed"] {
        if x.get(k) != y.get(k) {
            out.push(format!(
                "run_started: {k} {}, was {}",
                show(y.get(k)),
                show(x.get(k))
            ));
        }
    }
    if let (Some(Value::Object(sx)), Some(Value::Object(sy))) = (x.get("sim"), y.get("sim")) {
        let mut keys: Vec<&String> = sx.keys().chain(sy.keys()).collect();
        keys.sort();
        keys.dedup();
        for k in keys {
            if sx.get(k) != sy.get(k) {
                out.push(format!(
                    "simulator: {k} {}, was {}",
                    show(sy.get(k)),
                    show(sx.get(k))
                ));
            }
        }
    }
}

fn show(v: Option<&Value>) -> String {
    match v {
        None => "unset".into(),
        Some(Value::String(s)) => format!("`{s}`"),
        Some(v) => v.to_string(),
    }
}

/// A stage attempt's name: `kinder#2`, `kinder#2 (attempt 2)`, `gummies [left]`.
fn name(a: &Attempt) -> String {
    let mut s = a.stage.clone();
    if a.attempt > 1 {
        s.push_str(&format!(" (attempt {})", a.attempt));
    }
    if let Some(b) = &a.branch {
        s.push_str(&format!(" [{b}]"));
    }
    s
}

fn verb(reason: &str) -> String {
    match reason {
        "completion" => "completed".into(),
        "timeout" => "timed out".into(),
        "failure" => "failed".into(),
        "operator" => "was declared done".into(),
        "skipped" => "was skipped".into(),
        other => format!("ended by {other}"),
    }
}

/// The order of stage attempts, and how each ended: per branch, since two branches' attempts
/// interleave by time and a change of timing alone reorders them.
fn attempts(a: &View, b: &View, out: &mut Vec<String>) {
    let mut branches: Vec<Option<&str>> = Vec::new();
    for x in b.attempts.iter().chain(&a.attempts) {
        if !branches.contains(&x.branch.as_deref()) {
            branches.push(x.branch.as_deref());
        }
    }
    for branch in branches {
        sequence(&of_branch(a, branch), &of_branch(b, branch), out);
    }
}

fn of_branch<'v>(v: &'v View, branch: Option<&str>) -> Vec<&'v Attempt> {
    v.attempts
        .iter()
        .filter(|x| x.branch.as_deref() == branch)
        .collect()
}

/// One branch's (or the run's) attempts, old against new.
fn sequence(a: &[&Attempt], b: &[&Attempt], out: &mut Vec<String>) {
    let same = |x: &Attempt, y: &Attempt| {
        x.stage == y.stage && x.branch == y.branch && x.attempt == y.attempt
    };
    let names = |v: &[&Attempt]| v.iter().map(|x| name(x)).collect::<Vec<_>>().join(", ");
    let n = a.len().min(b.len());
    for i in 0..n {
        let (x, y) = (a[i], b[i]);
        if !same(x, y) {
            let at = match i.checked_sub(1).map(|p| b[p]) {
                Some(prev) => format!("after {}, the run went to", name(prev)),
                None => "the run started with".into(),
            };
            out.push(format!("{at} {}, was {}", name(y), name(x)));
            out.push(format!(
                "  from there it ran [{}], was [{}]",
                names(&b[i..]),
                names(&a[i..])
            ));
            return;
        }
        attempt(x, y, out);
    }
    if b.len() > n {
        out.push(format!(
            "the run went on to [{}], which it did not before",
            names(&b[n..])
        ));
    } else if a.len() > n {
        out.push(format!("the run no longer reaches [{}]", names(&a[n..])));
    }
}

fn attempt(x: &Attempt, y: &Attempt, out: &mut Vec<String>) {
    let s = name(y);
    if x.threshold != y.threshold {
        out.push(format!(
            "{s}: threshold {}, was {}",
            num(y.threshold),
            num(x.threshold)
        ));
    }
    if x.prompt != y.prompt {
        out.push(format!(
            "{s}: prompt `{}`, was `{}`",
            y.prompt.as_deref().unwrap_or(""),
            x.prompt.as_deref().unwrap_or("")
        ));
    }
    match (&x.end, &y.end) {
        (Some(ex), Some(ey)) => {
            if ex.reason != ey.reason {
                out.push(format!(
                    "{s} {} at inference {}, was {} at inference {}",
                    verb(&ey.reason),
                    ey.inferences,
                    verb(&ex.reason),
                    ex.inferences
                ));
            } else if ex.inferences != ey.inferences {
                out.push(format!(
                    "{s} {} at inference {}, was {}",
                    verb(&ey.reason),
                    ey.inferences,
                    ex.inferences
                ));
            } else if ex.duration_ms != ey.duration_ms {
                out.push(format!(
                    "{s} took {} ms, was {} ms",
                    num(ey.duration_ms),
                    num(ex.duration_ms)
                ));
            }
            if ex.to != ey.to {
                out.push(format!("{s} went on to {}, was {}", ey.to, ex.to));
            }
        }
        (Some(ex), None) => out.push(format!(
            "{s} no longer ends (the trace stops after {} inferences), was {} at inference {}",
            y.inferences,
            verb(&ex.reason),
            ex.inferences
        )),
        (None, Some(ey)) => out.push(format!(
            "{s} {} at inference {}, did not end before",
            verb(&ey.reason),
            ey.inferences
        )),
        (None, None) => {}
    }
}

fn num(v: Option<f64>) -> String {
    v.map_or("unset".into(), |x| x.to_string())
}

/// How the run ended, from `run_finished`.
fn outcome(a: &View, b: &View, out: &mut Vec<String>) {
    let (x, y) = (a.first("run_finished"), b.first("run_finished"));
    let said = |v: Option<&Value>| match v {
        None => "unfinished (no run_finished)".to_owned(),
        Some(v) => {
            let mut s = text(v, "outcome").unwrap_or_default();
            if let Some(r) = text(v, "reason") {
                s.push_str(&format!(" ({r})"));
            }
            s
        }
    };
    let key = |v: Option<&Value>| v.map(|v| (v.get("outcome").cloned(), v.get("reason").cloned()));
    if key(x) != key(y) {
        out.push(format!("the run ended {}, was {}", said(y), said(x)));
    }
}

/// The first events that differ, field by field, when the stages are the same.
fn events(a: &View, b: &View, out: &mut Vec<String>) {
    const SHOWN: usize = 5;
    let n = a.events.len().min(b.events.len());
    let mut differing = 0;
    for i in 0..n {
        let (x, y) = (&a.events[i], &b.events[i]);
        if x == y {
            continue;
        }
        differing += 1;
        if differing > SHOWN {
            continue;
        }
        let fields = match (x, y) {
            (Value::Object(mx), Value::Object(my)) => {
                let mut keys: Vec<&String> = mx.keys().chain(my.keys()).collect();
                keys.sort();
                keys.dedup();
                keys.into_iter()
                    .filter(|k| mx.get(*k) != my.get(*k))
                    .map(|k| format!("{k} {}, was {}", show(my.get(k)), show(mx.get(k))))
                    .collect::<Vec<_>>()
                    .join("; ")
            }
            _ => "not an event".into(),
        };
        out.push(format!("event {} ({}): {fields}", i + 1, describe(y)));
    }
    if differing > SHOWN {
        out.push(format!("... {} more events differ", differing - SHOWN));
    }
    if a.events.len() != b.events.len() {
        out.push(format!(
            "the trace has {} events, had {}",
            b.events.len(),
            a.events.len()
        ));
    }
}

/// An event as a task author names it: "inference 3 of kinder#1".
fn describe(e: &Value) -> String {
    let kind = text(e, "event").unwrap_or_else(|| "?".into());
    let stage = text(e, "stage").or_else(|| text(e, "from"));
    match (kind.as_str(), stage, e.get("n").and_then(Value::as_u64)) {
        ("inference", Some(s), Some(n)) => format!("inference {n} of {s}"),
        (k, Some(s), _) => format!("{k} of {s}"),
        (k, None, _) => k.to_owned(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn started(stage: &str, threshold: f64) -> String {
        format!(
            r#"{{"event":"stage_started","t_ms":0.0,"stage":"{stage}","index":1,"of":2,"prompt":"p","arm":"left","threshold":{threshold},"attempt":1}}"#
        )
    }

    fn inference(stage: &str, n: u32, p: f64) -> String {
        format!(r#"{{"event":"inference","t_ms":1.0,"stage":"{stage}","n":{n},"p":{p}}}"#)
    }

    fn ended(from: &str, to: &str, reason: &str, n: u32) -> String {
        format!(
            r#"{{"event":"transition","t_ms":2.0,"from":"{from}","to":"{to}","reason":"{reason}","inferences":{n},"duration_ms":5.0}}"#
        )
    }

    fn finished(outcome: &str) -> String {
        format!(r#"{{"event":"run_finished","t_ms":9.0,"outcome":"{outcome}"}}"#)
    }

    #[test]
    fn equal_traces_have_no_differences() {
        let t = [started("a", 0.2), ended("a", "end", "completion", 1)].join("\n");
        assert!(diff(&t, &t).is_empty());
    }

    #[test]
    fn a_later_completion_is_said_at_the_stage() {
        let old = [
            started("a", 0.2),
            inference("a", 1, 0.9),
            inference("a", 2, 0.1),
            ended("a", "end", "completion", 2),
            finished("success"),
        ]
        .join("\n");
        let new = [
            started("a", 0.05),
            inference("a", 1, 0.9),
            inference("a", 2, 0.1),
            inference("a", 3, 0.01),
            ended("a", "end", "completion", 3),
            finished("success"),
        ]
        .join("\n");
        assert_eq!(
            diff(&old, &new),
            [
                "a: threshold 0.05, was 0.2",
                "a completed at inference 3, was 2"
            ]
        );
    }

    #[test]
    fn another_reason_another_order_and_outcome() {
        let old = [
            started("a", 0.2),
            ended("a", "b", "completion", 2),
            started("b", 0.2),
            ended("b", "end", "completion", 4),
            finished("success"),
        ]
        .join("\n");
        let new = [
            started("a", 0.2),
            ended("a", "c", "timeout", 9),
            started("c", 0.2),
            ended("c", "end", "completion", 1),
            finished("failed"),
        ]
        .join("\n");
        assert_eq!(
            diff(&old, &new),
            [
                "a timed out at inference 9, was completed at inference 2",
                "a went on to c, was b",
                "after a, the run went to c, was b",
                "  from there it ran [c], was [b]",
                "the run ended failed, was success",
            ]
        );
    }

    #[test]
    fn same_stages_then_the_events_that_differ() {
        let old = [
            started("a", 0.2),
            inference("a", 1, 0.9),
            ended("a", "end", "completion", 1),
        ]
        .join("\n");
        let new = [
            started("a", 0.2),
            inference("a", 1, 0.8),
            ended("a", "end", "completion", 1),
        ]
        .join("\n");
        assert_eq!(
            diff(&old, &new),
            ["event 2 (inference 1 of a): p 0.8, was 0.9"]
        );
    }

    fn in_branch(e: String, b: &str) -> String {
        e.replacen("{", &format!("{{\"branch\":\"{b}\","), 1)
    }

    #[test]
    fn branches_are_compared_each_in_its_own_order() {
        // The right arm's stage now ends before the left arm's: the same runs, interleaved
        // otherwise, and one attempt that took longer.
        let l = |e| in_branch(e, "left");
        let r = |e| in_branch(e, "right");
        let old = [
            l(started("a", 0.2)),
            r(started("x", 0.2)),
            l(ended("a", "join", "completion", 3)),
            r(ended("x", "join", "completion", 5)),
        ]
        .join("\n");
        let new = [
            r(started("x", 0.2)),
            l(started("a", 0.2)),
            r(ended("x", "join", "completion", 2)),
            l(ended("a", "join", "completion", 3)),
        ]
        .join("\n");
        assert_eq!(
            diff(&old, &new),
            ["x [right] completed at inference 2, was 5"]
        );
    }

    #[test]
    fn many_differences_are_cut_short() {
        let old: Vec<String> = (0..30).map(|i| inference("a", i, 0.5)).collect();
        let new: Vec<String> = (0..30).map(|i| inference("a", i, 0.6)).collect();
        let d = diff(&old.join("\n"), &new.join("\n"));
        assert_eq!(d.len(), 6);
        assert_eq!(d[5], "... 25 more events differ");
    }
}
