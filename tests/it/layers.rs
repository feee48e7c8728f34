//! The crate's modules are layered without cycles: each imports only the modules below it
//! (ARCHITECTURE.md lists the layers). Read from the source: every `crate::module` path
//! outside comments, in `use` declarations or written inline.

use std::collections::BTreeSet;
use std::path::Path;

/// Bottom up. A module may use the ones before it, never one after it.
const LAYERS: &[&str] = &[
    "spec",
    "compile",
    "trace",
    "stats",
    "signal",
    "exec",
    "sim",
    "dataset",
    "transport",
    "analysis",
    "study",
    "scenario",
    "console",
    "cli",
];

fn rust_files(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// The top-level module a file of `engine/` belongs to.
fn module_of(path: &Path) -> String {
    let rel = path.strip_prefix("engine").unwrap();
    let first = rel
        .components()
        .next()
        .unwrap()
        .as_os_str()
        .to_string_lossy();
    first.trim_end_matches(".rs").to_owned()
}

/// The code of a line without its comment (a `//` outside a string literal).
fn code(line: &str) -> &str {
    let mut in_str = false;
    let bytes = line.as_bytes();
    let mut i = 0;
    while i < bytes.len() {
        match bytes[i] {
            b'\\' if in_str => i += 1,
            b'"' => in_str = !in_str,
            b'/' if !in_str && bytes.get(i + 1) == Some(&b'/') => return &line[..i],
            _ => {}
        }
        i += 1;
    }
    line
}

/// The modules a source file names: `crate::x` anywhere in its code, and each first segment
/// of a `use crate::{x, y::z}` group (which may span lines).
fn used(src: &str) -> BTreeSet<String> {
    let text: String = src.lines().map(|l| code(l).to_owned() + "\n").collect();
    let mut out = BTreeSet::new();
    for (i, _) in text.match_indices("crate::") {
        let rest = &text[i + "crate::".len()..];
        if let Some(group) = rest.strip_prefix('{') {
            let body = &group[..group.find('}').unwrap_or(group.len())];
            for part in body.split(',') {
                let name: String = part
                    .trim()
                    .chars()
                    .take_while(|c| c.is_alphanumeric() || *c == '_')
                    .collect();
                out.insert(name);
            }
        } else {
            let name: String = rest
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '_')
                .collect();
            out.insert(name);
        }
    }
    out
}

#[test]
fn no_module_imports_one_above_it() {
    let mut files = Vec::new();
    rust_files(Path::new("engine"), &mut files);
    files.sort();
    let rank = |m: &str| LAYERS.iter().position(|l| *l == m);
    let mut wrong = Vec::new();
    for f in &files {
        let module = module_of(f);
        if module == "lib" || module == "main" {
            continue;
        }
        let Some(mine) = rank(&module) else {
            wrong.push(format!(
                "{}: module `{module}` is in no layer (tests/it/layers.rs)",
                f.display()
            ));
            continue;
        };
        let src = std::fs::read_to_string(f).unwrap();
        for dep in used(&src) {
            if let Some(theirs) = rank(&dep)
                && theirs > mine
            {
                wrong.push(format!(
                    "{}: `{module}` uses `crate::{dep}`, a layer above it",
                    f.display()
                ));
            }
        }
    }
    assert!(wrong.is_empty(), "{}", wrong.join("\n"));
}

#[test]
fn the_reader_sees_imports_and_inline_paths_but_not_comments() {
    let src = "use crate::{spec::Task, trace};\n// crate::cli in a comment\nlet x = crate::exec::Gate::new(); // crate::sim\nlet s = \"// not a comment\"; crate::stats::entropy();\n";
    let got: Vec<String> = used(src).into_iter().collect();
    assert_eq!(got, ["exec", "spec", "stats", "trace"]);
}
