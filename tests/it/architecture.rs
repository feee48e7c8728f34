//! ARCHITECTURE.md is the first file a newcomer reads: every file path and every code symbol
//! it names in backticks must exist. Paths are read from the repository root, or from
//! `engine/` for the crate's own files (`compile/graph.rs`); a bare file name (`join.rs`, in a
//! list after its directory) must be a file somewhere in the tree. A symbol — a type
//! (`TaskGraph`), a path (`Executor::leave`, `sim::Stepped`), a call (`score(state, images,
//! prompt)`) — must be declared in `engine/`: each segment's name a declaration (a type, a
//! function, a module, a variant, a constant, a field) of the crate.

use std::collections::BTreeSet;
use std::path::Path;

fn files(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        if name.starts_with('.') || name == "target" {
            continue;
        }
        if path.is_dir() {
            files(&path, out);
        } else {
            out.push(path);
        }
    }
}

/// The names the crate declares: types, functions, modules, variants, constants, fields,
/// macros, and its files' module names.
fn declared() -> BTreeSet<String> {
    let mut all = Vec::new();
    files(Path::new("engine"), &mut all);
    let mut names = BTreeSet::new();
    let ident = |s: &str| -> String {
        s.chars()
            .take_while(|c| c.is_alphanumeric() || *c == '_')
            .collect()
    };
    // What the std prelude gives every file.
    names.extend(
        [
            "Drop", "Clone", "Default", "Send", "Sync", "Box", "Vec", "String", "Option", "Result",
        ]
        .map(str::to_owned),
    );
    for f in all
        .iter()
        .filter(|f| f.extension().is_some_and(|e| e == "rs"))
    {
        let stem = f.file_stem().unwrap().to_string_lossy().into_owned();
        names.insert(stem);
        if let Some(dir) = f.parent().and_then(|d| d.file_name()) {
            names.insert(dir.to_string_lossy().into_owned());
        }
        let src = std::fs::read_to_string(f).unwrap();
        for line in src.lines() {
            let t = line.trim_start();
            // A trait or type a file imports from another crate (`JsonSchema`, `Deserialize`).
            if let Some(u) = t.strip_prefix("use ") {
                for part in u.split([',', '{', '}', ';', ' ']) {
                    if let Some(last) = part.rsplit("::").next() {
                        names.insert(ident(last));
                    }
                }
            }
            let t = t
                .strip_prefix("pub(crate) ")
                .or_else(|| t.strip_prefix("pub(super) "))
                .or_else(|| t.strip_prefix("pub "))
                .unwrap_or(t);
            let t = t.trim_start_matches("async ").trim_start_matches("unsafe ");
            for kw in [
                "struct ",
                "enum ",
                "trait ",
                "type ",
                "fn ",
                "mod ",
                "const ",
                "static ",
                "macro_rules! ",
            ] {
                if let Some(r) = t.strip_prefix(kw) {
                    names.insert(ident(r));
                }
            }
            // Variants and fields: `Name,` `Name(..)`, `Name {`, `name: Type`.
            let first = ident(t);
            if !first.is_empty() {
                let rest = &t[first.len()..];
                if rest.starts_with([',', '(', ' ', ':', '{']) || rest.is_empty() {
                    names.insert(first);
                }
            }
        }
    }
    names
}

/// The backticked spans of the file's prose (code blocks left out).
fn quoted(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut in_block = false;
    let mut prose = String::new();
    for line in text.lines() {
        if line.trim_start().starts_with("```") {
            in_block = !in_block;
            continue;
        }
        if !in_block {
            prose.push_str(line);
            prose.push('\n');
        }
    }
    let mut parts = prose.split('`');
    parts.next();
    while let (Some(q), _) = (parts.next(), parts.next()) {
        out.push(q.replace('\n', " "));
    }
    out
}

/// Named in backticks but not files of this tree: a LeRobot dataset's layout and what a run
/// writes (`target/`, `runs/`); key expressions (`<prefix>/status`), stage paths
/// (`dish#2/spinach`), URLs (`/api/fleet`) and globs are not paths.
fn is_path(q: &str) -> bool {
    let elsewhere = ["meta", "meta/", "data/", "target/", "runs/"];
    !q.contains(' ')
        && !q.contains("::")
        && !q.contains(['<', '#', '*'])
        && !q.starts_with('/')
        && !elsewhere
            .iter()
            .any(|p| q == p.trim_end_matches('/') || q.starts_with(p))
        && (q.contains('/')
            || [
                ".rs", ".py", ".md", ".yaml", ".json", ".json5", ".html", ".toml", ".sh",
            ]
            .iter()
            .any(|e| q.ends_with(e)))
}

