//! `seqrun report TRACE -o run.html`: a finished run as one self-contained HTML file (inline
//! CSS and SVG, no script, no network resource): the outcome, a timeline of the stages per
//! branch with pauses and operator actions, `p` per stage against its threshold (the `plot`
//! figure), and tables of the stages, transitions, faults and operator actions.

use std::fmt::Write;

use super::summary::Summary;
use crate::trace::Event;

fn ms_to_s(ms: f64) -> f64 {
    ms / 1000.0
}

/// When an event happened, for the events that end a timeline without `run_finished`.
fn at(e: &Event) -> Option<f64> {
    match e {
        Event::StageStarted { t_ms, .. }
        | Event::Inference { t_ms, .. }
        | Event::Actions { t_ms, .. }
        | Event::Stop { t_ms, .. }
        | Event::Home { t_ms, .. }
        | Event::Finish { t_ms, .. }
        | Event::Transition { t_ms, .. }
        | Event::Operator { t_ms, .. }
        | Event::Fault { t_ms, .. }
        | Event::RunFinished { t_ms, .. } => Some(*t_ms),
        _ => None,
    }
}

/// A table of `rows` (each a `<tr>...</tr>`) under these headers, or a paragraph saying
/// `empty` when there are none.
fn table_or(h: &mut String, id: &str, headers: &[&str], rows: &[String], empty: &str) {
    if rows.is_empty() {
        h.push_str(&format!("<p id=\"{id}\">{empty}</p>"));
        return;
    }
    h.push_str(&format!("<table id=\"{id}\"><tr>"));
    for th in headers {
        h.push_str(&format!("<th>{th}</th>"));
    }
    h.push_str("</tr>");
    rows.iter().for_each(|r| h.push_str(r));
    h.push_str("</table>");
}

