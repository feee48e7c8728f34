//! What `seqrun` prints: diagnostics and the end-of-run summary table.

use std::fmt::Write;

use comfy_table::{ContentArrangement, Table, presets};
use miette::{GraphicalReportHandler, GraphicalTheme};

use crate::analysis::Summary;
use crate::compile::TaskGraph;
use crate::spec::TaskFileErrors;

/// Every diagnostic of a file as miette renders it: `[path:line:column]`, snippet, underline,
/// help. Without color the output is stable, which the diagnostics snapshots rely on.
pub fn render_diagnostics(errs: &TaskFileErrors, color: bool) -> String {
    let theme = if color {
        GraphicalTheme::unicode()
    } else {
        GraphicalTheme::unicode_nocolor()
    };
    let handler = GraphicalReportHandler::new_themed(theme)
        .with_width(100)
        .with_links(false);
    let mut out = String::new();
    for report in errs.reports() {
        if handler.render_report(&mut out, report.as_ref()).is_err() {
            // Rendering into a String cannot fail short of a bug in the renderer; fall back.
            let _ = writeln!(out, "{report}");
        }
        out.push('\n');
    }
    out
}

fn safety_cell(i: &crate::trace::Interventions) -> String {
    if !i.any() {
        return "-".into();
    }
    let mut parts = Vec::new();
    if i.clamped_steps > 0 {
        parts.push(format!("{} clamped (≤{:.3})", i.clamped_steps, i.max_clamp));
    }
    if i.held_steps > 0 {
        parts.push(format!("{} held", i.held_steps));
    }
    parts.join(", ")
}

/// A table as every command prints them: condensed UTF-8 borders, columns as wide as their
/// content.
pub(super) fn table(header: Vec<&str>) -> Table {
    let mut t = Table::new();
    t.load_preset(presets::UTF8_FULL_CONDENSED)
        .set_content_arrangement(ContentArrangement::Disabled)
        .set_header(header);
    t
}

/// The last cell of a replay table's row.
fn recommended(yes: bool) -> String {
    if yes {
        "← recommended".into()
    } else {
        String::new()
    }
}

/// The evidence gate replayed at several error rates (`seqrun sweep --fit-gate`).
pub fn evidence_table(rows: &[crate::analysis::evidence::Replayed]) -> String {
    let mut t = table(vec![
        "evidence gate, early",
        "boundary",
        "replies when done",
        "early",
        "on time",
        "late",
        "mean late (inferences)",
        "never",
        "",
    ]);
    for r in rows {
        t.add_row(vec![
            format!("{}", r.early_setting),
            format!("{:.2}", r.boundary),
            r.replies_when_done.map_or("-".into(), |n| n.to_string()),
            r.early.to_string(),
            r.on_time.to_string(),
            r.late.to_string(),
            format!("{:.2}", r.mean_late),
            r.never.to_string(),
            recommended(r.recommended),
        ]);
    }
    format!("{t}\n")
}

/// A parallel region's branches side by side: each column a branch, each row the next stage
/// it ran, with its time and how it ended.
fn branches_table(s: &Summary, graph: &TaskGraph, r: &crate::compile::Region) -> String {
    let names: Vec<String> = r
        .branches
        .iter()
        .map(|b| format!("branch {}", b.name))
        .collect();
    let mut t = table(names.iter().map(String::as_str).collect());
    let cols: Vec<Vec<String>> = r
        .branches
        .iter()
        .map(|b| {
            b.stages
                .iter()
                .filter_map(|&n| match &graph.graph[n] {
                    crate::compile::Node::Stage(st) => Some(st),
                    _ => None,
                })
                .filter(|st| st.recovers.is_none() || s.stages.iter().any(|row| row.stage == st.id))
                .map(|st| match s.stages.iter().find(|row| row.stage == st.id) {
                    Some(row) => format!(
                        "{} {:.2} s {}",
                        st.id,
                        row.duration_ms / 1000.0,
                        row.reason.as_deref().unwrap_or("(run ended)")
                    ),
                    None => format!("{} (not run)", st.id),
                })
                .collect()
        })
        .collect();
    let rows = cols.iter().map(Vec::len).max().unwrap_or(0);
    for k in 0..rows {
        t.add_row(
            cols.iter()
                .map(|c| c.get(k).cloned().unwrap_or_default())
                .collect::<Vec<_>>(),
        );
    }
    format!("region {} (join {}):\n{t}\n", r.id, r.join_rule.describe())
}

