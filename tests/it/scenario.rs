//! `seqrun test`: scenarios of task files, their snapshots, expectations and diffs, as a task
//! author uses them from the command line; and the invalid-scenario corpus.

use std::path::Path;
use std::process::{Command, Output};

use crate::common::{run, seed, seqrun};
use seqrun::cli::render_diagnostics;
use seqrun::scenario::{self, ScenarioError};

fn out(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// A lab's folder: a copy of the candy task, its shipped scenario and their snapshots.
fn lab() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for f in ["candy.yaml", "candy.scenario.yaml"] {
        std::fs::copy(Path::new("tasks").join(f), dir.path().join(f)).unwrap();
    }
    std::fs::create_dir(dir.path().join("snapshots")).unwrap();
    for s in 1..=3 {
        let f = format!("candy@seed-{s}.snap");
        std::fs::copy(
            Path::new("tasks/snapshots").join(&f),
            dir.path().join("snapshots").join(&f),
        )
        .unwrap();
    }
    dir
}

fn edit(path: &Path, from: &str, to: &str) {
    let text = std::fs::read_to_string(path).unwrap();
    assert!(text.contains(from), "{} has no `{from}`", path.display());
    std::fs::write(path, text.replacen(from, to, 1)).unwrap();
}

#[test]
fn the_shipped_scenarios_pass() {
    let o = seqrun(&["test", "tasks/"]);
    assert_eq!(o.status.code(), Some(0), "{}", out(&o));
    let text = out(&o);
    assert!(
        text.contains("ok      tasks/candy.scenario.yaml (seeds 1, 2, 3)"),
        "{text}"
    );
    assert!(text.contains("0 failed"), "{text}");
}

#[test]
fn a_scenario_run_is_the_run_of_seqrun_run_with_its_seed() {
    let s = scenario::load(Path::new("tasks/candy.scenario.yaml")).unwrap();
    let case = s.run(1).unwrap();
    let r = run("tasks/candy.yaml", seed(1));
    let hash = seqrun::spec::load_path(Path::new("tasks/candy.yaml"))
        .unwrap()
        .hash;
    // The same trace, but for the task's path as the scenario names it and the redactions.
    let expected = r
        .jsonl
        .trim_end()
        .replacen(
            "\"file\":\"tasks/candy.yaml\"",
            "\"file\":\"candy.yaml\"",
            1,
        )
        .replacen(&hash, scenario::REDACTED, 1)
        .replacen(
            &format!("\"seqrun\":\"{}\"", env!("CARGO_PKG_VERSION")),
            &format!("\"seqrun\":\"{}\"", scenario::REDACTED),
            1,
        );
    assert_eq!(case.snapshot, expected);
    assert_eq!(
        case.snapshot,
        s.run(1).unwrap().snapshot,
        "not deterministic"
    );
}

#[test]
fn a_changed_threshold_fails_with_a_stage_level_diff_and_accept_clears_it() {
    let lab = lab();
    let dir = lab.path().to_str().unwrap();
    let snap = lab.path().join("snapshots/candy@seed-1.snap");
    let pending = lab.path().join("snapshots/candy@seed-1.snap.new");
    let accepted = std::fs::read_to_string(&snap).unwrap();
    let o = seqrun(&["test", dir]);
    assert_eq!(o.status.code(), Some(0), "{}", out(&o));

    edit(
        &lab.path().join("candy.yaml"),
        "  threshold: 0.2 ",
        "  threshold: 0.05",
    );
    let o = seqrun(&["test", dir]);
    let text = out(&o);
    assert_eq!(o.status.code(), Some(1), "{text}");
    assert!(text.contains("FAILED  "), "{text}");
    assert!(text.contains("(seeds 1, 2, 3: 3 of 3 failed)"), "{text}");
    // What changed, as the task author thinks of it: the threshold, and where stages ended.
    let seed1 = text
        .split("  seed 1:\n")
        .nth(1)
        .and_then(|t| t.split("  seed 2:").next())
        .unwrap();
    assert!(
        seed1.contains("        gummies: threshold 0.05, was 0.2\n"),
        "{seed1}"
    );
    assert!(
        seed1.contains("        gummies completed at inference 14, was 11\n"),
        "{seed1}"
    );
    assert!(!seed1.contains("{\"event\""), "a raw JSON diff: {seed1}");
    // The new trace waits for review beside the old one, which is untouched.
    assert!(pending.exists());
    assert_eq!(std::fs::read_to_string(&snap).unwrap(), accepted);

    let o = seqrun(&["test", "--accept", dir]);
    assert_eq!(o.status.code(), Some(0), "{}", out(&o));
    assert!(out(&o).contains("3 snapshots written"), "{}", out(&o));
    assert!(!pending.exists());
    let now = std::fs::read_to_string(&snap).unwrap();
    assert_ne!(now, accepted);
    assert!(now.contains("\"threshold\":0.05"));
    let o = seqrun(&["test", dir]);
    assert_eq!(o.status.code(), Some(0), "{}", out(&o));
}

