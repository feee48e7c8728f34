//! A spanned YAML tree built from saphyr-parser's event stream.
//!
//! We build our own tree (instead of deserialising with serde) so that every node keeps its
//! byte span and the converter can report *all* errors of a file, not just the first.
//!
//! Invariants: building never recurses (an explicit stack), never exceeds [`MAX_DEPTH`] levels
//! of nesting and never creates more than [`MAX_NODES`] nodes, aliases included, nor more than
//! [`MAX_COPIED`] through aliases. Alias bombs,
//! deep nesting and huge inputs therefore end in a located error, not in a hang or a crash.

use std::collections::HashMap;
use std::sync::Arc;

use saphyr_parser::{Event, Parser, ScalarStyle};

use super::diag::{At, Diagnostic, Span};

/// Deepest nesting a task file may have. Real task files are 5 levels deep.
pub const MAX_DEPTH: usize = 64;
/// Most nodes a task file may hold, aliases included: a file at the stage limit with a rule
/// on every stage (100,000 stages of 23 nodes) fits.
pub const MAX_NODES: usize = 2_500_000;
/// Most nodes aliases may add: what amplifies a small file into a huge one (an alias bomb),
/// where written nodes are bounded by the file's length.
pub const MAX_COPIED: usize = 1_000_000;

#[derive(Debug, Clone, PartialEq)]
pub struct Node {
    pub kind: NodeKind,
    pub span: Span,
    /// The alias that made this node a copy (the outermost, for a copy of a copy); its
    /// diagnostics are reported there, the anchor's text as a second label.
    /// Boxed: nearly every node has none, and a box costs one word where a span costs two.
    pub via: Option<Box<Span>>,
}