/// Escapes text for HTML, and for XML (`&#39;` is both).
pub(crate) fn esc(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// One bar of the timeline: a stage attempt.
struct Bar {
    lane: String,
    stage: String,
    from: f64,
    to: f64,
    reason: String,
}

const STYLE: &str = "
body { font-family: system-ui, sans-serif; margin: 2rem auto; max-width: 1200px; color: #1d2330; }
h1 { font-size: 1.4rem; } h2 { font-size: 1.1rem; margin-top: 2rem; }
table { border-collapse: collapse; font-size: .85rem; width: 100%; }
th, td { border-bottom: 1px solid #e3e6ec; padding: .25rem .5rem; text-align: left; }
th { background: #f4f5f8; }
.outcome { font-weight: 700; } .success { color: #15803d; } .failed, .aborted { color: #b91c1c; }
.interrupted { color: #b45309; }
figure { margin: 0; } svg { max-width: 100%; height: auto; }
.meta { color: #555; font-size: .9rem; }
";

/// The report of one trace.
pub fn report(events: &[Event], plot: Option<&str>) -> String {
    let s = Summary::from_events(events);
    let mut h = String::new();
    let (file, seed, vla, robot) = events
        .iter()
        .find_map(|e| match e {
            Event::RunStarted {
                file,
                seed,
                vla,
                robot,
                ..
            } => Some((file.clone(), *seed, vla.clone(), robot.clone())),
            _ => None,
        })
        .unwrap_or_default();
    let (completed, of) = events
        .iter()
        .find_map(|e| match e {
            Event::RunFinished { completed, of, .. } => Some((*completed, *of)),
            _ => None,
        })
        .unwrap_or_default();
    let outcome = s.outcome.map_or("unfinished", |o| o.as_str());
    let _ = write!(
        h,
        "<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>seqrun report: {}</title><style>{STYLE}</style></head><body>",
        esc(&s.task)
    );
    let _ = write!(
        h,
        "<h1>Run of <code>{}</code></h1><p class=\"outcome {outcome}\" id=\"outcome\">{outcome}{}: {completed} of {of} stages completed, {} inferences, {:.2} s</p>",
        esc(&s.task),
        s.reason
            .as_deref()
            .map_or(String::new(), |r| format!(" ({})", esc(r))),
        s.inferences,
        ms_to_s(s.t_ms)
    );
    let _ = write!(
        h,
        "<p class=\"meta\">file {} · VLA {} · robot {}{}</p>",
        esc(&file),
        esc(&vla),
        esc(&robot),
        seed.map_or(String::new(), |s| format!(" · seed {s}"))
    );
    h.push_str("<h2>Timeline</h2>");
    h.push_str(&timeline(events));
    if let Some(svg) = plot {
        h.push_str("<h2>Completion probability <i>p</i> per stage</h2><figure id=\"plot\">");
        // The plot's own XML declaration is not allowed inside HTML.
        h.push_str(
            svg.trim_start_matches(|c| c != '<')
                .trim_start_matches("<?xml version=\"1.0\" encoding=\"UTF-8\"?>"),
        );
        h.push_str("</figure>");
    }
    h.push_str("<h2>Stages</h2><table id=\"stages\"><tr><th>stage</th><th>branch</th><th>attempts</th><th>inferences</th><th>time</th><th>ended by</th><th>truly done</th><th>safety</th></tr>");
    for r in &s.stages {
        let _ = write!(
            h,
            "<tr data-stage=\"{}\"><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{:.2} s</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            esc(&r.stage),
            esc(&r.stage),
            esc(r.branch.as_deref().unwrap_or("")),
            r.attempts,
            r.inferences,
            ms_to_s(r.duration_ms),
            esc(r.reason.as_deref().unwrap_or("(running)")),
            match r.truly_done {
                Some(true) => "yes",
                Some(false) => "no",
                None => "-",
            },
            if r.safety.any() {
                esc(&serde_json::to_string(&r.safety).unwrap_or_default())
            } else {
                "-".into()
            }
        );
    }
    h.push_str("</table>");
    h.push_str("<h2>Transitions</h2><table id=\"transitions\"><tr><th>t</th><th>from</th><th>to</th><th>reason</th><th>rule</th><th>inferences</th><th>time in stage</th></tr>");
    for e in events {
        if let Event::Transition {
            t_ms,
            from,
            to,
            branch,
            reason,
            inferences,
            duration_ms,
            rule,
        } = e
        {
            let _ = write!(
                h,
                "<tr><td>{:.2} s</td><td>{}{}</td><td>{}</td><td>{}</td><td>{}</td><td>{inferences}</td><td>{:.2} s</td></tr>",
                ms_to_s(*t_ms),
                esc(from),
                branch
                    .as_deref()
                    .map_or(String::new(), |b| format!(" [{}]", esc(b))),
                esc(to),
                esc(reason),
                esc(rule.as_deref().unwrap_or("")),
                ms_to_s(*duration_ms)
            );
        }
    }
    h.push_str("</table>");
    h.push_str("<h2>Faults</h2>");
    let faults: Vec<String> = events
        .iter()
        .filter_map(|e| match e {
            Event::Fault {
                t_ms,
                stage,
                source,
                kind,
                field,
                message,
                ..
            } => Some(format!(
                "<tr><td>{:.2} s</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                ms_to_s(*t_ms),
                esc(stage),
                esc(source),
                esc(kind),
                esc(field.as_deref().unwrap_or("")),
                esc(message)
            )),
            _ => None,
        })
        .collect();
    table_or(
        &mut h,
        "faults",
        &["t", "stage", "source", "kind", "field", "message"],
        &faults,
        "none",
    );
    h.push_str("<h2>Operator</h2>");
    let ops: Vec<String> = events
        .iter()
        .filter_map(|e| match e {
            Event::Operator {
                t_ms,
                action,
                origin,
                branch,
                stage,
                target,
                accepted,
                state,
                error,
            } => Some(format!(
                "<tr class=\"{}\"><td>{:.2} s</td><td>{}{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                if *accepted { "accepted" } else { "refused" },
                ms_to_s(*t_ms),
                esc(action),
                target
                    .as_deref()
                    .map_or(String::new(), |t| format!(" {}", esc(t))),
                esc(stage.as_deref().unwrap_or("")),
                esc(branch.as_deref().unwrap_or("")),
                esc(origin),
                if *accepted {
                    format!("→ {}", esc(state.as_deref().unwrap_or("")))
                } else {
                    format!("refused: {}", esc(error.as_deref().unwrap_or("")))
                }
            )),
            Event::Confirmation {
                t_ms,
                stage,
                branch,
                timeout_ms,
                if_no_operator,
                ..
            } => Some(format!(
                "<tr><td>{:.2} s</td><td>(confirmation asked)</td><td>{}</td><td>{}</td><td></td><td>waits {:.0} s, then {}</td></tr>",
                ms_to_s(*t_ms),
                esc(stage),
                esc(branch.as_deref().unwrap_or("")),
                ms_to_s(*timeout_ms),
                esc(if_no_operator)
            )),
            Event::NoOperator {
                t_ms,
                stage,
                branch,
                then,
                reason,
            } => Some(format!(
                "<tr><td>{:.2} s</td><td>(no operator)</td><td>{}</td><td>{}</td><td></td><td>{}: {}</td></tr>",
                ms_to_s(*t_ms),
                esc(stage),
                esc(branch.as_deref().unwrap_or("")),
                esc(reason),
                esc(then)
            )),
            _ => None,
        })
        .collect();
    table_or(
        &mut h,
        "operator",
        &["t", "action", "stage", "branch", "origin", "result"],
        &ops,
        "no operator action",
    );
    h.push_str("</body></html>\n");
    h
}

/// The stages as bars over time, one lane per branch; pauses shaded, operator actions marked.
fn timeline(events: &[Event]) -> String {
    let mut bars: Vec<Bar> = Vec::new();
    let mut pauses: Vec<(String, f64, f64)> = Vec::new();
    let mut paused_at: std::collections::HashMap<String, f64> = Default::default();
    let mut marks: Vec<(String, f64, String)> = Vec::new();
    let mut end = 0.0f64;
    let lane_of = |b: &Option<String>| b.clone().unwrap_or_else(|| "run".into());
    for e in events {
        match e {
            Event::StageStarted {
                t_ms,
                stage,
                branch,
                ..
            } => bars.push(Bar {
                lane: lane_of(branch),
                stage: stage.clone(),
                from: *t_ms,
                to: *t_ms,
                reason: String::new(),
            }),
            Event::Transition {
                t_ms, from, reason, ..
            } => {
                if let Some(b) = bars.iter_mut().rev().find(|b| b.stage == *from) {
                    b.to = *t_ms;
                    b.reason = reason.clone();
                }
            }
            Event::Halted { t_ms, stage, .. } => {
                if let Some(b) = bars.iter_mut().rev().find(|b| b.stage == *stage) {
                    b.to = *t_ms;
                    b.reason = "halted".into();
                }
            }
            Event::Operator {
                t_ms,
                action,
                branch,
                accepted: true,
                ..
            } => {
                let lane = lane_of(branch);
                marks.push((lane.clone(), *t_ms, action.clone()));
                if action == "pause" {
                    paused_at.insert(lane, *t_ms);
                } else if let Some(t0) = paused_at.remove(&lane) {
                    pauses.push((lane, t0, *t_ms));
                }
            }
            Event::RunFinished { t_ms, .. } => end = *t_ms,
            _ => {}
        }
        if let Some(t) = at(e) {
            end = end.max(t);
        }
    }
    for b in bars.iter_mut().filter(|b| b.reason.is_empty()) {
        b.to = end;
        b.reason = "(unfinished)".into();
    }
    let mut lanes: Vec<String> = Vec::new();
    for b in &bars {
        if !lanes.contains(&b.lane) {
            lanes.push(b.lane.clone());
        }
    }
    let (w, left, lane_h) = (1100.0, 90.0, 44.0);
    let span = end.max(1.0);
    let x = |t: f64| left + t / span * (w - left - 10.0);
    let height = lanes.len() as f64 * lane_h + 30.0;
    let mut svg = format!(
        "<svg id=\"timeline\" xmlns=\"http://www.w3.org/2000/svg\" viewBox=\"0 0 {w} {height}\" width=\"{w}\" height=\"{height}\" font-family=\"sans-serif\" font-size=\"11\">"
    );
    for (k, lane) in lanes.iter().enumerate() {
        let y = k as f64 * lane_h + 4.0;
        let _ = write!(svg, "<text x=\"4\" y=\"{}\">{}</text>", y + 22.0, esc(lane));
        for b in bars.iter().filter(|b| &b.lane == lane) {
            let colour = match b.reason.as_str() {
                "completion" => "#86efac",
                "operator" => "#93c5fd",
                "skipped" | "halted" | "(unfinished)" => "#d1d5db",
                "redo" | "goto" | "retry" => "#fde68a",
                _ => "#fca5a5",
            };
            let (x0, x1) = (x(b.from), x(b.to).max(x(b.from) + 1.0));
            let _ = write!(
                svg,
                "<g class=\"bar\" data-stage=\"{s}\"><title>{s}: {:.2} s to {:.2} s, {r}</title><rect x=\"{x0:.1}\" y=\"{y}\" width=\"{:.1}\" height=\"30\" rx=\"3\" fill=\"{colour}\" stroke=\"#374151\" stroke-width=\"0.5\"/>",
                ms_to_s(b.from),
                ms_to_s(b.to),
                x1 - x0,
                s = esc(&b.stage),
                r = esc(&b.reason),
            );
            if x1 - x0 > 40.0 {
                let _ = write!(
                    svg,
                    "<text x=\"{:.1}\" y=\"{}\">{}</text>",
                    x0 + 3.0,
                    y + 19.0,
                    esc(&b.stage)
                );
            }
            svg.push_str("</g>");
        }
        for (_, t0, t1) in pauses.iter().filter(|p| &p.0 == lane) {
            let _ = write!(
                svg,
                "<rect class=\"pause\" x=\"{:.1}\" y=\"{y}\" width=\"{:.1}\" height=\"30\" fill=\"#f59e0b\" fill-opacity=\"0.45\"><title>paused {:.2} s</title></rect>",
                x(*t0),
                (x(*t1) - x(*t0)).max(1.0),
                ms_to_s(t1 - t0)
            );
        }
        for (_, t, action) in marks.iter().filter(|m| &m.0 == lane) {
            let _ = write!(
                svg,
                "<path class=\"mark\" d=\"M{:.1} {} l5 -8 h-10 z\" fill=\"#1d4ed8\"><title>{} at {:.2} s</title></path>",
                x(*t),
                y,
                esc(action),
                ms_to_s(*t)
            );
        }
    }
    let _ = write!(
        svg,
        "<text x=\"{left}\" y=\"{}\">0 s</text><text x=\"{}\" y=\"{}\" text-anchor=\"end\">{:.1} s</text></svg>",
        height - 6.0,
        w - 10.0,
        height - 6.0,
        ms_to_s(span)
    );
    svg
}