#[test]
fn a_missing_snapshot_is_written_as_pending_and_fails() {
    let lab = lab();
    let dir = lab.path().to_str().unwrap();
    std::fs::remove_file(lab.path().join("snapshots/candy@seed-2.snap")).unwrap();
    let o = seqrun(&["test", dir]);
    let text = out(&o);
    assert_eq!(o.status.code(), Some(1), "{text}");
    assert!(text.contains("no snapshot yet"), "{text}");
    assert!(text.contains("1 of 3 failed"), "{text}");
    let pending = lab.path().join("snapshots/candy@seed-2.snap.new");
    // In insta's format: a header between `---` lines, then the trace.
    let p = std::fs::read_to_string(&pending).unwrap();
    assert!(
        p.starts_with(
            "---\nsource: \"candy.scenario.yaml\"\nexpression: \"seed 2\"\n\
             input_file: \"candy.yaml\"\n---\n{\"event\":\"run_started\""
        ),
        "{p}"
    );
    // Accepting is renaming: the pending file is the snapshot.
    std::fs::rename(&pending, lab.path().join("snapshots/candy@seed-2.snap")).unwrap();
    let o = seqrun(&["test", dir]);
    assert_eq!(o.status.code(), Some(0), "{}", out(&o));
}

#[test]
fn a_snapshot_rewritten_by_cargo_insta_still_matches() {
    // `cargo insta accept` writes the header without quotes; only the contents count.
    let lab = lab();
    let snap = lab.path().join("snapshots/candy@seed-1.snap");
    let text = std::fs::read_to_string(&snap).unwrap();
    let body = text.split_once("\n---\n").unwrap().1;
    std::fs::write(
        &snap,
        format!("---\nsource: candy.scenario.yaml\nexpression: seed 1\ninput_file: candy.yaml\n---\n{body}"),
    )
    .unwrap();
    let o = seqrun(&["test", lab.path().to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", out(&o));
}

#[test]
fn broken_expectations_fail_with_what_happened_and_what_was_expected() {
    let lab = lab();
    std::fs::write(
        lab.path().join("strict.scenario.yaml"),
        "task: candy.yaml\n\
         seeds: [1]\n\
         sim: {stalls: [\"kinder#2\"]}\n\
         expect:\n\
         \x20 outcome: success\n\
         \x20 stages: [gummies, kinder#1, kinder#2]\n\
         \x20 truly_done: true\n\
         \x20 visits: [lollipop]\n\
         \x20 never_visits: [kinder#2]\n\
         \x20 transitions: [\"kinder#2 -> snickers#1\"]\n\
         \x20 max_inferences: {gummies: 5}\n",
    )
    .unwrap();
    let o = seqrun(&[
        "test",
        lab.path().join("strict.scenario.yaml").to_str().unwrap(),
    ]);
    let text = out(&o);
    assert_eq!(o.status.code(), Some(1), "{text}");
    let lines: Vec<&str> = text
        .lines()
        .filter(|l| l.starts_with("    ") && !l.contains("snapshot"))
        .map(str::trim)
        .collect();
    assert_eq!(
        lines,
        [
            "outcome: the run ended `aborted` (timeout in kinder#2), expected `success`",
            "stages: completed [gummies, kinder#1], expected [gummies, kinder#1, kinder#2]: the run completed 2, the next expected is `kinder#2`",
            "truly_done: the work of `kinder#2`, `snickers#1`, `snickers#2`, `lollipop` was never done (by ground truth)",
            "visits: `lollipop` never started",
            "never_visits: `kinder#2` started once",
            "transitions: `kinder#2 -> snickers#1` was never taken; no transition left `kinder#2`",
            "max_inferences: `gummies` took 11 inferences in attempt 1, at most 5 expected",
        ],
        "{text}"
    );
}

#[test]
fn init_writes_a_starter_scenario_and_its_snapshot() {
    let dir = tempfile::tempdir().unwrap();
    let task = dir.path().join("salad.yaml");
    std::fs::copy("tasks/salad.yaml", &task).unwrap();
    let o = seqrun(&["test", "--init", task.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", out(&o));
    let scenario = std::fs::read_to_string(dir.path().join("salad.scenario.yaml")).unwrap();
    assert!(
        scenario.contains("task: salad.yaml\nseeds: [0]\n"),
        "{scenario}"
    );
    assert!(
        scenario.contains(
            "  outcome: success\n  stages: [spinach, coleslaw, meatball, chicken, tomato, sauce, container]\n"
        ),
        "{scenario}"
    );
    assert!(dir.path().join("snapshots/salad@seed-0.snap").exists());
    let o = seqrun(&["test", dir.path().to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", out(&o));
    // It never overwrites a scenario.
    let o = seqrun(&["test", "--init", task.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(out(&o).contains("exists"), "{}", out(&o));
}

#[test]
fn junit_reports_one_case_per_seed_with_its_failure() {
    let lab = lab();
    edit(
        &lab.path().join("candy.yaml"),
        "  threshold: 0.2 ",
        "  threshold: 0.05",
    );
    std::fs::write(
        lab.path().join("broken.scenario.yaml"),
        "task: candy.yaml\nexpect: {stages: [gumies]}\n",
    )
    .unwrap();
    let o = seqrun(&["test", "--format", "junit", lab.path().to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2), "{}", out(&o));
    let xml = String::from_utf8(o.stdout).unwrap();
    // A standard XML parser reads it; the counts are those of the run.
    let parsed = Command::new("python3")
        .args([
            "-c",
            "import sys, xml.etree.ElementTree as E\n\
             r = E.fromstring(sys.stdin.read())\n\
             print(r.get('tests'), r.get('failures'), r.get('errors'))\n\
             for s in r: print(s.get('name').split('/')[-1], [(c.get('name'), [f.tag for f in c]) for c in s])",
        ])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .and_then(|mut c| {
            use std::io::Write;
            c.stdin.take().unwrap().write_all(xml.as_bytes())?;
            c.wait_with_output()
        })
        .unwrap();
    assert!(parsed.status.success(), "{xml}");
    assert_eq!(
        String::from_utf8_lossy(&parsed.stdout),
        "4 3 1\n\
         broken.scenario.yaml [('load', ['error'])]\n\
         candy.scenario.yaml [('seed 1', ['failure']), ('seed 2', ['failure']), ('seed 3', ['failure'])]\n",
        "{xml}"
    );
    assert!(xml.contains("gummies: threshold 0.05, was 0.2"), "{xml}");
    assert!(
        xml.contains("`stages` names `gumies`, which is not a stage of the task"),
        "{xml}"
    );
}

#[test]
fn a_task_file_is_not_taken_for_a_scenario() {
    let o = seqrun(&["test", "tasks/candy.yaml"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        out(&o).contains("`seqrun test --init tasks/candy.yaml` writes one"),
        "{}",
        out(&o)
    );
    let empty = tempfile::tempdir().unwrap();
    let o = seqrun(&["test", empty.path().to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(out(&o).contains("no scenario files"), "{}", out(&o));
}

#[test]
fn every_invalid_scenario_gets_located_diagnostics() {
    insta::glob!("..", "invalid-scenarios/*.yaml", |path| {
        let name = format!(
            "tests/invalid-scenarios/{}",
            path.file_name().unwrap().to_string_lossy()
        );
        let errs = match scenario::load(Path::new(&name)) {
            Ok(_) => panic!("{name} was accepted"),
            Err(ScenarioError::Invalid(e)) => e,
            Err(other) => panic!("{name}: not located: {other}"),
        };
        assert!(!errs.diagnostics.is_empty(), "{name}: no diagnostic");
        insta::assert_snapshot!(format!(
            "{}\n{}",
            errs.short(),
            render_diagnostics(&errs, false)
        ));
    });
}

#[test]
fn seqrun_check_checks_scenarios_with_their_task() {
    let o = seqrun(&[
        "check",
        "tasks/candy.scenario.yaml",
        "tasks/salad.scenario.yaml",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", out(&o));
    assert!(
        out(&o).contains("ok: tasks/candy.scenario.yaml (scenario of `candy`, 3 seeds)"),
        "{}",
        out(&o)
    );
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.scenario.yaml");
    std::fs::copy("tasks/candy.yaml", dir.path().join("candy.yaml")).unwrap();
    std::fs::write(&bad, "task: candy.yaml\nexpect: {visits: [snikers#1]}\n").unwrap();
    let o = seqrun(&["check", "--format", "short", bad.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert_eq!(
        String::from_utf8_lossy(&o.stderr).lines().next().unwrap(),
        format!(
            "{}:2:19: error: `visits` names `snikers#1`, which is not a stage of the task",
            bad.display()
        )
    );
}

#[test]
fn a_stage_left_before_its_work_was_done_breaks_no_sequence_error() {
    // The shipped noisy candy, with the expectation its noise cannot keep.
    let lab = lab();
    std::fs::write(
        lab.path().join("noisy.scenario.yaml"),
        "task: candy.yaml\nseeds: [1, 2]\n\
         sim: {noise: 0.15, dip_rate: 0.05, fault_rate: 0.02, image: 8x8}\n\
         expect: {no_sequence_error: true}\n",
    )
    .unwrap();
    let o = seqrun(&[
        "test",
        lab.path().join("noisy.scenario.yaml").to_str().unwrap(),
    ]);
    let text = out(&o);
    assert_eq!(o.status.code(), Some(1), "{text}");
    let broken: Vec<&str> = text
        .lines()
        .map(str::trim)
        .filter(|l| l.starts_with("no_sequence_error:"))
        .collect();
    assert_eq!(
        broken,
        [
            "no_sequence_error: `gummies`, `lollipop` completed before the work was done (by ground truth)",
            "no_sequence_error: `kinder#1` completed before the work was done (by ground truth)",
        ],
        "{text}"
    );
}
