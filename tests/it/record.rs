//! `--record DIR`: LeRobot v3.0 datasets, read back with pyarrow (`tests/lerobot_check.py`)
//! and checked against the trace and its ground truth; interrupted and failing recordings;
//! the record → fit → run loop through a dataset.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::common::{BIN, PACE, candy_with, engine, python, python_script, wait_exit};

/// Checks the dataset against the trace with pyarrow; `partial` for a killed run.
fn check(dataset: &Path, trace: &Path, partial: bool) -> String {
    check_with(dataset, trace, if partial { &["--partial"] } else { &[] })
}

/// Checks the dataset against the trace with pyarrow, with these options of the check.
fn check_with(dataset: &Path, trace: &Path, options: &[&str]) -> String {
    let mut cmd = Command::new(python());
    cmd.args(["tests/lerobot_check.py"])
        .arg(dataset)
        .arg(trace)
        .args(options);
    let o = cmd.output().unwrap();
    assert!(
        o.status.success(),
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn record(task: &str, dir: &Path, extra: &[&str]) -> (std::process::Output, std::path::PathBuf) {
    let dataset = dir.join("ds");
    let trace = dir.join("t.jsonl");
    let mut args = vec![
        "run",
        task,
        "--sim-image",
        "24x32",
        "-q",
        "--record",
        dataset.to_str().unwrap(),
        "--trace",
        trace.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    (engine(&args), dataset)
}

/// [`record`], which must succeed, and the dataset [`check`]ed against its trace: the dataset
/// and what the check printed.
fn record_checked(task: &str, dir: &Path, extra: &[&str]) -> (std::path::PathBuf, String) {
    let (o, dataset) = record(task, dir, extra);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let out = check(&dataset, &dir.join("t.jsonl"), false);
    (dataset, out)
}

#[test]
fn a_simulated_run_is_a_dataset_with_every_step_and_labels_from_ground_truth() {
    let dir = tempfile::tempdir().unwrap();
    let (_, out) = record_checked("tasks/candy.yaml", dir.path(), &["--seed", "3"]);
    assert!(out.contains("6 episodes"), "{out}");
    // Failed attempts (an item slipped) and recoveries are episodes too, each its own task.
    let dir = tempfile::tempdir().unwrap();
    let (o, dataset) = record(
        "tasks/salad-recovery.yaml",
        dir.path(),
        &[
            "--seed",
            "5",
            "--sim-fail-rate",
            "0.3",
            "--sim-fail-on",
            "right_items",
        ],
    );
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    check(&dataset, &dir.path().join("t.jsonl"), false);
}

#[test]
fn the_dataset_check_fails_a_dataset_that_does_not_match_its_trace_even_under_python_o() {
    // The check is what the recording tests stand on: it must fail where the labels and the
    // trace disagree, also with `python -O` (which strips `assert`).
    let dir = tempfile::tempdir().unwrap();
    let (dataset, _) = record_checked("tasks/candy.yaml", dir.path(), &["--seed", "3"]);
    let trace = dir.path().join("t.jsonl");
    // The trace without its first `complete` truth: that attempt's frames would all be "in
    // progress", and the dataset says otherwise.
    let text = std::fs::read_to_string(&trace).unwrap();
    let k = text
        .lines()
        .position(|l| l.contains("\"event\":\"truth\"") && l.contains("\"what\":\"complete\""))
        .expect("a complete truth in the trace");
    let tampered: String = text
        .lines()
        .enumerate()
        .filter(|&(i, _)| i != k)
        .map(|(_, l)| format!("{l}\n"))
        .collect();
    let bad = dir.path().join("bad.jsonl");
    std::fs::write(&bad, tampered).unwrap();
    for flags in [&[][..], &["-O"][..]] {
        let o = Command::new(python())
            .args(flags)
            .arg("tests/lerobot_check.py")
            .arg(&dataset)
            .arg(&bad)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{flags:?}: {err}");
        assert!(err.contains("CheckFailed"), "{flags:?}: {err}");
    }
}

#[test]
fn record_every_keeps_every_nth_executed_step_of_each_episode() {
    let dir = tempfile::tempdir().unwrap();
    let (o, dataset) = record(
        "tasks/candy.yaml",
        dir.path(),
        &["--seed", "3", "--record-every", "5"],
    );
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let ev = crate::common::events(&dir.path().join("t.jsonl"));
    let mut steps: Vec<(String, u64)> = Vec::new();
    for e in ev.iter().filter(|e| e["event"] == "actions") {
        let stage = e["stage"].as_str().unwrap().to_owned();
        let n = e["steps"].as_u64().unwrap();
        match steps.last_mut() {
            Some((s, total)) if *s == stage => *total += n,
            _ => steps.push((stage, n)),
        }
    }
    let script = format!(
        "import json, collections, pyarrow.dataset as ds\n\
         t = ds.dataset('{d}/data', format='parquet').to_table().to_pydict()\n\
         c = collections.Counter(t['episode_index'])\n\
         print(json.dumps([json.load(open('{d}/meta/info.json'))['fps']] + [c[e] for e in sorted(c)]))",
        d = dataset.display()
    );
    let got: Vec<f64> = serde_json::from_str(python_script(&script).trim()).unwrap();
    // 50 Hz control, every 5th step: 10 frames a second; per episode a frame for steps
    // 0, 5, 10, ... of its executed steps.
    assert_eq!(got[0], 10.0);
    let frames: Vec<u64> = got[1..].iter().map(|&n| n as u64).collect();
    let expected: Vec<u64> = steps.iter().map(|(_, n)| n.div_ceil(5)).collect();
    assert_eq!(frames, expected, "{steps:?}");
}

#[test]
fn pipelined_runs_record_every_step_too() {
    let dir = tempfile::tempdir().unwrap();
    let task = candy_with(dir.path(), "  inference: pipelined");
    record_checked(&task, dir.path(), &["--seed", "1"]);
}

#[test]
fn a_parallel_region_records_an_episode_per_branch_attempt_with_each_control_step_it_ran_for() {
    // candy-dual: both arms at once. Each branch's stage attempt is its own episode (its own
    // prompt), with a frame for every control step of the robot from its start to its stop,
    // labelled by its own item's ground truth (lerobot_check.py reads that off the trace).
    let dir = tempfile::tempdir().unwrap();
    let (dataset, out) = record_checked("tasks/candy-dual.yaml", dir.path(), &["--seed", "2"]);
    assert!(out.contains("6 episodes"), "{out}");
    // The two branches' first attempts ran side by side: their frames are the same control
    // steps, seen for two prompts.
    let script = format!(
        "import json, pyarrow.dataset as ds, pyarrow.parquet as pq\n\
         t = ds.dataset('{d}/data', format='parquet').to_table().to_pydict()\n\
         eps = pq.read_table('{d}/meta/episodes/chunk-000/file-000.parquet').to_pydict()\n\
         first = {{}}\n\
         for e, task in zip(eps['episode_index'], eps['tasks']):\n\
         \x20   states = [s for s, i in zip(t['observation.state'], t['episode_index']) if i == e]\n\
         \x20   first.setdefault(task[0], states[0])\n\
         print(json.dumps(first['Pick up the gummies'] == first['Pick up the snickers']))",
        d = dataset.display()
    );
    assert_eq!(python_script(&script).trim(), "true");
}

/// A recorded run against the Python VLA on a paced simulated robot, so that it lasts long
/// enough to be stopped in the middle; returns it once `episodes` are written.
fn slow_recording(dir: &Path, episodes: u64) -> (crate::common::Peer, std::process::Child) {
    let port = crate::common::free_port();
    let vla = crate::common::python_vla(port, &["--schedule", "0.9*12,0.1"]);
    let dataset = dir.join("ds");
    let child = Command::new(BIN)
        .args([
            "run",
            "tasks/candy.yaml",
            "--vla",
            "zenoh",
            "--robot",
            "sim",
            "--sim-pace",
            PACE,
            "--sim-image",
            "24x32",
            "--connect",
            &format!("tcp/127.0.0.1:{port}"),
            "-q",
            "--record",
        ])
        .arg(&dataset)
        .arg("--trace")
        .arg(dir.join("t.jsonl"))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    loop {
        let written = std::fs::read_to_string(dataset.join("meta/info.json"))
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .and_then(|v| v["total_episodes"].as_u64())
            .unwrap_or(0);
        if written >= episodes {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "no episodes written"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    (vla, child)
}

#[test]
fn sigint_and_sigterm_close_the_episode_they_interrupt_and_kill_9_leaves_the_finished_ones() {
    for (signal, code) in [("-INT", 130), ("-TERM", 143)] {
        let dir = tempfile::tempdir().unwrap();
        let (_vla, mut child) = slow_recording(dir.path(), 2);
        let pid = child.id().to_string();
        Command::new("kill").args([signal, &pid]).status().unwrap();
        let status = wait_exit(&mut child, 20);
        assert_eq!(status.code(), Some(code), "{signal}");
        let out = check(&dir.path().join("ds"), &dir.path().join("t.jsonl"), false);
        assert!(!out.contains(" 0 episodes"), "{out}");
    }

    let dir = tempfile::tempdir().unwrap();
    let (_vla, mut child) = slow_recording(dir.path(), 2);
    child.kill().unwrap();
    child.wait().unwrap();
    check(&dir.path().join("ds"), &dir.path().join("t.jsonl"), true);
}

#[test]
fn a_write_error_stops_the_run_with_the_robot_at_home() {
    let dir = tempfile::tempdir().unwrap();
    let dataset = dir.path().join("ds");
    std::fs::create_dir_all(&dataset).unwrap();
    // `data` is a file: the first episode cannot be written.
    std::fs::write(dataset.join("data"), b"in the way").unwrap();
    let trace = dir.path().join("t.jsonl");
    let o = engine(&[
        "run",
        "tasks/candy.yaml",
        "-q",
        "--record",
        dataset.to_str().unwrap(),
        "--trace",
        trace.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("the robot was stopped and sent home"), "{err}");
    // The trace stops at the transition whose episode could not be written; the file is whole.
    let ev = crate::common::events(&trace);
    let last = ev.last().unwrap();
    assert_eq!(last["event"], "transition", "{last}");
    // A second recording into the same directory is refused once it holds a dataset.
    let dir = tempfile::tempdir().unwrap();
    let (o, dataset) = record("tasks/candy.yaml", dir.path(), &[]);
    assert_eq!(o.status.code(), Some(0));
    let again_trace = dir.path().join("again.jsonl");
    let again = engine(&[
        "run",
        "tasks/candy.yaml",
        "-q",
        "--trace",
        again_trace.to_str().unwrap(),
        "--record",
        dataset.to_str().unwrap(),
    ]);
    assert_eq!(again.status.code(), Some(2));
    // The trace of the run that never started says why.
    let ev = crate::common::events(&again_trace);
    assert_eq!(ev.len(), 2, "{ev:?}");
    assert_eq!(ev[1]["outcome"], "aborted");
    assert!(
        ev[1]["reason"]
            .as_str()
            .unwrap()
            .starts_with("cannot record into"),
        "{}",
        ev[1]
    );
}

#[test]
fn sim_record_writes_a_dataset_that_head_fit_reads_and_the_head_then_gates_candy() {
    let dir = tempfile::tempdir().unwrap();
    let path = |n: &str| dir.path().join(n).to_string_lossy().into_owned();
    let run = |args: &[&str]| {
        let o = Command::new(BIN).args(args).output().unwrap();
        assert!(
            o.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        String::from_utf8_lossy(&o.stdout).into_owned()
    };
    run(&[
        "sim",
        "record",
        "tasks/candy.yaml",
        "--episodes",
        "8",
        "--seed",
        "100",
        "--sim-image",
        "8x8",
        "--lerobot",
        &path("ds"),
    ]);
    let report = run(&["head", "fit", &path("ds"), "-o", &path("head.safetensors")]);
    let held = report.lines().find(|l| l.starts_with("held-out")).unwrap();
    assert!(held.contains("accuracy"), "{report}");
    let task = std::fs::read_to_string("tasks/candy.yaml")
        .unwrap()
        .replace("defaults:\n", "defaults:\n  head: head.safetensors\n");
    std::fs::write(path("candy.yaml"), task).unwrap();
    for seed in 0..5 {
        let trace = path(&format!("t{seed}.jsonl"));
        run(&[
            "run",
            &path("candy.yaml"),
            "--sim-features",
            "--seed",
            &seed.to_string(),
            "-q",
            "--trace",
            &trace,
        ]);
        let ev = crate::common::events(trace.as_ref());
        assert!(
            ev.iter()
                .filter(|e| e["event"] == "inference")
                .all(|e| e["p_source"] == "head")
        );
        assert_eq!(ev.last().unwrap()["outcome"], "success");
        let early = ev
            .iter()
            .filter(|e| e["event"] == "truth" && e["what"] == "left_undone")
            .count();
        assert_eq!(early, 0, "seed {seed}");
    }
}

#[test]
fn on_a_robot_without_ground_truth_the_labels_come_from_the_transitions() {
    let dir = tempfile::tempdir().unwrap();
    let port = crate::common::free_port();
    let _robot = crate::common::python_robot(port, &["--hz", "1000", "--image", "3x24x32"]);
    let dataset = dir.path().join("ds");
    let trace = dir.path().join("t.jsonl");
    let o = engine(&[
        "run",
        "tasks/candy.yaml",
        "--vla",
        "sim",
        "--robot",
        "zenoh",
        "--sim-pace",
        PACE,
        "--connect",
        &format!("tcp/127.0.0.1:{port}"),
        "-q",
        "--record",
        dataset.to_str().unwrap(),
        "--trace",
        trace.to_str().unwrap(),
    ]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let script = format!(
        "import pyarrow.dataset as ds\nt = ds.dataset('{}/data', format='parquet').to_table()\n\
         assert set(t.column('subtask.label_source').to_pylist()) == {{'transition'}}\n\
         assert set(t.column('subtask.in_progress').to_pylist()) == {{1}}\nprint(t.num_rows)",
        dataset.display()
    );
    let rows: usize = python_script(&script).trim().parse().unwrap();
    let steps: u64 = crate::common::events(&trace)
        .iter()
        .filter(|e| e["event"] == "actions")
        .map(|e| e["steps"].as_u64().unwrap())
        .sum();
    assert_eq!(rows as u64, steps);
}

#[test]
fn on_a_robot_the_operators_answers_label_the_attempts_they_end() {
    // Every stage asks for confirmation; each is confirmed with `seqrun ctl`, so every episode's
    // labels come from the operator.
    let dir = tempfile::tempdir().unwrap();
    let task = crate::common::candy_with(dir.path(), "  confirm: operator");
    let port = crate::common::free_port();
    let engine_port = crate::common::free_port();
    let _robot = crate::common::python_robot(port, &["--hz", "1000", "--image", "3x24x32"]);
    let dataset = dir.path().join("ds");
    let trace = dir.path().join("t.jsonl");
    let mut child = Command::new(crate::common::BIN)
        .args([
            "run",
            &task,
            "--vla",
            "sim",
            "--robot",
            "zenoh",
            "--sim-pace",
            PACE,
        ])
        .args(["--connect", &format!("tcp/127.0.0.1:{port}")])
        .args(["--listen", &format!("tcp/127.0.0.1:{engine_port}"), "-q"])
        .arg("--record")
        .arg(&dataset)
        .arg("--trace")
        .arg(&trace)
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    for n in 1..=6 {
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
        while std::fs::read_to_string(&trace)
            .unwrap_or_default()
            .matches(r#""event":"confirmation""#)
            .count()
            < n
        {
            assert!(std::time::Instant::now() < deadline, "no confirmation {n}");
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        let out = Command::new(crate::common::BIN)
            .args(["ctl", "confirm", "--connect"])
            .arg(format!("tcp/127.0.0.1:{engine_port}"))
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let status = crate::common::wait_exit(&mut child, 60);
    assert_eq!(status.code(), Some(0));
    let script = format!(
        "import pyarrow.dataset as ds, pyarrow.parquet as pq, glob\n\
         t = ds.dataset('{d}/data', format='parquet').to_table()\n\
         assert set(t.column('subtask.label_source').to_pylist()) == {{'operator'}}\n\
         print(t.num_rows)",
        d = dataset.display()
    );
    python_script(&script);
}

#[test]
fn a_run_episode_carries_the_traces_stage_attempts_as_its_subtask_annotations() {
    // Any order (the order the scene allowed), retries through a recovery, and a parallel
    // region (two attempts at once): each a run recorded as one episode, its subtasks the
    // trace's attempts, frame for frame.
    for (task, sim) in [
        (
            "tasks/candy-any-order.yaml",
            &[
                "--seed",
                "4",
                "--sim-block-rate",
                "0.5",
                "--sim-block-s",
                "8",
            ][..],
        ),
        (
            "tasks/salad-recovery.yaml",
            &[
                "--seed",
                "5",
                "--sim-fail-rate",
                "0.3",
                "--sim-fail-on",
                "right_items",
            ][..],
        ),
        ("tasks/candy-dual.yaml", &[][..]),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let mut extra = vec!["--record-episodes", "run"];
        extra.extend_from_slice(sim);
        let (o, dataset) = record(task, dir.path(), &extra);
        assert_eq!(
            o.status.code(),
            Some(0),
            "{task}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let out = check_with(&dataset, &dir.path().join("t.jsonl"), &["--per-run"]);
        assert!(
            out.contains("lerobot_check: ok, 1 episode of"),
            "{task}: {out}"
        );
    }
}

#[test]
fn lerobot_doctor_finds_nothing_to_warn_about_in_either_kind_of_episode() {
    // The dataset-quality tool of the LeRobot ecosystem, as a lab would run it before training:
    // every section passes, `meta/stats.json` found and holding every feature.
    for mode in ["attempt", "run"] {
        let dir = tempfile::tempdir().unwrap();
        let (o, dataset) = record("tasks/candy.yaml", dir.path(), &["--record-episodes", mode]);
        assert_eq!(
            o.status.code(),
            Some(0),
            "{}",
            String::from_utf8_lossy(&o.stderr)
        );
        let doctor = Command::new("lerobot-doctor")
            .args(["check", "--json"])
            .arg(&dataset)
            .output()
            .expect("lerobot-doctor (installed by tests/run)");
        let report: serde_json::Value = serde_json::from_slice(&doctor.stdout)
            .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&doctor.stdout)));
        let not_passed: Vec<String> = report["checks"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|c| c["messages"].as_array().unwrap().iter())
            .filter(|m| m["severity"] != "PASS")
            .map(|m| m.to_string())
            .collect();
        assert!(not_passed.is_empty(), "{mode}: {not_passed:?}");
        assert_eq!(report["overall_severity"], "PASS", "{mode}");
        let messages = report.to_string();
        assert!(
            messages.contains("stats.json found and loaded for comparison"),
            "{mode}"
        );
        assert!(
            messages.contains("Normalization statistics available for actions"),
            "{mode}"
        );
    }
}
