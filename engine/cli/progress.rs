//! The live progress line of `seqrun run`: stage i/N, prompt, latest p against the threshold,
//! elapsed (run) time; in a parallel region one part per branch (`left kinder#1 p=0.950 ≥
//! τ=0.2 | right snickers#2 ...`). A trace sink, so it shows exactly what the trace records.

use std::io;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::trace::{Event, TraceSink};

#[derive(Clone)]
pub struct Progress {
    bar: ProgressBar,
    stage: String,
    prompt: String,
    threshold: f64,
    /// In a parallel region, by branch: its stage, threshold and latest `p`.
    branches: Vec<(String, String, f64, Option<f64>)>,
    done: u64,
}

impl Progress {
    pub fn new(stages: usize) -> Self {
        let bar = ProgressBar::with_draw_target(Some(stages as u64), ProgressDrawTarget::stderr());
        bar.set_style(
            ProgressStyle::with_template("{prefix:.bold} [{bar:20}] {pos}/{len} {msg}")
                .expect("a valid template")
                .progress_chars("=> "),
        );
        Progress {
            bar,
            stage: String::new(),
            prompt: String::new(),
            threshold: 0.0,
            branches: Vec::new(),
            done: 0,
        }
    }

    /// The line of a parallel region: each branch's stage and latest `p`.
    fn show_branches(&self, t_ms: f64) {
        let parts: Vec<String> = self
            .branches
            .iter()
            .map(|(b, stage, tau, p)| match p {
                Some(p) => {
                    let mark = if *p < *tau { "<" } else { "≥" };
                    format!("{b} {stage} p={p:.3} {mark} τ={tau}")
                }
                None => format!("{b} {stage}"),
            })
            .collect();
        self.bar.set_prefix("parallel");
        self.bar
            .set_message(format!("{} · t={:.1}s", parts.join(" | "), t_ms / 1000.0));
    }

    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}

impl TraceSink for Progress {
    fn needs_line(&self) -> bool {
        false
    }

    fn record(&mut self, event: &Event, _: &str) -> io::Result<()> {
        match event {
            Event::StageStarted {
                stage,
                threshold,
                t_ms,
                branch: Some(b),
                ..
            } => {
                let entry = (b.clone(), stage.clone(), *threshold, None);
                match self.branches.iter_mut().find(|e| e.0 == *b) {
                    Some(e) => *e = entry,
                    None => self.branches.push(entry),
                }
                self.show_branches(*t_ms);
            }
            Event::Inference {
                p,
                t_ms,
                branch: Some(b),
                ..
            } => {
                if let Some(e) = self.branches.iter_mut().find(|e| e.0 == *b) {
                    e.3 = Some(*p);
                }
                self.show_branches(*t_ms);
            }
            Event::Transition {
                branch: Some(_),
                reason,
                ..
            } if reason == "completion" || reason == "operator" => {
                self.done += 1;
                self.bar.set_position(self.done);
            }
            Event::Join { .. } => self.branches.clear(),
            Event::StageStarted {
                stage,
                index,
                prompt,
                threshold,
                t_ms,
                ..
            } => {
                self.stage = stage.clone();
                self.prompt = prompt.clone();
                self.threshold = *threshold;
                self.done = self.done.max(*index as u64 - 1);
                self.bar.set_position(*index as u64 - 1);
                self.bar.set_prefix(stage.clone());
                self.bar
                    .set_message(format!("{prompt} · t={:.1}s", t_ms / 1000.0));
            }
            Event::Inference { p, t_ms, .. } => {
                let mark = if *p < self.threshold { "<" } else { "≥" };
                self.bar.set_message(format!(
                    "{} · p={p:.3} {mark} τ={} · t={:.1}s",
                    self.prompt,
                    self.threshold,
                    t_ms / 1000.0
                ));
            }
            Event::Transition { to, .. } if to == "end" => {
                self.bar.set_position(self.bar.length().unwrap_or(0));
            }
            // The person next to the robot sees what the run waits for.
            Event::Stop {
                reason,
                stage,
                t_ms,
                branch,
            } if reason == "pause" => {
                let who = branch
                    .as_deref()
                    .map_or(String::new(), |b| format!(" [{b}]"));
                self.bar.set_message(format!(
                    "{stage}{who} paused by the operator · t={:.1}s",
                    t_ms / 1000.0
                ));
            }
            Event::Confirmation { stage, t_ms, .. } => {
                self.bar.set_message(format!(
                    "{stage} waits for the operator's confirm or reject · t={:.1}s",
                    t_ms / 1000.0
                ));
            }
            _ => {}
        }
        Ok(())
    }
}
