//! `seqrun plot`: `p` over time for each stage, with the threshold, the stage boundaries and the
//! transitions, like the paper's completion-confidence figures. SVG, drawn with plotters.

use std::path::Path;

use plotters::prelude::*;

use crate::trace::Event;

#[derive(Debug, thiserror::Error)]
#[error("cannot draw the plot: {0}")]
pub struct PlotError(String);

struct StageRun {
    id: String,
    /// The branch of a parallel region it ran in: one lane per branch.
    branch: Option<String>,
    start_s: f64,
    end_s: f64,
    threshold: f64,
    points: Vec<(f64, f64)>,
    completed_at: Option<(f64, f64)>,
}

fn stages(events: &[Event]) -> (String, Vec<StageRun>) {
    let mut task = String::new();
    let mut runs: Vec<StageRun> = Vec::new();
    let mut last_p: std::collections::HashMap<String, (f64, f64)> = Default::default();
    for e in events {
        match e {
            Event::RunStarted { task: t, .. } => task = t.clone(),
            Event::StageStarted {
                t_ms,
                stage,
                threshold,
                branch,
                ..
            } => {
                if let Some(prev) = runs.iter_mut().rev().find(|r| r.branch == *branch) {
                    prev.end_s = prev.end_s.max(t_ms / 1000.0);
                }
                runs.push(StageRun {
                    id: stage.clone(),
                    branch: branch.clone(),
                    start_s: t_ms / 1000.0,
                    end_s: t_ms / 1000.0,
                    threshold: *threshold,
                    points: Vec::new(),
                    completed_at: None,
                });
            }
            Event::Inference { t_ms, p, stage, .. } => {
                if let Some(r) = runs.iter_mut().rev().find(|r| r.id == *stage) {
                    r.points.push((t_ms / 1000.0, *p));
                    r.end_s = r.end_s.max(t_ms / 1000.0);
                    last_p.insert(stage.clone(), (t_ms / 1000.0, *p));
                }
            }
            Event::Transition {
                t_ms, reason, from, ..
            } => {
                if let Some(r) = runs.iter_mut().rev().find(|r| r.id == *from) {
                    r.end_s = r.end_s.max(t_ms / 1000.0);
                    if reason == "completion" {
                        r.completed_at = last_p.get(from).copied();
                    }
                }
            }
            Event::RunFinished { t_ms, .. } => {
                if let Some(r) = runs.last_mut() {
                    r.end_s = r.end_s.max(t_ms / 1000.0);
                }
            }
            _ => {}
        }
    }
    (task, runs)
}

/// Draws the trace's `p` into an SVG file.
pub fn plot(events: &[Event], path: &Path) -> Result<(), PlotError> {
    let svg = plot_svg(events)?;
    std::fs::write(path, svg).map_err(|e| PlotError(format!("{}: {e}", path.display())))
}

/// The trace's `p` as an SVG document.
pub fn plot_svg(events: &[Event]) -> Result<String, PlotError> {
    let mut svg = String::new();
    draw(events, &mut svg)?;
    Ok(svg)
}

