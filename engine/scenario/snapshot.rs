//! Snapshot files in insta's format, so that `cargo insta review` can review them too.
//!
//! A file is a YAML header between two `---` lines (`source`, `expression`, `input_file`),
//! then the contents: here a trace, one JSON event per line. A pending snapshot is the same
//! file with `.snap.new` for `.snap`, beside the accepted one, as insta writes it; accepting
//! renames it. Reading keeps insta's rule: the contents are the lines after the header, joined
//! by newlines, so a trailing newline is not part of them.

use std::io;
use std::path::{Path, PathBuf};

/// What a snapshot's header says of where it comes from.
pub struct Header<'a> {
    /// The scenario file, relative to the snapshot's folder's parent (where it lives).
    pub source: &'a str,
    /// Which run: `seed 1`.
    pub expression: &'a str,
    /// The task file, as the scenario names it.
    pub input_file: &'a str,
}

/// The pending file of a snapshot: `NAME.snap.new`.
pub fn pending_path(snap: &Path) -> PathBuf {
    snap.with_extension("snap.new")
}

/// The contents of a snapshot file, or `None` if there is none.
pub fn read(path: &Path) -> io::Result<Option<String>> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e),
    };
    Ok(Some(contents(&text)))
}

/// The contents of a snapshot file's text: what follows its header.
pub fn contents(text: &str) -> String {
    let mut lines = text.lines();
    let mut body: Vec<&str> = Vec::new();
    match lines.next() {
        Some(first) if first.trim_end() == "---" => {
            for l in lines.by_ref() {
                if l.trim_end() == "---" {
                    break;
                }
            }
        }
        // No header: all of it is contents.
        Some(first) => body.push(first),
        None => {}
    }
    body.extend(lines);
    body.join("\n")
}

/// The text of a snapshot file.
pub fn render(header: &Header<'_>, contents: &str) -> String {
    // JSON strings are YAML strings: quoting makes any path or name safe in the header.
    let q = |s: &str| serde_json::to_string(s).expect("a string is JSON");
    format!(
        "---\nsource: {}\nexpression: {}\ninput_file: {}\n---\n{contents}\n",
        q(header.source),
        q(header.expression),
        q(header.input_file)
    )
}

/// Writes a snapshot file, creating its folder.
pub fn write(path: &Path, header: &Header<'_>, contents: &str) -> io::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write(path, render(header, contents))
}

/// Removes a file that may not be there.
pub fn remove(path: &Path) -> io::Result<()> {
    match std::fs::remove_file(path) {
        Err(e) if e.kind() != io::ErrorKind::NotFound => Err(e),
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn contents_round_trip_through_the_header() {
        let h = Header {
            source: "candy.scenario.yaml",
            expression: "seed 1",
            input_file: "candy: a \"task\".yaml",
        };
        let body = "{\"event\":\"a\"}\n{\"event\":\"b\"}";
        let text = render(&h, body);
        assert!(text.starts_with("---\nsource: \"candy.scenario.yaml\"\n"));
        assert!(text.ends_with("{\"event\":\"b\"}\n"));
        assert_eq!(contents(&text), body);
    }

    #[test]
    fn insta_headers_with_other_fields_are_skipped() {
        let text = "---\nsource: tests/x.rs\nassertion_line: 3\nexpression: r.jsonl\n---\nline 1\nline 2\n";
        assert_eq!(contents(text), "line 1\nline 2");
    }
}
