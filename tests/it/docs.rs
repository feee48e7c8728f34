//! The documentation: every page of the book is reachable from its `SUMMARY.md`, every
//! relative link of the README and the book leads to a file (and heading) that exists, and
//! every command shown with its output (a `console` block) prints just that, exit status
//! included, when trycmd runs it against the real binary.

use std::path::{Path, PathBuf};

const BOOK: &str = "docs/book/src";

fn pages() -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(BOOK)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "md"))
        .collect();
    out.sort();
    out
}

/// GitHub's and mdBook's anchor for a heading.
fn slug(heading: &str) -> String {
    heading
        .trim()
        .to_lowercase()
        .chars()
        .filter(|c| c.is_alphanumeric() || *c == '-' || *c == ' ' || *c == '_')
        .map(|c| if c == ' ' { '-' } else { c })
        .collect()
}

/// The anchors of a Markdown file outside code blocks: its headings, and `<a id="...">`.
fn anchors(text: &str) -> Vec<String> {
    let mut fence = false;
    let mut out = Vec::new();
    for line in text.lines() {
        if line.starts_with("```") {
            fence = !fence;
        } else if !fence && line.starts_with('#') {
            out.push(slug(line.trim_start_matches('#')));
        } else if !fence {
            let mut rest = line;
            while let Some(i) = rest.find("<a id=\"") {
                let after = &rest[i + 7..];
                let Some(end) = after.find('"') else { break };
                out.push(after[..end].to_owned());
                rest = &after[end..];
            }
        }
    }
    out
}

/// The targets of the Markdown links of a text, outside code blocks.
fn links(text: &str) -> Vec<String> {
    let mut fence = false;
    let mut out = Vec::new();
    for line in text.lines() {
        if line.starts_with("```") {
            fence = !fence;
            continue;
        }
        if fence {
            continue;
        }
        let mut rest = line;
        while let Some(i) = rest.find("](") {
            let after = &rest[i + 2..];
            let Some(end) = after.find(')') else { break };
            out.push(after[..end].to_owned());
            rest = &after[end..];
        }
    }
    out
}

#[test]
fn every_page_of_the_book_is_in_its_summary_and_every_entry_exists() {
    let summary = std::fs::read_to_string(Path::new(BOOK).join("SUMMARY.md")).unwrap();
    let listed = links(&summary);
    for page in pages() {
        let name = page.file_name().unwrap().to_string_lossy().into_owned();
        if name != "SUMMARY.md" {
            assert!(listed.contains(&name), "{name} is not in SUMMARY.md");
        }
    }
    for entry in &listed {
        assert!(
            Path::new(BOOK).join(entry).exists(),
            "SUMMARY.md lists {entry}, which is missing"
        );
    }
}

#[test]
fn every_relative_link_of_the_readme_and_the_book_resolves() {
    let mut files = pages();
    files.push(PathBuf::from("README.md"));
    let mut broken = Vec::new();
    for file in &files {
        let text = std::fs::read_to_string(file).unwrap();
        let dir = file.parent().unwrap();
        for target in links(&text) {
            if target.contains("://") || target.starts_with("mailto:") {
                continue;
            }
            let (path, anchor) = match target.split_once('#') {
                Some((p, a)) => (p, Some(a)),
                None => (target.as_str(), None),
            };
            let resolved = if path.is_empty() {
                file.clone()
            } else {
                dir.join(path)
            };
            if !resolved.exists() {
                broken.push(format!("{}: {target} (no such file)", file.display()));
                continue;
            }
            if let Some(a) = anchor {
                let there = std::fs::read_to_string(&resolved).unwrap_or_default();
                if !anchors(&there).iter().any(|h| h == a) {
                    broken.push(format!("{}: {target} (no such heading)", file.display()));
                }
            }
        }
    }
    assert!(broken.is_empty(), "{}", broken.join("\n"));
}

#[test]
fn the_commands_shown_with_their_output_print_it() {
    trycmd::TestCases::new()
        .register_bin("seqrun", Path::new(crate::common::BIN))
        .env("NO_COLOR", "1")
        .case("README.md")
        .case("docs/book/src/*.md");
}
