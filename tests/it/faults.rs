//! The fault matrix, with real processes on loopback: peers absent, killed, slow or restarted,
//! signals, and the engine itself killed. Every case ends with the robot stopped and a trace
//! whose every line is whole.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::common::*;

fn kinds(ev: &[serde_json::Value], event: &str) -> Vec<serde_json::Value> {
    ev.iter().filter(|e| e["event"] == event).cloned().collect()
}

#[test]
fn vla_absent_at_start_exits_3_and_closes_the_trace() {
    let dir = tempfile::tempdir().unwrap();
    let trace = dir.path().join("t.jsonl");
    let port = free_port();
    let started = Instant::now();
    let o = engine(&[
        "run",
        "tasks/candy.yaml",
        "--vla",
        "zenoh",
        "--robot",
        "sim",
        "--sim-pace",
        PACE,
        "--connect",
        &format!("tcp/127.0.0.1:{port}"),
        "--connect-timeout",
        "1",
        "-q",
        "--trace",
        trace.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(3));
    assert!(started.elapsed() < Duration::from_secs(10));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("cannot open a zenoh session"), "{err}");
    let ev = events(&trace);
    assert_eq!(ev.len(), 2);
    assert_eq!(ev[0]["event"], "run_started");
    assert_eq!(ev[1]["outcome"], "aborted");
    assert!(ev[1]["reason"].as_str().unwrap().starts_with("unreachable"));
}

#[test]
fn robot_driver_absent_exits_3() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    // A VLA server answers, but nobody drives a robot.
    let _vla = python_vla(port, &[]);
    let o = engine(&[
        "run",
        "tasks/candy.yaml",
        "--connect",
        &format!("tcp/127.0.0.1:{port}"),
        "--connect-timeout",
        "1",
        "-q",
        "--trace",
        dir.path().join("t.jsonl").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(3));
    assert!(
        String::from_utf8_lossy(&o.stderr)
            .contains("no robot driver answers on `seqrun/robot/observe`")
    );
}

/// Starts a run against a Python VLA whose stages last long, and kills the VLA mid-stage.
fn kill_vla_mid_stage(restart: bool) -> (i32, Vec<serde_json::Value>) {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let task = candy_with(
        dir.path(),
        "  faults: {max_consecutive: 12, backoff_s: 0.1, backoff_max_s: 0.5, reply_timeout_s: 1}",
    );
    let schedule = ["--schedule", "0.95*30,0.05", "--delay", "0.01"];
    let vla = python_vla(port, &schedule);
    let trace = dir.path().join("t.jsonl");
    let mut child = Command::new(BIN)
        .args([
            "run",
            &task,
            "--vla",
            "zenoh",
            "--robot",
            "sim",
            "--sim-pace",
            PACE,
            "--connect",
            &format!("tcp/127.0.0.1:{port}"),
            "-q",
            "--trace",
            trace.to_str().unwrap(),
        ])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    wait_lines(&trace, 30);
    drop(vla); // kill -9
    let _again = restart.then(|| {
        std::thread::sleep(Duration::from_millis(800));
        python_vla(port, &schedule)
    });
    let status = wait_exit(&mut child, 60);
    assert!(valid_jsonl(&trace));
    (status.code().unwrap(), events(&trace))
}

#[test]
fn vla_killed_mid_stage_and_back_within_the_limit_resumes_the_stage() {
    let (code, ev) = kill_vla_mid_stage(true);
    assert_eq!(code, 0, "{:?}", ev.last());
    let faults = kinds(&ev, "fault");
    assert!(!faults.is_empty(), "the kill was not noticed");
    // The robot was stopped at the first fault, and the faulted stage went on afterwards.
    let i = ev.iter().position(|e| e["event"] == "fault").unwrap();
    assert_eq!(ev[i + 1]["event"], "stop");
    let stage = ev[i]["stage"].clone();
    let resumed = ev[i..].iter().find(|e| e["event"] == "inference").unwrap();
    assert_eq!(resumed["stage"], stage);
    assert_eq!(ev.last().unwrap()["outcome"], "success");
}

#[test]
fn vla_killed_and_gone_aborts_at_home_with_exit_1() {
    let (code, ev) = kill_vla_mid_stage(false);
    assert_eq!(code, 1);
    assert_eq!(kinds(&ev, "fault").len(), 12);
    let n = ev.len();
    assert_eq!(ev[n - 1]["outcome"], "aborted");
    assert_eq!(ev[n - 2]["event"], "home");
}