impl Node {
    /// Where it is, as diagnostics report it: for a copy an alias made, the alias, and the
    /// anchor's text beside it.
    pub fn at(&self) -> At {
        match self.via.as_deref() {
            Some(&alias) if alias != self.span => At(alias, Some(self.span)),
            _ => At(self.span, None),
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum NodeKind {
    Scalar(Scalar),
    // Boxed slices, not vectors: a large file's tree holds millions of nodes, and a box is
    // two words and holds no spare room.
    Seq(Box<[Node]>),
    Map(Box<[(Node, Node)]>),
}

#[derive(Debug, Clone, PartialEq)]
pub struct Scalar {
    /// Shared: the same short text (a key such as `id`, a value such as `left`) is one
    /// allocation however often the file writes it.
    pub text: Arc<str>,
    /// Plain (unquoted, not a block scalar): only plain scalars resolve to numbers, booleans, null.
    pub plain: bool,
}

/// What a scalar means under the YAML 1.2 core schema.
#[derive(Debug, Clone, PartialEq)]
pub enum Value<'a> {
    Null,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(&'a str),
}

impl Scalar {
    pub fn resolve(&self) -> Value<'_> {
        if !self.plain {
            return Value::Str(&self.text);
        }
        let t = &*self.text;
        match t {
            "" | "~" | "null" | "Null" | "NULL" => return Value::Null,
            "true" | "True" | "TRUE" => return Value::Bool(true),
            "false" | "False" | "FALSE" => return Value::Bool(false),
            ".inf" | ".Inf" | ".INF" | "+.inf" | "+.Inf" | "+.INF" => {
                return Value::Float(f64::INFINITY);
            }
            "-.inf" | "-.Inf" | "-.INF" => return Value::Float(f64::NEG_INFINITY),
            ".nan" | ".NaN" | ".NAN" => return Value::Float(f64::NAN),
            _ => {}
        }
        if let Some(hex) = t.strip_prefix("0x") {
            if let Ok(v) = i64::from_str_radix(hex, 16) {
                return Value::Int(v);
            }
        } else if let Some(oct) = t.strip_prefix("0o") {
            if let Ok(v) = i64::from_str_radix(oct, 8) {
                return Value::Int(v);
            }
        }
        let numeric = t
            .trim_start_matches(['-', '+'])
            .chars()
            .next()
            .is_some_and(|c| c.is_ascii_digit() || c == '.');
        if numeric {
            if let Ok(v) = t.parse::<i64>() {
                return Value::Int(v);
            }
            if t.chars().all(|c| c.is_ascii_digit() || "+-.eE".contains(c)) {
                if let Ok(v) = t.parse::<f64>() {
                    return Value::Float(v);
                }
            }
        }
        Value::Str(t)
    }
}

impl Node {
    /// Marks this node and everything under it as copied by the alias at `alias`. Iterative:
    /// a copy is as deep as the anchor, which the depth limit bounds, and as wide as it is.
    fn mark_copied(&mut self, alias: Span) {
        let mut todo: Vec<&mut Node> = vec![self];
        while let Some(n) = todo.pop() {
            n.via = Some(Box::new(alias));
            match &mut n.kind {
                NodeKind::Scalar(_) => {}
                NodeKind::Seq(items) => todo.extend(items.iter_mut()),
                NodeKind::Map(entries) => {
                    for (k, v) in entries.iter_mut() {
                        todo.push(k);
                        todo.push(v);
                    }
                }
            }
        }
    }

    /// A short description of the node's type, for "expected X, found Y" messages.
    pub fn type_name(&self) -> String {
        match &self.kind {
            NodeKind::Seq(_) => "a list".into(),
            NodeKind::Map(_) => "a mapping".into(),
            NodeKind::Scalar(s) => match s.resolve() {
                Value::Null => "null".into(),
                Value::Bool(b) => format!("the boolean `{b}`"),
                Value::Int(i) => format!("the integer `{i}`"),
                Value::Float(f) => format!("the number `{f}`"),
                Value::Str(t) if t.chars().count() > 40 => "a string".into(),
                Value::Str(t) => format!("the string `{t}`"),
            },
        }
    }

    /// The span to underline when the whole node is meant: for a mapping or a list, its first
    /// line (the whole block would drown the message).
    pub fn head_span(&self) -> Span {
        match &self.kind {
            NodeKind::Map(entries) if !entries.is_empty() => {
                let (k, v) = &entries[0];
                if v.span.start >= k.span.end && matches!(v.kind, NodeKind::Scalar(_)) {
                    Span::new(k.span.start, v.span.end)
                } else {
                    k.span
                }
            }
            NodeKind::Seq(items) if !items.is_empty() => items[0].head_span(),
            _ => self.span,
        }
    }

    /// The node as JSON, resolved with the YAML 1.2 core schema (used to validate task files
    /// against the JSON Schema).
    pub fn to_json(&self) -> serde_json::Value {
        use serde_json::Value as J;
        match &self.kind {
            NodeKind::Scalar(s) => match s.resolve() {
                Value::Null => J::Null,
                Value::Bool(b) => J::Bool(b),
                Value::Int(i) => J::from(i),
                Value::Float(f) => serde_json::Number::from_f64(f).map_or(J::Null, J::Number),
                Value::Str(t) => J::String(t.to_owned()),
            },
            NodeKind::Seq(items) => J::Array(items.iter().map(Node::to_json).collect()),
            NodeKind::Map(entries) => J::Object(
                entries
                    .iter()
                    .map(|(k, v)| (key_text(k), v.to_json()))
                    .collect(),
            ),
        }
    }
}

fn key_text(k: &Node) -> String {
    match &k.kind {
        NodeKind::Scalar(s) => s.text.to_string(),
        _ => String::from("<complex key>"),
    }
}

/// Maps saphyr's (line, column) markers to byte offsets; its `index` counts characters in
/// some paths and bytes in others, line and column are reliable.
struct LineIndex<'a> {
    text: &'a str,
    starts: Vec<usize>,
}

impl<'a> LineIndex<'a> {
    fn new(text: &'a str) -> Self {
        let mut starts = vec![0];
        starts.extend(text.match_indices('\n').map(|(i, _)| i + 1));
        LineIndex { text, starts }
    }