fn draw(events: &[Event], out: &mut String) -> Result<(), PlotError> {
    let err = |e: &dyn std::fmt::Display| PlotError(e.to_string());
    let (task, runs) = stages(events);
    if runs.iter().all(|r| r.points.is_empty()) {
        return Err(PlotError("the trace has no inference to plot".into()));
    }
    let t_max = runs
        .iter()
        .map(|r| r.end_s)
        .fold(0.0f64, f64::max)
        .max(1e-3);
    // One lane per branch of a parallel region (the task's own sequence, if it has stages
    // outside every region, in a lane of its own); a sequence is a single lane.
    let mut lanes: Vec<Option<String>> = Vec::new();
    for r in &runs {
        if !lanes.contains(&r.branch) {
            lanes.push(r.branch.clone());
        }
    }
    let height = 520 + 360 * (lanes.len().saturating_sub(1)) as u32;
    let root = SVGBackend::with_string(out, (1400, height)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let areas = root.split_evenly((lanes.len(), 1));
    for (lane, area) in lanes.iter().zip(&areas) {
        let caption = match lane {
            None if lanes.len() == 1 => format!("{task}: completion probability p per stage"),
            None => format!("{task}: p per stage, outside the parallel regions"),
            Some(b) => format!("{task}: p per stage, branch {b}"),
        };
        let in_lane: Vec<&StageRun> = runs.iter().filter(|r| r.branch == *lane).collect();
        draw_lane(area, &caption, &in_lane, t_max).map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

fn draw_lane(
    root: &DrawingArea<SVGBackend<'_>, plotters::coord::Shift>,
    caption: &str,
    runs: &[&StageRun],
    t_max: f64,
) -> Result<(), String> {
    let err = |e: &dyn std::fmt::Display| e.to_string();
    let mut chart = ChartBuilder::on(root)
        .caption(caption, ("sans-serif", 24))
        .margin(20)
        .x_label_area_size(45)
        .y_label_area_size(60)
        .build_cartesian_2d(0f64..t_max * 1.01, 0f64..1.08f64)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc("time (s)")
        .y_desc("p (subtask in progress)")
        .axis_desc_style(("sans-serif", 18))
        .label_style(("sans-serif", 14))
        .disable_x_mesh()
        .draw()
        .map_err(|e| err(&e))?;
    let palette = [
        RGBColor(31, 119, 180),
        RGBColor(44, 160, 44),
        RGBColor(148, 103, 189),
        RGBColor(23, 190, 207),
        RGBColor(140, 86, 75),
        RGBColor(188, 189, 34),
    ];
    for (i, r) in runs.iter().enumerate() {
        let color = palette[i % palette.len()];
        // Stage boundary and name.
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(r.start_s, 0.0), (r.start_s, 1.08)],
                BLACK.mix(0.25),
            )))
            .map_err(|e| err(&e))?;
        chart
            .draw_series(std::iter::once(Text::new(
                r.id.clone(),
                (r.start_s + t_max * 0.004, 1.06),
                ("sans-serif", 14).into_font().color(&color),
            )))
            .map_err(|e| err(&e))?;
        let series = chart
            .draw_series(LineSeries::new(
                r.points.iter().copied(),
                color.stroke_width(2),
            ))
            .map_err(|e| err(&e))?;
        if i == 0 {
            series.label("p").legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
        }
        let tau = chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(r.start_s, r.threshold), (r.end_s, r.threshold)],
                RED.stroke_width(2),
            )))
            .map_err(|e| err(&e))?;
        if i == 0 {
            tau.label("threshold τ")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED.stroke_width(2)));
        }
        if let Some(at) = r.completed_at {
            let mark = chart
                .draw_series(std::iter::once(Cross::new(at, 7, BLACK.stroke_width(2))))
                .map_err(|e| err(&e))?;
            if i == 0 {
                mark.label("transition")
                    .legend(|(x, y)| Cross::new((x + 10, y), 6, BLACK.stroke_width(2)));
            }
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::MiddleLeft)
        .label_font(("sans-serif", 15))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK.mix(0.4))
        .draw()
        .map_err(|e| err(&e))?;
    Ok(())
}

/// Draws a sweep: early, late and missed transitions against the threshold, one line per
/// debounce setting.
pub fn plot_sweep(s: &super::sweep::Sweep, path: &Path) -> Result<(), PlotError> {
    let err = |e: &dyn std::fmt::Display| PlotError(e.to_string());
    if s.settings.is_empty() {
        return Err(PlotError("no setting to plot".into()));
    }
    let t_min = s
        .settings
        .iter()
        .map(|r| r.threshold)
        .fold(f64::INFINITY, f64::min);
    let t_max = s
        .settings
        .iter()
        .map(|r| r.threshold)
        .fold(0.0f64, f64::max);
    let y_max = s
        .settings
        .iter()
        .map(|r| r.early.max(r.late).max(r.never))
        .max()
        .unwrap_or(1)
        .max(1) as f64;
    let root = SVGBackend::new(path, (1000, 560)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let pad = ((t_max - t_min) * 0.03).max(0.005);
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!("threshold sweep over {} stage attempts", s.attempts),
            ("sans-serif", 24),
        )
        .margin(20)
        .x_label_area_size(45)
        .y_label_area_size(60)
        .build_cartesian_2d((t_min - pad)..(t_max + pad), 0f64..y_max * 1.1)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc("threshold τ")
        .y_desc("stage attempts")
        .axis_desc_style(("sans-serif", 18))
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(|e| err(&e))?;
    let mut debounces: Vec<u32> = s.settings.iter().map(|r| r.debounce).collect();
    debounces.sort_unstable();
    debounces.dedup();
    type Count = fn(&super::sweep::Setting) -> u32;
    let kinds: [(&str, RGBColor, Count); 3] = [
        ("early", RGBColor(214, 39, 40), |r| r.early),
        ("late", RGBColor(31, 119, 180), |r| r.late),
        ("never", RGBColor(127, 127, 127), |r| r.never),
    ];
    for (d, &k) in debounces.iter().enumerate() {
        for (name, color, value) in kinds {
            let points: Vec<(f64, f64)> = s
                .settings
                .iter()
                .filter(|r| r.debounce == k)
                .map(|r| (r.threshold, f64::from(value(r))))
                .collect();
            let style = color.stroke_width(if d == 0 { 3 } else { 1 });
            chart
                .draw_series(LineSeries::new(points.iter().copied(), style))
                .map_err(|e| err(&e))?
                .label(format!("{name} (debounce {k})"))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
            chart
                .draw_series(points.iter().map(|&p| Circle::new(p, 3, color.filled())))
                .map_err(|e| err(&e))?;
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperMiddle)
        .label_font(("sans-serif", 14))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK.mix(0.4))
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}