#[test]
fn a_slow_vla_times_out_and_its_late_replies_are_ignored_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let task = candy_with(
        dir.path(),
        "  faults: {max_consecutive: 4, backoff_s: 0.6, backoff_max_s: 0.6, reply_timeout_s: 0.3}",
    );
    let _vla = python_vla(port, &["--delay", "0.8"]);
    let trace = dir.path().join("t.jsonl");
    let o = engine(&[
        "run",
        &task,
        "--vla",
        "zenoh",
        "--robot",
        "sim",
        "--sim-pace",
        PACE,
        "--connect",
        &format!("tcp/127.0.0.1:{port}"),
        "-q",
        "--trace",
        trace.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    let ev = events(&trace);
    let faults = kinds(&ev, "fault");
    assert_eq!(faults.len(), 4);
    assert!(faults.iter().all(|f| f["kind"] == "timeout"), "{faults:?}");
    assert!(
        !kinds(&ev, "late_reply").is_empty(),
        "no late reply was counted"
    );
    assert!(kinds(&ev, "actions").is_empty());
}

#[test]
fn robot_driver_killed_mid_run_aborts_and_closes_the_trace() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let robot = python_robot(port, &["--hz", "200", "--image", "3x8x8"]);
    let trace = dir.path().join("t.jsonl");
    let mut child = Command::new(BIN)
        .args([
            "run",
            "tasks/candy.yaml",
            "--vla",
            "sim",
            "--sim-pace",
            PACE,
            "--robot",
            "zenoh",
            "--connect",
            &format!("tcp/127.0.0.1:{port}"),
            "--request-timeout",
            "1",
            "-q",
            "--trace",
            trace.to_str().unwrap(),
        ])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    wait_lines(&trace, 12);
    drop(robot);
    let status = wait_exit(&mut child, 30);
    assert_eq!(status.code(), Some(1));
    assert!(valid_jsonl(&trace));
    let ev = events(&trace);
    let robot_faults: Vec<_> = kinds(&ev, "fault")
        .into_iter()
        .filter(|f| f["source"] == "robot")
        .collect();
    assert!(!robot_faults.is_empty());
    let last = ev.last().unwrap();
    assert_eq!(
        (last["event"].as_str(), last["outcome"].as_str()),
        (Some("run_finished"), Some("aborted"))
    );
}

/// A simulator run that lasts until it is stopped from outside.
fn endless(dir: &std::path::Path) -> (std::process::Child, std::path::PathBuf) {
    let task = dir.join("long.yaml");
    let text = std::fs::read_to_string("tests/tasks/stress.yaml")
        .unwrap()
        .replace("timeout_s: 10", "timeout_s: 1000000");
    std::fs::write(&task, text).unwrap();
    let trace = dir.join("t.jsonl");
    let child = Command::new(BIN)
        .args([
            task.to_str().unwrap(),
            "-q",
            "--sim-stall",
            "reach",
            "--trace",
            trace.to_str().unwrap(),
        ])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    (child, trace)
}

#[test]
fn sigint_and_sigterm_stop_home_and_exit_130_and_143() {
    let dir = tempfile::tempdir().unwrap();
    for (signal, name, code) in [("-INT", "SIGINT", 130), ("-TERM", "SIGTERM", 143)] {
        let sub = dir.path().join(name);
        std::fs::create_dir(&sub).unwrap();
        let (mut child, trace) = endless(&sub);
        wait_lines(&trace, 50);
        let kill = Command::new("kill")
            .args([signal, &child.id().to_string()])
            .status();
        assert!(kill.unwrap().success());
        assert_eq!(wait_exit(&mut child, 20).code(), Some(code));
        let ev = events(&trace);
        let n = ev.len();
        assert_eq!(
            (ev[n - 1]["outcome"].as_str(), ev[n - 1]["reason"].as_str()),
            (Some("interrupted"), Some(name))
        );
        assert_eq!(ev[n - 2]["event"], "home");
    }
}

#[test]
fn kill_9_of_the_engine_leaves_only_whole_lines() {
    let dir = tempfile::tempdir().unwrap();
    for wait in [200, 400, 1000] {
        let sub = dir.path().join(wait.to_string());
        std::fs::create_dir(&sub).unwrap();
        let (mut child, trace) = endless(&sub);
        wait_lines(&trace, wait);
        child.kill().unwrap();
        let _ = child.wait();
        assert!(valid_jsonl(&trace), "a torn line after kill -9");
    }
}
