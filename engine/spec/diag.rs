//! Located diagnostics for task files.
//!
//! A [`Diagnostic`] is a byte span plus a message; [`TaskFileErrors`] holds all diagnostics of one
//! file together with its text, so the binary can render each with miette (snippet, underline,
//! `path:line:column`) and tools can ask for the line and column directly.

use std::fmt;
use std::sync::Arc;

use miette::{LabeledSpan, MietteDiagnostic, NamedSource, Report, SourceSpan};

/// A byte range in the task file's text.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Span {
    pub start: usize,
    pub end: usize,
}

impl Span {
    pub fn new(start: usize, end: usize) -> Self {
        Span { start, end }
    }
}

/// Where something is written in the task file, kept beside the types for the checks across
/// items. It takes no part in comparisons: two tasks that mean the same are equal wherever
/// their text put things.
///
/// For a node a YAML alias copied, `.0` is the alias (where the copy is, what a user changes)
/// and `.1` the node the anchor wrote, shown as a second label.
#[derive(Debug, Clone, Copy, Default)]
pub struct At(pub Span, pub Option<Span>);

impl PartialEq for At {
    fn eq(&self, _: &At) -> bool {
        true
    }
}

/// One problem in a task file.
#[derive(Debug, Clone, PartialEq)]
pub struct Diagnostic {
    /// Stable kebab-case code, such as `unknown-field`; shown as `seqrun::unknown-field`.
    pub code: &'static str,
    pub message: String,
    pub span: Span,
    pub label: String,
    pub help: Option<String>,
    /// A second place to show: for what an alias copied, the anchor's node.
    pub also: Option<Box<(Span, String)>>,
}

impl Diagnostic {
    pub fn new(code: &'static str, message: String, span: Span, label: &str) -> Self {
        Diagnostic {
            code,
            message,
            span,
            label: label.to_owned(),
            help: None,
            also: None,
        }
    }

    /// A diagnostic about what is written at `at`: for a node an alias copied, at the alias,
    /// the anchor's node as a second label.
    pub fn at(code: &'static str, message: String, at: At, label: &str) -> Self {
        let mut d = Diagnostic::new(code, message, at.0, label);
        if let Some(anchor) = at.1 {
            d.also = Some(Box::new((anchor, "copied by the alias from here".into())));
        }
        d
    }

    pub fn with_help(mut self, help: impl Into<String>) -> Self {
        self.help = Some(help.into());
        self
    }
}

/// All diagnostics of one task file, with the text they point into.
#[derive(Debug, Clone)]
pub struct TaskFileErrors {
    pub path: String,
    pub text: Arc<str>,
    pub diagnostics: Vec<Diagnostic>,
}

impl TaskFileErrors {
    /// 1-based line and column (in characters) of a byte offset.
    pub fn line_col(&self, offset: usize) -> (usize, usize) {
        line_col(&self.text, offset)
    }

    /// One miette report per diagnostic, each carrying the file's text for its snippet.
    pub fn reports(&self) -> Vec<Report> {
        let source = NamedSource::new(self.path.clone(), self.text.clone());
        self.diagnostics
            .iter()
            .map(|d| {
                let span =
                    |at: &Span| SourceSpan::new(at.start.into(), at.end.saturating_sub(at.start));
                let m = MietteDiagnostic::new(d.message.clone())
                    .with_code(format!("seqrun::{}", d.code));
                let mut m = match d.also.as_deref() {
                    None => m.with_label(LabeledSpan::at(span(&d.span), d.label.clone())),
                    // Two places: the diagnostic's own heads the snippet.
                    Some((at, label)) => m.with_labels([
                        LabeledSpan::new_primary_with_span(Some(d.label.clone()), span(&d.span)),
                        LabeledSpan::at(span(at), label.clone()),
                    ]),
                };
                if let Some(h) = &d.help {
                    m = m.with_help(h.clone());
                }
                Report::new(m).with_source_code(source.clone())
            })
            .collect()
    }

    /// Compiler-style one-liners: `path:line:column: message`.
    pub fn short(&self) -> String {
        let mut out = String::new();
        for d in &self.diagnostics {
            let (l, c) = self.line_col(d.span.start);
            out.push_str(&format!("{}:{l}:{c}: error: {}\n", self.path, d.message));
        }
        out
    }
}

impl fmt::Display for TaskFileErrors {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let n = self.diagnostics.len();
        write!(
            f,
            "{}: {n} error{}",
            self.path,
            if n == 1 { "" } else { "s" }
        )?;
        if let Some(d) = self.diagnostics.first() {
            let (l, c) = self.line_col(d.span.start);
            write!(f, "; first at {}:{l}:{c}: {}", self.path, d.message)?;
        }
        Ok(())
    }
}

impl std::error::Error for TaskFileErrors {}

pub fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let offset = offset.min(text.len());
    let before = &text[..floor_char_boundary(text, offset)];
    let line = before.matches('\n').count() + 1;
    let line_start = before.rfind('\n').map_or(0, |i| i + 1);
    let col = before[line_start..].chars().count() + 1;
    (line, col)
}

fn floor_char_boundary(text: &str, mut i: usize) -> usize {
    while i > 0 && !text.is_char_boundary(i) {
        i -= 1;
    }
    i
}

/// The text with control characters (but tab and line breaks) replaced by `?`, byte for
/// byte, so that spans still point at the same places.
pub fn printable(text: &str) -> String {
    text.chars()
        .flat_map(|c| {
            let bad = c.is_control() && !matches!(c, '\t' | '\n' | '\r');
            let n = if bad { c.len_utf8() } else { 1 };
            std::iter::repeat_n(if bad { '?' } else { c }, n)
        })
        .collect()
}

/// Closest candidate for a misspelt name, if it is close enough to be a likely typo.
pub fn did_you_mean<'a>(found: &str, candidates: &[&'a str]) -> Option<&'a str> {
    candidates
        .iter()
        // The very string written is no suggestion (it is wrong where it stands).
        .filter(|c| **c != found)
        .map(|c| (strsim::jaro_winkler(found, c), *c))
        .filter(|(score, _)| *score > 0.8)
        .max_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, c)| c)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_suggestion_is_never_what_was_written() {
        assert_eq!(did_you_mean("kinder", &["kinder", "kindr"]), Some("kindr"));
        assert_eq!(did_you_mean("kinder", &["kinder"]), None);
        assert_eq!(
            did_you_mean("kindr", &["kinder", "gummies"]),
            Some("kinder")
        );
    }

    #[test]
    fn line_col_counts_characters() {
        let t = "ab\nçd\nef";
        assert_eq!(line_col(t, 0), (1, 1));
        assert_eq!(line_col(t, 3), (2, 1));
        assert_eq!(line_col(t, 5), (2, 2));
        assert_eq!(line_col(t, 7), (3, 1));
    }

    #[test]
    fn printable_keeps_offsets() {
        let t = "a\u{1b}[31mb\u{85}c\n";
        let p = printable(t);
        assert_eq!(p, "a?[31mb??c\n");
        assert_eq!(p.len(), t.len());
    }

    #[test]
    fn suggestions_only_for_near_misses() {
        let fields = ["threshold", "timeout_s", "prompt"];
        assert_eq!(did_you_mean("treshold", &fields), Some("threshold"));
        assert_eq!(did_you_mean("promt", &fields), Some("prompt"));
        assert_eq!(did_you_mean("color", &fields), None);
    }
}
