//! The `seqrun` binary: verbs, output and exit codes.

use std::path::Path;
use std::process::{Command, Output, Stdio};

use crate::common::{BIN, seqrun};

fn code(o: &Output) -> i32 {
    o.status.code().unwrap()
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn last_event(trace: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(trace).unwrap();
    serde_json::from_str(text.lines().last().unwrap()).unwrap()
}

#[test]
fn bare_task_runs_candy_on_the_simulator_and_says_so_first() {
    let dir = tempfile::tempdir().unwrap();
    let trace = dir.path().join("candy.jsonl");
    let o = seqrun(&["tasks/candy.yaml", "--trace", trace.to_str().unwrap()]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let out = stdout(&o);
    assert!(
        out.lines()
            .next()
            .unwrap()
            .contains("on the built-in simulator"),
        "{out}"
    );
    let order: Vec<&str> = out
        .lines()
        .filter(|l| l.starts_with('│') && l.contains("completion"))
        .map(|l| l.split('┆').nth(1).unwrap().trim())
        .collect();
    assert_eq!(
        order,
        [
            "gummies",
            "kinder#1",
            "kinder#2",
            "snickers#1",
            "snickers#2",
            "lollipop"
        ]
    );
    assert!(out.contains("outcome: success"), "{out}");
    assert_eq!(last_event(&trace)["outcome"], "success");
}

#[test]
fn same_seed_writes_byte_identical_trace_files() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a.jsonl");
    let b = dir.path().join("b.jsonl");
    for t in [&a, &b] {
        let o = seqrun(&[
            "run",
            "tasks/salad.yaml",
            "--seed",
            "17",
            "-q",
            "--trace",
            t.to_str().unwrap(),
        ]);
        assert_eq!(code(&o), 0, "{}", stderr(&o));
    }
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
}

#[test]
fn default_trace_goes_under_runs_named_after_the_task() {
    let dir = tempfile::tempdir().unwrap();
    let task = std::fs::canonicalize("tasks/candy.yaml").unwrap();
    let o = Command::new(BIN)
        .args([task.to_str().unwrap(), "-q"])
        .current_dir(dir.path())
        .output()
        .unwrap();
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let files: Vec<_> = std::fs::read_dir(dir.path().join("runs"))
        .unwrap()
        .collect();
    assert_eq!(files.len(), 1);
    let name = files[0]
        .as_ref()
        .unwrap()
        .file_name()
        .into_string()
        .unwrap();
    assert!(
        name.starts_with("candy-") && name.ends_with(".jsonl"),
        "{name}"
    );
}

#[test]
fn check_accepts_the_shipped_tasks() {
    let o = seqrun(&["check", "tasks/candy.yaml", "tasks/salad.yaml"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert!(stdout(&o).contains("ok: tasks/candy.yaml (task `candy`, 6 stages)"));
}

#[test]
fn check_reports_every_invalid_file_with_locations_and_exits_2() {
    let mut files: Vec<String> = std::fs::read_dir("tests/invalid")
        .unwrap()
        .map(|e| e.unwrap().path().to_string_lossy().into_owned())
        .collect();
    files.sort();
    let mut args = vec!["check"];
    args.extend(files.iter().map(String::as_str));
    let o = seqrun(&args);
    assert_eq!(code(&o), 2);
    let err = stderr(&o);
    for f in &files {
        assert!(
            err.contains(&format!("[{f}:")),
            "no located diagnostic for {f}"
        );
    }
    assert!(err.contains(&format!(
        "{} of {} task files have errors",
        files.len(),
        files.len()
    )));
    let short = seqrun(&[
        "check",
        "--format",
        "short",
        "tests/invalid/unknown-arm.yaml",
    ]);
    assert_eq!(code(&short), 2);
    assert_eq!(
        stderr(&short).lines().next().unwrap(),
        "tests/invalid/unknown-arm.yaml:15:10: error: unknown arm `rigth`"
    );
}

/// Renders DOT with Graphviz, failing the test if it does not render; the SVG.
pub fn render_dot(text: &str) -> String {
    let mut dot = match Command::new("dot")
        .arg("-Tsvg")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
    {
        Ok(c) => c,
        Err(e) => {
            panic!("Graphviz `dot` is needed for this test ({e}); `bash tests/run` installs it")
        }
    };
    use std::io::Write;
    dot.stdin
        .take()
        .unwrap()
        .write_all(text.as_bytes())
        .unwrap();
    let out = dot.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[test]
fn graph_prints_dot_that_graphviz_renders() {
    let o = seqrun(&["graph", "tasks/candy.yaml", "--format", "dot"]);
    assert_eq!(code(&o), 0);
    insta::assert_snapshot!("candy_dot", stdout(&o));
    let svg = render_dot(&stdout(&o));
    assert!(svg.contains("<svg") && svg.contains("kinder#2"));
}

#[test]
fn graph_prints_mermaid() {
    let o = seqrun(&["graph", "tests/tasks/stress.yaml", "--format", "mermaid"]);
    assert_eq!(code(&o), 0);
    insta::assert_snapshot!("stress_mermaid", stdout(&o));
}

#[test]
fn schema_prints_the_checked_in_schema() {
    let o = seqrun(&["schema"]);
    assert_eq!(code(&o), 0);
    assert_eq!(
        stdout(&o),
        std::fs::read_to_string("schema/task.schema.json").unwrap()
    );
}

#[test]
fn exit_codes() {
    let dir = tempfile::tempdir().unwrap();
    let t = |name: &str| dir.path().join(name).to_string_lossy().into_owned();
    // 1: the task ran but did not succeed (aborted; skipped stages).
    let abort = seqrun(&[
        "tests/tasks/stress.yaml",
        "-q",
        "--sim-stall",
        "grasp",
        "--trace",
        &t("a.jsonl"),
    ]);
    assert_eq!(code(&abort), 1, "{}", stdout(&abort));
    assert!(stdout(&abort).contains("outcome: aborted"));
    let skip = seqrun(&[
        "tests/tasks/stress.yaml",
        "-q",
        "--sim-stall",
        "place",
        "--trace",
        &t("s.jsonl"),
    ]);
    assert_eq!(code(&skip), 1);
    assert!(stdout(&skip).contains("outcome: failed"));
    // 2: invalid input of every kind.
    for args in [
        vec!["tests/invalid/repeat-zero.yaml"],
        vec!["no/such/task.yaml"],
        vec!["tasks/candy.yaml", "--no-such-flag"],
        vec!["tasks/candy.yaml", "--sim-stall", "nosuch"],
        vec!["tasks/candy.yaml", "--sim-image", "big"],
        vec!["graph", "tests/invalid/empty-file.yaml"],
        vec!["check"],
    ] {
        let o = seqrun(&args);
        assert_eq!(code(&o), 2, "{args:?}: {}", stderr(&o));
    }
    // Help and version are not errors.
    assert_eq!(code(&seqrun(&["--help"])), 0);
    assert_eq!(code(&seqrun(&["--version"])), 0);
}

#[test]
fn bench_stop_compares_synchronous_and_pipelined_stop_latency() {
    let o = seqrun(&[
        "bench",
        "stop",
        "tasks/candy.yaml",
        "--seeds",
        "5",
        "--json",
    ]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let rows = v["strategies"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[0]["strategy"]["inference"], "synchronous");
    assert_eq!(rows[1]["strategy"]["inference"], "pipelined");
    for r in rows {
        assert_eq!(r["episodes"], 5);
        assert_eq!(r["succeeded"], 5);
    }
    let median = |r: &serde_json::Value| r["late_median_ms"].as_f64().unwrap();
    assert!(median(&rows[1]) < median(&rows[0]), "{v}");
    // The table says the same.
    let o = seqrun(&["bench", "stop", "tasks/candy.yaml", "--seeds", "5"]);
    assert_eq!(code(&o), 0);
    assert!(stdout(&o).contains("pipelined"), "{}", stdout(&o));
}

#[test]
fn bench_accuracy_prints_every_noise_level_and_rejects_bad_arguments() {
    let o = seqrun(&[
        "bench",
        "accuracy",
        "tasks/candy.yaml",
        "--seeds",
        "3",
        "--calibration-runs",
        "10",
        "--json",
    ]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let cols = v.as_array().unwrap();
    let noises: Vec<&str> = cols.iter().map(|c| c["noise"].as_str().unwrap()).collect();
    assert_eq!(noises, ["default", "high", "seqvla-j"]);
    assert_eq!(cols[2]["sim"]["preset"], "seqvla-j");
    for c in cols {
        let kinds: Vec<&str> = c["strategies"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["strategy"]["kind"].as_str().unwrap())
            .collect();
        assert_eq!(kinds.iter().filter(|k| **k == "fixed_budget").count(), 2);
        assert_eq!(kinds.iter().filter(|k| **k == "gate").count(), 4);
        // The evidence gate at the three default error rates, synchronous and pipelined,
        // without and with its onset model.
        assert_eq!(kinds.iter().filter(|k| **k == "evidence").count(), 12);
        let with_onset = c["strategies"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|s| s["strategy"]["gate"]["onset"].is_array())
            .count();
        assert_eq!(with_onset, 6);
    }
    let o = seqrun(&["bench", "accuracy", "tasks/candy.yaml", "--threshold", "2"]);
    assert_eq!(code(&o), 2);
    let o = seqrun(&["bench", "stop", "tests/invalid/unknown-inference.yaml"]);
    assert_eq!(code(&o), 2);
    assert!(
        stderr(&o).contains("unknown-inference.yaml:13:16"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn the_summary_table_has_a_header_for_every_column() {
    let dir = tempfile::tempdir().unwrap();
    let trace = dir.path().join("candy.jsonl");
    let o = seqrun(&["tasks/candy.yaml", "-q", "--trace", trace.to_str().unwrap()]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let out = stdout(&o);
    let cells = |l: &str| -> Vec<String> {
        l.trim_matches('│')
            .split('┆')
            .map(|c| c.trim().to_owned())
            .collect()
    };
    let mut rows = out.lines().filter(|l| l.starts_with('│')).map(cells);
    let header = rows.next().unwrap();
    assert_eq!(header.last().map(String::as_str), Some("safety"), "{out}");
    assert!(header.iter().all(|h| !h.is_empty()), "{header:?}");
    for row in rows {
        assert_eq!(row.len(), header.len(), "{row:?}");
    }
}

#[test]
fn check_and_run_report_a_missing_or_broken_head_at_its_location() {
    let dir = tempfile::tempdir().unwrap();
    let task = crate::common::candy_with(dir.path(), "  head: heads/missing.safetensors");
    // `head:` is on line 10, right after `defaults:`; its value from column 9.
    let at = format!("{task}:10:9");
    let o = seqrun(&["check", &task, "--format", "short"]);
    assert_eq!(code(&o), 2);
    assert!(stderr(&o).contains(&at), "{}", stderr(&o));
    assert!(stderr(&o).contains("does not exist"), "{}", stderr(&o));
    let o = seqrun(&["check", &task]);
    assert_eq!(code(&o), 2);
    assert!(
        stderr(&o).contains("seqrun::head-unreadable"),
        "{}",
        stderr(&o)
    );
    assert!(
        stderr(&o).contains("heads/missing.safetensors"),
        "{}",
        stderr(&o)
    );
    // `run` says the same, before anything moves.
    let trace = dir.path().join("t.jsonl");
    let o = seqrun(&["run", &task, "-q", "--trace", trace.to_str().unwrap()]);
    assert_eq!(code(&o), 2);
    assert!(
        stderr(&o).contains("seqrun::head-unreadable"),
        "{}",
        stderr(&o)
    );
    // A file that is there but is not a head.
    std::fs::create_dir(dir.path().join("heads")).unwrap();
    std::fs::write(dir.path().join("heads/missing.safetensors"), b"not a head").unwrap();
    let o = seqrun(&["check", &task, "--format", "short"]);
    assert_eq!(code(&o), 2);
    let err = stderr(&o);
    assert!(
        err.contains(&at) && err.contains("cannot load the completion head"),
        "{err}"
    );
}

#[test]
fn bench_flow_shows_recovery_completing_runs_and_state_selection_saving_time() {
    let o = seqrun(&["bench", "flow", "--seeds", "40", "--json"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let studies = v.as_array().unwrap();
    assert_eq!(studies.len(), 2);
    let row = |s: usize, name: &str| -> serde_json::Value {
        studies[s]["rows"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["name"] == name)
            .unwrap_or_else(|| panic!("no row {name}"))
            .clone()
    };
    let n = |r: &serde_json::Value, k: &str| r[k].as_f64().unwrap();
    let plain = row(0, "salad (no recovery)");
    let recovery = row(0, "salad-recovery");
    assert!(n(&recovery, "completed") > n(&plain, "completed"), "{v}");
    assert!(n(&recovery, "recovered") > 0.0);
    assert_eq!(n(&plain, "recovered"), 0.0);
    let listed = row(1, "candy-any-order, select: listed");
    let state = row(1, "candy-any-order, select: state");
    assert!(
        n(&state, "makespan_median_s") < n(&listed, "makespan_median_s"),
        "{v}"
    );
    for r in [&plain, &recovery, &listed, &state] {
        assert_eq!(n(r, "sequence_errors"), 0.0, "{r}");
        assert_eq!(n(r, "episodes"), 40.0);
    }
    let o = seqrun(&["bench", "flow", "--fail-rate", "2"]);
    assert_eq!(code(&o), 2);
    let o = seqrun(&["bench", "flow", "--tasks", "tests"]);
    assert_eq!(code(&o), 2);
}

#[test]
fn a_budget_run_reproduces_the_fixed_budget_row_of_bench_accuracy() {
    // The evidence gate's calibration does not touch the budget rows: ten runs, not 500.
    let o = seqrun(&[
        "bench",
        "accuracy",
        "tasks/candy.yaml",
        "--seeds",
        "4",
        "--calibration-runs",
        "10",
        "--json",
    ]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let row = &v[0]["strategies"][0];
    assert_eq!(row["strategy"]["kind"], "fixed_budget");
    let secs = row["strategy"]["seconds"].as_f64().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (mut early, mut late, mut stops) = (0u64, 0.0, 0usize);
    for seed in 0..4 {
        let trace = dir.path().join(format!("t{seed}.jsonl"));
        let o = seqrun(&[
            "run",
            "tasks/candy.yaml",
            "--completion",
            &format!("budget={secs}"),
            "--seed",
            &seed.to_string(),
            "-q",
            "--trace",
            trace.to_str().unwrap(),
        ]);
        assert_eq!(code(&o), 0, "{}", stderr(&o));
        let ev: Vec<serde_json::Value> = std::fs::read_to_string(&trace)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(ev[0]["completion"], format!("budget={secs}"));
        // Every stage ended on its budget, none on `p`.
        for e in ev.iter().filter(|e| e["event"] == "stop") {
            assert_eq!(e["reason"], "budget", "{e}");
        }
        early += ev
            .iter()
            .filter(|e| e["event"] == "truth" && e["what"] == "left_undone")
            .count() as u64;
        // Lateness: from a stage's work truly done to the robot's next stop.
        let mut done_at: Option<f64> = None;
        for e in &ev {
            match e["event"].as_str() {
                Some("truth") if e["what"] == "complete" => done_at = e["t_ms"].as_f64(),
                Some("stop") => {
                    if let Some(t) = done_at.take() {
                        late += e["t_ms"].as_f64().unwrap() - t;
                        stops += 1;
                    }
                }
                _ => {}
            }
        }
    }
    assert_eq!(early, row["early"].as_u64().unwrap());
    let mean = late / stops as f64;
    let bench = row["late_mean_ms"].as_f64().unwrap();
    assert!(
        (mean - bench).abs() < 1e-6,
        "runs {mean} ms, bench {bench} ms"
    );
    assert_eq!(row["succeeded"], 4);
    let o = seqrun(&["run", "tasks/candy.yaml", "--completion", "budget=-1"]);
    assert_eq!(code(&o), 2);
}
