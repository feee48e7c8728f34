//! The crate's modules are layered without cycles: each imports only the modules below it
//! (ARCHITECTURE.md lists the layers). Read from the source: every `crate::module` path
//! outside comments, in `use` declarations or written inline. Inside each module, its files
//! import each other without cycles too: at every level of the module tree, the modules side
//! by side (a module's children) use each other as a layering, never round in a circle. A
//! module's own children and its parent are parts of it and not counted; an item a parent
//! re-exports from a child is counted as that child's.

use std::collections::{BTreeMap, BTreeSet};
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

/// The modules a source file names: the first segment of every `crate::` path in its code,
/// written inline or in a `use` (whose groups may nest and span lines).
fn used(src: &str) -> BTreeSet<String> {
    paths(&code_of(src), "crate")
        .into_iter()
        .filter_map(|p| p.into_iter().next())
        .collect()
}

/// A file's code without its comments.
fn code_of(src: &str) -> String {
    src.lines().map(|l| code(l).to_owned() + "\n").collect()
}

fn is_ident(c: char) -> bool {
    c.is_alphanumeric() || c == '_'
}

/// Every path that starts with `root::` (`crate`, `super`, `self`) in `text`, as segments
/// after the root (a `super::super::x` as `["super", "x"]`), each group (`{a, b::{c, d}}`)
/// expanded into one path per leaf; `self` in a group is the group's own path.
fn paths(text: &str, root: &str) -> Vec<Vec<String>> {
    let prefix = format!("{root}::");
    let mut out = Vec::new();
    for (i, _) in text.match_indices(&prefix) {
        let before = text[..i].chars().next_back();
        // A segment of a longer path (`super::super::`), or the end of another word.
        if before.is_some_and(|c| is_ident(c) || c == ':') {
            continue;
        }
        let mut at = i + prefix.len();
        tree(text, &mut at, Vec::new(), &mut out);
    }
    out
}

/// Reads a use tree at `*at`: a path, a group, or `*`; pushes each leaf's full path.
fn tree(text: &str, at: &mut usize, base: Vec<String>, out: &mut Vec<Vec<String>>) {
    let skip_ws = |at: &mut usize| {
        while text[*at..].starts_with(char::is_whitespace) {
            *at += text[*at..].chars().next().unwrap().len_utf8();
        }
    };
    skip_ws(at);
    if text[*at..].starts_with('{') {
        *at += 1;
        loop {
            skip_ws(at);
            if text[*at..].starts_with('}') || *at >= text.len() {
                *at += 1;
                break;
            }
            tree(text, at, base.clone(), out);
            skip_ws(at);
            if text[*at..].starts_with(',') {
                *at += 1;
            }
        }
        return;
    }
    if text[*at..].starts_with('*') {
        *at += 1;
        out.push(base);
        return;
    }
    let name: String = text[*at..].chars().take_while(|&c| is_ident(c)).collect();
    *at += name.len();
    let mut path = base;
    if name != "self" && !name.is_empty() {
        path.push(name);
    }
    if text[*at..].starts_with("::") {
        *at += 2;
        tree(text, at, path, out);
    } else {
        // ` as alias` and whatever follows the path end it.
        out.push(path);
    }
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
    // A group goes on after a nested group closes, over lines.
    let src = "use crate::{\n    compile::{Stage, TaskGraph},\n    signal::{self, Detector},\n    trace,\n};\n";
    let got: Vec<String> = used(src).into_iter().collect();
    assert_eq!(got, ["compile", "signal", "trace"]);
    assert_eq!(
        paths(&code_of(src), "crate"),
        [
            vec!["compile", "Stage"],
            vec!["compile", "TaskGraph"],
            vec!["signal"],
            vec!["signal", "Detector"],
            vec!["trace"],
        ]
    );
}

/// The module path of a file under `engine/`: `compile/graph.rs` is `compile::graph`,
/// `compile/mod.rs` is `compile`, `lib.rs` the crate.
fn module_path(path: &Path) -> Vec<String> {
    let rel = path.strip_prefix("engine").unwrap();
    let mut segs: Vec<String> = rel
        .components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect();
    let last = segs.pop().unwrap();
    let stem = last.trim_end_matches(".rs");
    if !matches!(stem, "mod" | "lib" | "main") {
        segs.push(stem.to_owned());
    }
    segs
}

/// The names a file makes public (`pub struct X`, `pub fn x`, `pub use a::{B, C as D}`, ...),
/// for where a glob re-export of it puts them.
fn public_names(code: &str) -> Vec<String> {
    let mut out = Vec::new();
    for line in code.lines() {
        let t = line.trim_start();
        let Some(rest) = ["pub ", "pub(crate) ", "pub(super) "]
            .iter()
            .find_map(|p| t.strip_prefix(p))
        else {
            continue;
        };
        let rest = rest
            .trim_start_matches("async ")
            .trim_start_matches("unsafe ");
        for kw in [
            "struct ", "enum ", "fn ", "trait ", "type ", "const ", "static ", "mod ",
        ] {
            if let Some(r) = rest.strip_prefix(kw) {
                out.push(r.chars().take_while(|&c| is_ident(c)).collect());
            }
        }
    }
    out
}

struct ModuleFile {
    path: std::path::PathBuf,
    module: Vec<String>,
    code: String,
}