/// The table printed at the end of a run.
pub fn summary_table(s: &Summary, graph: &TaskGraph) -> String {
    let parallel = !graph.regions.is_empty();
    let mut header = vec![
        "#",
        "stage",
        "prompt",
        "attempts",
        "inferences",
        "time (s)",
        "transition",
        "truly done",
        "safety",
    ];
    if parallel {
        header.insert(2, "branch");
    }
    let mut t = table(header);
    // Stages in the order they first ran (an any-order group's choice), then those that did
    // not run, in the task's order.
    let mut order: Vec<&crate::compile::Stage> = s
        .stages
        .iter()
        .filter_map(|r| graph.stage_list().find(|st| st.id == r.stage))
        .collect();
    order.extend(
        graph
            .stage_list()
            .filter(|st| !s.stages.iter().any(|r| r.stage == st.id)),
    );
    for st in order {
        let row = s.stages.iter().find(|r| r.stage == st.id);
        let cells: Vec<String> = match row {
            Some(r) => vec![
                (st.index + 1).to_string(),
                st.id.clone(),
                st.prompt.clone(),
                r.attempts.to_string(),
                r.inferences.to_string(),
                format!("{:.2}", r.duration_ms / 1000.0),
                r.reason.clone().unwrap_or_else(|| "(run ended)".into()),
                match r.truly_done {
                    Some(true) => "yes".into(),
                    Some(false) => "NO".into(),
                    None => "-".into(),
                },
                safety_cell(&r.safety),
            ],
            None => vec![
                (st.index + 1).to_string(),
                st.id.clone(),
                st.prompt.clone(),
                "0".into(),
                "-".into(),
                "-".into(),
                "(not in this run)".into(),
                "-".into(),
                "-".into(),
            ],
        };
        let mut cells = cells;
        if parallel {
            cells.insert(2, st.branch.clone().unwrap_or_else(|| "-".into()));
        }
        t.add_row(cells);
    }
    let mut out = format!("{t}\n");
    for r in &graph.regions {
        out.push_str(&branches_table(s, graph, r));
    }
    let outcome = s.outcome.map_or("unknown", |o| o.as_str());
    // The task's own stages (a recovery's are not part of what a run has to do).
    let done = s
        .completed()
        .iter()
        .filter(|id| {
            graph
                .stage_list()
                .any(|st| st.id == **id && st.recovers.is_none())
        })
        .count();
    let _ = write!(
        out,
        "outcome: {outcome} — {done}/{} stages completed, {} inferences, {:.2} s",
        graph.main_stages(),
        s.inferences,
        s.t_ms / 1000.0
    );
    if let Some(r) = &s.reason {
        let _ = write!(out, " ({r})");
    }
    out.push('\n');
    if s.faults > 0 || s.late_replies > 0 {
        let _ = writeln!(
            out,
            "faults: {}, late replies ignored: {}",
            s.faults, s.late_replies
        );
    }
    if s.operator_actions > 0 || s.operator_refused > 0 || s.unanswered_confirmations > 0 {
        let _ = writeln!(
            out,
            "operator: {} actions, {} refused, {} confirmations unanswered",
            s.operator_actions, s.operator_refused, s.unanswered_confirmations
        );
    }
    if !s.packed.is_empty() || !s.left_undone.is_empty() {
        let _ = writeln!(out, "ground truth: done in order: {}", s.packed.join(", "));
        let errors = if s.sequence_errors.is_empty() {
            "none".to_owned()
        } else {
            s.sequence_errors.join(", ")
        };
        let _ = writeln!(
            out,
            "ground truth: sequence errors (left by completion before done): {errors}"
        );
        if !s.left_undone.is_empty() {
            let _ = writeln!(
                out,
                "ground truth: left undone: {}",
                s.left_undone.join(", ")
            );
        }
    }
    if s.decisions > 0 {
        let judged = if s.judged_decisions == 0 {
            String::new()
        } else {
            let wrong = if s.wrong_decisions.is_empty() {
                "none".to_owned()
            } else {
                s.wrong_decisions.join(", ")
            };
            format!(
                "; {} judged by ground truth, wrong: {wrong}",
                s.judged_decisions
            )
        };
        let _ = writeln!(out, "decisions: {} taken{judged}", s.decisions);
    }
    for (what, stages) in [
        ("slipped", &s.dropped),
        ("put back by a recovery", &s.recovered),
        ("prompted while blocked", &s.prompted_blocked),
    ] {
        if !stages.is_empty() {
            let _ = writeln!(out, "ground truth: {what}: {}", stages.join(", "));
        }
    }
    out
}

/// The table `seqrun analyze` prints.
pub fn analysis_table(a: &crate::analysis::analyze::Analysis) -> String {
    let mut t = table(vec![
        "stage",
        "inferences",
        "time (s)",
        "transition",
        "entropy",
        "exec/compl",
        "KS",
        "KS p-value",
        "phases from",
    ]);
    let opt = |v: Option<f64>, digits: usize| v.map_or("-".to_owned(), |x| format!("{x:.digits$}"));
    for s in a.stages.iter().chain(std::iter::once(&a.overall)) {
        t.add_row(vec![
            s.stage.clone(),
            s.inferences.to_string(),
            format!("{:.2}", s.duration_ms / 1000.0),
            s.transition.clone().unwrap_or_else(|| "-".into()),
            format!("{:.4}", s.entropy),
            format!("{}/{}", s.execution, s.completion),
            opt(s.ks, 4),
            s.ks_pvalue.map_or("-".to_owned(), |p| format!("{p:.3e}")),
            s.phases_from.clone(),
        ]);
    }
    format!(
        "{t}\n{} trace(s); entropy over {} bins of [0, 1], log base {}\n",
        a.traces, a.bins, a.base
    )
}

/// The table `seqrun sweep` prints.
pub fn sweep_table(s: &crate::analysis::sweep::Sweep) -> String {
    let mut t = table(vec![
        "threshold",
        "debounce",
        "early",
        "on time",
        "late",
        "mean late (inferences)",
        "never",
        "",
    ]);
    for r in &s.settings {
        t.add_row(vec![
            format!("{}", r.threshold),
            r.debounce.to_string(),
            r.early.to_string(),
            r.on_time.to_string(),
            r.late.to_string(),
            format!("{:.2}", r.mean_late),
            r.never.to_string(),
            recommended(r.recommended),
        ]);
    }
    let mut out = format!(
        "{t}\n{} stage attempts replayed, {} with ground truth\n",
        s.attempts, s.with_truth
    );
    if !s.settings.iter().any(|r| r.recommended) {
        out.push_str("no setting avoids early transitions on these traces\n");
    }
    out
}
