//! The documentation: every page of the book is reachable from its `SUMMARY.md`, every
//! relative link of the README and the book leads to a file (and heading) that exists, and
//! every command shown with its output (a `console` block) prints just that, exit status
//! included, when trycmd runs it against the real binary; and every option of every other
//! `seqrun` command line shown (`sh` blocks, inline code) is one its subcommand's `--help`
//! lists.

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

/// The `seqrun ...` command lines the README and the book show: every line of a `sh` block
/// and every inline code span that starts with `seqrun `.
fn documented_commands() -> Vec<(String, String)> {
    let mut files = pages();
    files.push(PathBuf::from("README.md"));
    let mut out = Vec::new();
    for file in files {
        let text = std::fs::read_to_string(&file).unwrap();
        let name = file.display().to_string();
        let mut block: Option<String> = None;
        for line in text.lines() {
            if let Some(lang) = line.strip_prefix("```") {
                block = match block {
                    Some(_) => None,
                    None => Some(lang.trim().to_owned()),
                };
                continue;
            }
            match block.as_deref() {
                Some("sh") => {
                    if let Some(i) = line.find("seqrun ") {
                        out.push((name.clone(), line[i..].to_owned()));
                    }
                }
                Some(_) => {}
                None => {
                    for span in line.split('`').skip(1).step_by(2) {
                        if span.starts_with("seqrun ") {
                            out.push((name.clone(), span.to_owned()));
                        }
                    }
                }
            }
        }
    }
    out
}

/// The subcommand path a command line names (`sim serve`, `head fit`; `run` for `seqrun
/// TASK`) and the long options it uses.
fn verb_and_flags(line: &str) -> (Vec<String>, Vec<String>) {
    const VERBS: &[&str] = &[
        "run", "check", "graph", "schema", "analyze", "sweep", "plot", "report", "resume", "sim",
        "head", "bench", "test", "ctl", "fleet", "router",
    ];
    const SUBVERBS: &[(&str, &[&str])] = &[
        ("sim", &["serve", "record"]),
        ("head", &["fit"]),
        ("bench", &["stop", "accuracy", "flow", "parallel", "fleet"]),
        ("fleet", &["status"]),
    ];
    // The command ends at a pipe, a redirection, a comment or the next command.
    let cut = line
        .find(|c| ['|', '>', '#', ';', '&'].contains(&c))
        .unwrap_or(line.len());
    let words: Vec<&str> = line[..cut].split_whitespace().skip(1).collect();
    let mut verb = Vec::new();
    match words.first() {
        Some(w) if VERBS.contains(w) => {
            verb.push(w.to_string());
            if let Some((_, subs)) = SUBVERBS.iter().find(|(v, _)| v == w) {
                if let Some(s) = words.get(1).filter(|s| subs.contains(s)) {
                    verb.push(s.to_string());
                }
            }
        }
        _ => verb.push("run".into()),
    }
    let flags = words
        .iter()
        .filter(|w| w.starts_with("--"))
        .map(|w| {
            let f: String = w
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '-')
                .collect();
            f
        })
        .filter(|f| f.len() > 2)
        .collect();
    (verb, flags)
}

/// Whether a help text lists `--flag` itself (not only a longer option that begins so).
fn has_option(help: &str, flag: &str) -> bool {
    help.match_indices(flag).any(|(i, _)| {
        let next = help[i + flag.len()..].chars().next();
        !next.is_some_and(|c| c.is_alphanumeric() || c == '-' || c == '_')
    })
}

#[test]
fn every_option_the_docs_show_is_one_the_command_has() {
    let mut help: std::collections::HashMap<Vec<String>, String> = Default::default();
    let mut unknown = Vec::new();
    let commands = documented_commands();
    assert!(commands.len() > 50, "{} commands found", commands.len());
    for (file, line) in commands {
        let (verb, flags) = verb_and_flags(&line);
        let text = help.entry(verb.clone()).or_insert_with(|| {
            let o = std::process::Command::new(crate::common::BIN)
                .args(&verb)
                .arg("--help")
                .output()
                .unwrap();
            assert!(
                o.status.success(),
                "seqrun {} --help failed",
                verb.join(" ")
            );
            String::from_utf8_lossy(&o.stdout).into_owned()
        });
        for f in flags {
            if !has_option(text, &f) && f != "--help" {
                unknown.push(format!(
                    "{file}: `{line}`: seqrun {} has no {f}",
                    verb.join(" ")
                ));
            }
        }
    }
    assert!(unknown.is_empty(), "{}", unknown.join("\n"));
    assert!(has_option("  --console <ADDR>", "--console"));
    assert!(!has_option("  --console <ADDR>", "--consol"));
}