/// Every file of `engine/` with its module path and its code (comments and its `#[cfg(test)]
/// mod tests` block left out: a test module's `super` is the file itself).
fn module_files() -> Vec<ModuleFile> {
    let mut files = Vec::new();
    rust_files(Path::new("engine"), &mut files);
    files.sort();
    files
        .into_iter()
        .map(|path| {
            let src = std::fs::read_to_string(&path).unwrap();
            let src = match src.find("#[cfg(test)]\nmod tests {") {
                Some(i) => src[..i].to_owned(),
                None => src,
            };
            ModuleFile {
                module: module_path(&path),
                code: code_of(&src),
                path,
            }
        })
        .collect()
}

/// The module each path of `f` names: the longest known module the path starts with, or the
/// child that module re-exports the path's next name from.
fn imports(
    f: &ModuleFile,
    known: &BTreeSet<Vec<String>>,
    reexports: &BTreeMap<(Vec<String>, String), Vec<String>>,
) -> Vec<Vec<String>> {
    let mut out = Vec::new();
    let parent = |m: &[String]| m[..m.len().saturating_sub(1)].to_vec();
    for (root, base) in [
        ("crate", Vec::new()),
        ("super", parent(&f.module)),
        ("self", f.module.clone()),
    ] {
        for p in paths(&f.code, root) {
            let mut abs = base.clone();
            for seg in p {
                if seg == "super" {
                    abs = parent(&abs);
                } else {
                    abs.push(seg);
                }
            }
            let Some(k) = (0..=abs.len()).rev().find(|&k| known.contains(&abs[..k])) else {
                continue;
            };
            let mut target = abs[..k].to_vec();
            if let Some(child) = abs
                .get(k)
                .and_then(|n| reexports.get(&(target.clone(), n.clone())))
            {
                target = child.clone();
            }
            out.push(target);
        }
    }
    out
}

#[test]
fn no_file_imports_a_module_beside_it_that_imports_it_back() {
    let files = module_files();
    let known: BTreeSet<Vec<String>> = files.iter().map(|f| f.module.clone()).collect();
    // What each module re-exports from its children, by name.
    let mut reexports: BTreeMap<(Vec<String>, String), Vec<String>> = BTreeMap::new();
    for f in &files {
        for line in f.code.split(';') {
            let t = line.trim_start();
            let Some(rest) = ["pub use ", "pub(crate) use ", "pub(super) use "]
                .iter()
                .find_map(|p| t.strip_prefix(p))
            else {
                continue;
            };
            let mut all = Vec::new();
            tree(rest, &mut 0, Vec::new(), &mut all);
            for p in all {
                let Some(first) = p.first() else { continue };
                let mut child = f.module.clone();
                child.push(first.clone());
                if !known.contains(&child) {
                    continue;
                }
                let names = match p.last() {
                    Some(n) if p.len() > 1 => vec![n.clone()],
                    // A glob: every name the child makes public.
                    _ => {
                        let c = files.iter().find(|g| g.module == child).unwrap();
                        public_names(&c.code)
                    }
                };
                for n in names {
                    reexports.insert((f.module.clone(), n), child.clone());
                }
            }
        }
    }
    // Edges between modules side by side: for an import of `t` by a file of `m`, the two
    // children of their deepest common module that hold them.
    let mut edges: BTreeMap<Vec<String>, BTreeMap<Vec<String>, String>> = BTreeMap::new();
    for f in &files {
        for t in imports(f, &known, &reexports) {
            let common = f.module.iter().zip(&t).take_while(|(a, b)| a == b).count();
            if common == f.module.len() || common == t.len() {
                continue;
            }
            let (a, b) = (f.module[..=common].to_vec(), t[..=common].to_vec());
            edges
                .entry(a)
                .or_default()
                .entry(b)
                .or_insert_with(|| f.path.display().to_string());
        }
    }
    // A cycle: a module that reaches itself.
    let mut cycles = Vec::new();
    for start in edges.keys() {
        let mut seen = BTreeSet::new();
        let mut todo: Vec<(Vec<String>, Vec<String>)> = vec![(start.clone(), vec![])];
        while let Some((m, trail)) = todo.pop() {
            for (next, file) in edges.get(&m).into_iter().flatten() {
                let mut trail = trail.clone();
                trail.push(format!("{} -> {} ({file})", m.join("::"), next.join("::")));
                if next == start {
                    cycles.push(trail.join(", "));
                } else if seen.insert(next.clone()) {
                    todo.push((next.clone(), trail));
                }
            }
        }
    }
    cycles.sort();
    cycles.dedup();
    assert!(cycles.is_empty(), "import cycles:\n{}", cycles.join("\n"));
}

#[test]
fn the_cycle_check_reads_paths_as_the_compiler_resolves_them() {
    let known: BTreeSet<Vec<String>> = [
        vec![],
        vec!["signal".to_owned()],
        vec!["signal".into(), "detector".into()],
        vec!["signal".into(), "detector".into(), "config".into()],
        vec!["signal".into(), "encoder".into()],
    ]
    .into_iter()
    .collect();
    let mut reexports = BTreeMap::new();
    reexports.insert(
        (
            vec!["signal".into(), "detector".into()],
            "Config".to_owned(),
        ),
        vec!["signal".into(), "detector".into(), "config".into()],
    );
    let f = ModuleFile {
        path: "engine/signal/encoder.rs".into(),
        module: vec!["signal".into(), "encoder".into()],
        code: code_of(
            "use super::detector::{Config, Detector};\nuse crate::signal::detector::config::X;\n",
        ),
    };
    let mut got = imports(&f, &known, &reexports);
    got.sort();
    // `Config` through its re-export is the child's; `Detector`, defined in the module, the
    // module's.
    assert_eq!(
        got,
        [
            vec!["signal", "detector"],
            vec!["signal", "detector", "config"],
            vec!["signal", "detector", "config"],
        ]
    );
}