/// A code symbol: a path with `::`, a call, or a CamelCase name (not an acronym).
fn symbol(q: &str) -> Option<Vec<String>> {
    let head = q.split('(').next().unwrap_or(q);
    let is_call = q.contains('(') && q.ends_with(')');
    if head.contains(' ') || head.is_empty() || head.contains(['*', '<', '>', '.', '-', '=', '[']) {
        return None;
    }
    let segs: Vec<String> = head.split("::").map(str::to_owned).collect();
    if segs
        .iter()
        .any(|s| s.is_empty() || !s.chars().all(|c| c.is_alphanumeric() || c == '_'))
    {
        return None;
    }
    let camel = |s: &str| {
        s.chars().next().is_some_and(char::is_uppercase) && s.chars().any(char::is_lowercase)
    };
    // `crate::module`: a pattern, not a path.
    if segs.last().is_some_and(|s| s == "module") {
        return None;
    }
    let rooted = matches!(segs[0].as_str(), "seqrun" | "crate");
    let segs: Vec<String> = segs
        .into_iter()
        .filter(|s| s != "seqrun" && s != "crate")
        .collect();
    (segs.len() > 1 || is_call || rooted || camel(&segs[0])).then_some(segs)
}

#[test]
fn every_path_and_symbol_architecture_md_names_exists() {
    let text = std::fs::read_to_string("ARCHITECTURE.md").unwrap();
    let mut tree = Vec::new();
    files(Path::new("."), &mut tree);
    // Every file's and directory's name, for a bare name in a list after its directory.
    let names: BTreeSet<String> = tree
        .iter()
        .flat_map(|p| p.components())
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect();
    let declared = declared();
    let mut missing = Vec::new();
    for q in quoted(&text) {
        if is_path(&q) {
            let q = q.trim_end_matches('/');
            // A clone holds the repository only: nothing beside it may be named.
            let inside = !q.starts_with("../") && !Path::new(q).is_absolute();
            let found = inside
                && (Path::new(q).exists()
                    || Path::new("engine").join(q).exists()
                    || (!q.contains('/') && names.contains(q)));
            if !found {
                missing.push(format!("path `{q}`"));
            }
        } else if let Some(segs) = symbol(&q) {
            for s in &segs {
                if !declared.contains(s) {
                    missing.push(format!("`{s}` of `{q}`"));
                }
            }
        }
    }
    missing.dedup();
    assert!(
        missing.is_empty(),
        "ARCHITECTURE.md names what is not in the tree:\n{}",
        missing.join("\n")
    );
}

#[test]
fn the_check_tells_paths_and_symbols_from_prose() {
    assert!(is_path("compile/graph.rs") && is_path("examples/aloha_sim/") && is_path("join.rs"));
    assert!(!is_path("seqrun run --clock steps") && !is_path("sim::Stepped"));
    for q in [
        "<prefix>/status",
        "dish#2/spinach",
        "/api/fleet",
        "*.scenario.yaml",
        "meta/stats.json",
    ] {
        assert!(!is_path(q), "{q}");
    }
    assert_eq!(
        symbol("Executor::leave"),
        Some(vec!["Executor".to_owned(), "leave".to_owned()])
    );
    assert_eq!(
        symbol("score(state, images, prompt)"),
        Some(vec!["score".to_owned()])
    );
    assert_eq!(symbol("TaskGraph"), Some(vec!["TaskGraph".to_owned()]));
    // Acronyms, plain words, task-file fields and flags are prose.
    for q in [
        "JSON",
        "end",
        "on_timeout",
        "--clock",
        "p < threshold",
        "seqrun::exec::*",
        "crate::module",
    ] {
        assert_eq!(symbol(q), None, "{q}");
    }
    assert_eq!(
        quoted("a `b` c\n```\n`d`\n```\n`e`"),
        ["b".to_owned(), "e".to_owned()]
    );
    let declared = declared();
    assert!(
        declared.contains("TaskGraph") && declared.contains("leave") && declared.contains("graph")
    );
    assert!(!declared.contains("NoSuchThing"));
}
