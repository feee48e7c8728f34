//! The live progress line of `seqrun run`: stage i/N, prompt, latest p against the threshold,
//! elapsed (run) time. A trace sink, so it shows exactly what the trace records.

use std::io;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::trace::{Event, TraceSink};

#[derive(Clone)]
pub struct Progress {
    bar: ProgressBar,
    stage: String,
    prompt: String,
    threshold: f64,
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
        }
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
                index,
                prompt,
                threshold,
                t_ms,
                ..
            } => {
                self.stage = stage.clone();
                self.prompt = prompt.clone();
                self.threshold = *threshold;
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
            _ => {}
        }
        Ok(())
    }
}
