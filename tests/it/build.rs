//! The build itself: the README's main job (`cargo run`) and the test command (`cargo test`)
//! must compile the dependencies once between them, which holds only while every crate they
//! share is built with the same features in both (the feature pins in Cargo.toml).

use std::collections::{BTreeMap, BTreeSet};
use std::process::Command;

/// `crate version` → its enabled features, as `cargo tree` resolves them: one feature list per
/// instance (a crate built for the host, as a build or proc-macro dependency, and for the
/// target is two).
fn features(edges: Option<&str>) -> BTreeMap<String, BTreeSet<String>> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let mut cmd = Command::new(cargo);
    cmd.args(["tree", "--locked", "--offline", "--prefix", "none"])
        .args(["--format", "{p}|{f}"]);
    if let Some(e) = edges {
        cmd.args(["--edges", e]);
    }
    let o = cmd.output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut out: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for l in String::from_utf8(o.stdout).unwrap().lines() {
        let Some((package, features)) = l.trim_end_matches(" (*)").split_once('|') else {
            continue;
        };
        // `name vX.Y.Z` (a path dependency adds its path).
        let id: Vec<&str> = package.split(' ').take(2).collect();
        out.entry(id.join(" "))
            .or_default()
            .insert(features.trim().to_owned());
    }
    out
}

#[test]
fn the_main_job_builds_its_dependencies_with_the_features_the_tests_use() {
    let run = features(Some("no-dev"));
    let test = features(None);
    assert!(run.len() > 100, "{}", run.len());
    let differ: Vec<String> = run
        .iter()
        .filter(|(id, f)| test.get(*id) != Some(f))
        .map(|(id, f)| {
            let t = test.get(id).map_or("not built".to_owned(), show);
            format!("{id}: `cargo run` {}, `cargo test` {t}", show(f))
        })
        .collect();
    assert!(
        differ.is_empty(),
        "pin these features in Cargo.toml, or CI builds these crates (and what depends on them) \
         twice:\n{}",
        differ.join("\n")
    );
}

fn show(instances: &BTreeSet<String>) -> String {
    let each: Vec<String> = instances.iter().map(|f| format!("[{f}]")).collect();
    each.join(" ")
}