    /// `line` is 1-based, `col` 0-based in characters.
    fn offset(&self, line: usize, col: usize) -> usize {
        let Some(&start) = self.starts.get(line.saturating_sub(1)) else {
            return self.text.len();
        };
        let rest = &self.text[start..];
        rest.char_indices()
            .nth(col)
            .map_or(self.text.len(), |(i, _)| start + i)
            .min(self.text.len())
    }

    fn span(&self, s: &saphyr_parser::Span) -> Span {
        let a = self.offset(s.start.line(), s.start.col());
        let b = self.offset(s.end.line(), s.end.col()).max(a);
        Span::new(a, b)
    }
}

/// A collection being read: its children are on the parser's one stack of nodes from `base`
/// (a mapping's as key, value, key, value, ...), each collection allocated once, at its size,
/// when it ends.
struct Frame {
    map: bool,
    base: usize,
    start: usize,
    anchor: usize,
}

struct Anchored {
    node: Node,
    count: usize,
    height: usize,
}

/// Parses one YAML document. `Ok(None)` for a stream with no document (an empty file).
pub fn parse(text: &str) -> Result<Option<Node>, Diagnostic> {
    parse_within(text, MAX_NODES, MAX_COPIED)
}

/// [`parse`] with these limits on all nodes and on the nodes aliases copy.
fn parse_within(
    text: &str,
    max_nodes: usize,
    max_copied: usize,
) -> Result<Option<Node>, Diagnostic> {
    // YAML allows no control characters besides tab and line breaks; the parser would read a
    // NUL as the end of the stream, so binary input is caught here with a clear message.
    if let Some((at, c)) = text
        .char_indices()
        .find(|&(_, c)| c.is_control() && !matches!(c, '\t' | '\n' | '\r' | '\u{85}'))
    {
        return Err(Diagnostic::new(
            "control-character",
            format!(
                "the task file contains the control character U+{:04X}",
                c as u32
            ),
            Span::new(at, at + c.len_utf8()),
            "not allowed in YAML",
        )
        .with_help("task files are YAML text; was a binary file passed by mistake?"));
    }
    let index = LineIndex::new(text);
    let mut parser = Parser::new_from_str(text);
    let mut stack: Vec<Frame> = Vec::new();
    // The children of the collections being read, innermost last.
    let mut children: Vec<Node> = Vec::new();
    let mut interned: std::collections::HashSet<Arc<str>> = std::collections::HashSet::new();
    let mut anchors: HashMap<usize, Anchored> = HashMap::new();
    let mut root: Option<Node> = None;
    let mut documents = 0usize;
    let mut nodes = 0usize;
    let mut copied = 0usize;
    // Height of the finished subtree most recently completed at each stack level, so that an
    // anchored collection knows how deep it is when an alias copies it.
    let mut heights: Vec<usize> = vec![0];
    let mut counts: Vec<usize> = vec![0];

    loop {
        let (event, span) = match parser.next_event() {
            None => break,
            Some(Ok(ev)) => ev,
            Some(Err(e)) => {
                let m = e.marker();
                let at = index.offset(m.line(), m.col());
                return Err(Diagnostic::new(
                    "yaml-syntax",
                    format!("YAML syntax error: {}", e.info()),
                    Span::new(at, at),
                    "here",
                ));
            }
        };
        let span = index.span(&span);
        // A finished node and the stats needed if it is anchored.
        let finished: Option<(Node, usize, usize, usize)> = match event {
            Event::StreamStart | Event::StreamEnd | Event::Nothing | Event::DocumentEnd => None,
            Event::DocumentStart(_) => {
                documents += 1;
                if documents > 1 {
                    return Err(Diagnostic::new(
                        "multiple-documents",
                        "a task file holds exactly one YAML document".into(),
                        span,
                        "second document starts here",
                    )
                    .with_help("remove the `---` separator and everything after it"));
                }
                None
            }
            Event::Alias(id) => {
                let Some(a) = anchors.get(&id) else {
                    return Err(Diagnostic::new(
                        "yaml-alias",
                        "alias to an unknown anchor".into(),
                        span,
                        "unknown anchor",
                    ));
                };
                nodes += a.count;
                copied += a.count;
                if copied > max_copied {
                    return Err(too_large(span, max_copied));
                }
                if nodes > max_nodes {
                    return Err(too_large(span, max_nodes));
                }
                if stack.len() + a.height > MAX_DEPTH {
                    return Err(too_deep(span));
                }
                let mut node = a.node.clone();
                // The copy is reported where the alias stands.
                node.mark_copied(span);
                node.span = span;
                Some((node, 0, a.count, a.height))
            }
            Event::Scalar(text, style, anchor, _tag) => {
                nodes += 1;
                if nodes > max_nodes {
                    return Err(too_large(span, max_nodes));
                }
                // A large file writes the same keys and short values thousands of times: one
                // allocation each (a small allocation costs more than its bytes).
                let text: Arc<str> = if text.len() <= 32 {
                    match interned.get(&*text) {
                        Some(t) => t.clone(),
                        None => {
                            let t: Arc<str> = Arc::from(&*text);
                            interned.insert(t.clone());
                            t
                        }
                    }
                } else {
                    Arc::from(&*text)
                };
                let node = Node {
                    kind: NodeKind::Scalar(Scalar {
                        text,
                        plain: style == ScalarStyle::Plain,
                    }),
                    span,
                    via: None,
                };
                Some((node, anchor, 1, 1))
            }
            Event::SequenceStart(anchor, _) | Event::MappingStart(anchor, _) => {
                nodes += 1;
                if nodes > max_nodes {
                    return Err(too_large(span, max_nodes));
                }
                if stack.len() >= MAX_DEPTH {
                    return Err(too_deep(span));
                }
                stack.push(Frame {
                    map: matches!(event, Event::MappingStart(..)),
                    base: children.len(),
                    start: span.start,
                    anchor,
                });
                heights.push(0);
                counts.push(1);
                None
            }
            Event::SequenceEnd | Event::MappingEnd => {
                let frame = stack.pop().expect("parser balances collections");
                let height = heights.pop().unwrap_or(0) + 1;
                let count = counts.pop().unwrap_or(1);
                let Frame {
                    map,
                    base,
                    start,
                    anchor,
                } = frame;
                let mut kids = children.drain(base..);
                let (kind, last) = if map {
                    let mut entries = Vec::with_capacity(kids.len() / 2);
                    while let (Some(k), Some(v)) = (kids.next(), kids.next()) {
                        entries.push((k, v));
                    }
                    let last = entries.last().map(|(_, v)| v.span.end);
                    (NodeKind::Map(entries.into_boxed_slice()), last)
                } else {
                    let items: Box<[Node]> = kids.by_ref().collect();
                    let last = items.last().map(|n| n.span.end);
                    (NodeKind::Seq(items), last)
                };
                drop(kids);
                let end = last.map_or(span.end, |e| e.max(span.end));
                let node = Node {
                    kind,
                    span: Span::new(start, end.max(start)),
                    via: None,
                };
                Some((node, anchor, count, height))
            }
        };
        let Some((node, anchor, count, height)) = finished else {
            continue;
        };
        if anchor != 0 {
            anchors.insert(
                anchor,
                Anchored {
                    node: node.clone(),
                    count,
                    height,
                },
            );
        }
        if let Some(h) = heights.last_mut() {
            *h = (*h).max(height);
        }
        if let Some(c) = counts.last_mut() {
            *c += count;
        }
        match stack.last() {
            None => root = Some(node),
            Some(_) => children.push(node),
        }
    }
    Ok(root)
}

fn too_large(span: Span, limit: usize) -> Diagnostic {
    Diagnostic::new(
        "too-large",
        format!("the task file expands to more than {limit} YAML nodes"),
        span,
        "limit reached here",
    )
    .with_help("this is usually an alias bomb: anchors referenced many times inside each other")
}

fn too_deep(span: Span) -> Diagnostic {
    Diagnostic::new(
        "too-deep",
        format!("the task file nests deeper than {MAX_DEPTH} levels"),
        span,
        "limit reached here",
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scalar(t: &str, plain: bool) -> Value<'static> {
        let s = Scalar {
            text: t.into(),
            plain,
        };
        match s.resolve() {
            Value::Str(x) => Value::Str(Box::leak(x.to_owned().into_boxed_str())),
            Value::Null => Value::Null,
            Value::Bool(b) => Value::Bool(b),
            Value::Int(i) => Value::Int(i),
            Value::Float(f) => Value::Float(f),
        }
    }

    #[test]
    fn core_schema_resolution() {
        assert_eq!(scalar("0.2", true), Value::Float(0.2));
        assert_eq!(scalar("0.2", false), Value::Str("0.2"));
        assert_eq!(scalar("12", true), Value::Int(12));
        assert_eq!(scalar("-3", true), Value::Int(-3));
        assert_eq!(scalar("1e3", true), Value::Float(1000.0));
        assert_eq!(scalar("~", true), Value::Null);
        assert_eq!(scalar("true", true), Value::Bool(true));
        assert_eq!(scalar("yes", true), Value::Str("yes"));
        assert_eq!(scalar("1.2.3", true), Value::Str("1.2.3"));
        assert_eq!(
            scalar("Pick up the kinder", true),
            Value::Str("Pick up the kinder")
        );
    }

    #[test]
    fn spans_are_byte_offsets_even_after_multibyte_text() {
        let text = "a: \"héllo wörld\"\nb: 12\n";
        let root = parse(text).unwrap().unwrap();
        let NodeKind::Map(entries) = root.kind else {
            panic!("map")
        };
        let (k, v) = &entries[1];
        assert_eq!(&text[k.span.start..k.span.end], "b");
        assert_eq!(&text[v.span.start..v.span.end], "12");
    }

    #[test]
    fn aliases_expand_and_bombs_are_stopped() {
        let ok = parse("a: &x [1, 2]\nb: *x\n").unwrap().unwrap();
        assert_eq!(ok.to_json(), serde_json::json!({"a": [1, 2], "b": [1, 2]}));
        let mut bomb = String::from("a0: &a0 [x, x, x, x, x, x, x, x, x, x]\n");
        for i in 1..12 {
            let refs = vec![format!("*a{}", i - 1); 10].join(", ");
            bomb.push_str(&format!("a{i}: &a{i} [{refs}]\n"));
        }
        let err = parse(&bomb).unwrap_err();
        assert_eq!(err.code, "too-large");
        assert!(
            err.message.contains(&MAX_COPIED.to_string()),
            "{}",
            err.message
        );
    }

    #[test]
    fn written_nodes_may_be_more_than_aliases_may_copy() {
        // Limits of 100 nodes in all and 50 copied: 80 written nodes are fine, 60 copied
        // ones are not, and neither are 120 written ones.
        let list = |n: usize| vec!["1"; n].join(", ");
        let written = format!("a: [{}]\n", list(78));
        assert!(parse_within(&written, 100, 50).unwrap().is_some());
        let copied = format!("a: &x [{}]\nb: *x\nc: *x\n", list(28));
        let err = parse_within(&copied, 100, 50).unwrap_err();
        assert_eq!(
            err.message,
            "the task file expands to more than 50 YAML nodes"
        );
        let too_many = format!("a: [{}]\n", list(120));
        let err = parse_within(&too_many, 100, 50).unwrap_err();
        assert_eq!(
            err.message,
            "the task file expands to more than 100 YAML nodes"
        );
    }

    #[test]
    fn deep_nesting_is_an_error_not_a_crash() {
        // The parser's own recursion limit catches the deepest inputs, ours the moderately deep.
        let deep = "[".repeat(20_000) + &"]".repeat(20_000);
        assert!(parse(&deep).is_err());
        let deep_map = "{k: ".repeat(20_000) + &"}".repeat(20_000);
        assert!(parse(&deep_map).is_err());
        let nested = "[".repeat(100) + &"]".repeat(100);
        assert_eq!(parse(&nested).unwrap_err().code, "too-deep");
    }

    #[test]
    fn empty_stream_has_no_document() {
        assert_eq!(parse("").unwrap(), None);
        assert_eq!(parse("# only a comment\n").unwrap(), None);
    }
}
