//! `--vla openpi`: openpi's websocket policy protocol against a server built on the real
//! `openpi-client` package (`examples/openpi_policy_server.py`), and how its faults end.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use crate::common::{PACE, Peer, candy_with, engine, events, free_port, python, start};

fn server(port: u16, extra: &[&str]) -> Peer {
    let mut cmd = Command::new(python());
    cmd.args([
        "examples/openpi_policy_server.py",
        "--port",
        &port.to_string(),
    ])
    .args(extra);
    start(
        cmd,
        "examples/openpi_policy_server.py",
        "openpi_policy_server: serving",
    )
}

/// `seqrun run TASK --vla openpi` against the server at `port`, the robot simulated.
fn run_openpi(task: &str, port: u16, trace: &Path, extra: &[&str]) -> std::process::Output {
    let url = format!("ws://127.0.0.1:{port}");
    let mut args = vec![
        "run",
        task,
        "--vla",
        "openpi",
        "--vla-url",
        &url,
        "--robot",
        "sim",
        "--sim-pace",
        PACE,
        "-q",
        "--trace",
        trace.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    engine(&args)
}

fn faults(ev: &[serde_json::Value]) -> Vec<(String, String)> {
    ev.iter()
        .filter(|e| e["event"] == "fault")
        .map(|e| {
            (
                e["kind"].as_str().unwrap().to_owned(),
                e["message"].as_str().unwrap().to_owned(),
            )
        })
        .collect()
}

#[test]
fn candy_runs_against_an_openpi_server_with_transitions_at_its_low_p() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let _s = server(port, &["--schedule", "0.9*5,0.1"]);
    let trace = dir.path().join("t.jsonl");
    let o = run_openpi("tasks/candy.yaml", port, &trace, &[]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let ev = events(&trace);
    let started = &ev[0];
    assert_eq!(started["vla"], format!("openpi ws://127.0.0.1:{port}"));
    // The metadata frame, as the server sent it.
    assert_eq!(started["vla_metadata"]["policy"], "scripted");
    assert_eq!(started["vla_metadata"]["action_horizon"], 50);
    crate::common::assert_candy_ends_on_the_sixth_reply(&ev);
    for e in ev.iter().filter(|e| e["event"] == "inference") {
        // openpi's timing fields are kept.
        assert!(e["reply"]["policy_timing"]["infer_ms"].is_f64(), "{e}");
        assert!(e["reply"]["server_timing"]["infer_ms"].is_f64(), "{e}");
    }
    assert!(faults(&ev).is_empty());
}

#[test]
fn pipelined_inference_and_several_clients_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let _s = server(port, &["--schedule", "0.9*5,0.1", "--delay", "0.01"]);
    let task = candy_with(dir.path(), "  inference: pipelined");
    let traces: Vec<_> = (0..2)
        .map(|k| dir.path().join(format!("t{k}.jsonl")))
        .collect();
    // Two engines on one server at the same time, as openpi serves several clients.
    let handles: Vec<_> = traces
        .iter()
        .map(|t| {
            let (task, t) = (task.clone(), t.clone());
            std::thread::spawn(move || run_openpi(&task, port, &t, &[]))
        })
        .collect();
    for (h, t) in handles.into_iter().zip(&traces) {
        let o = h.join().unwrap();
        assert_eq!(
            o.status.code(),
            Some(0),
            "{}",
            String::from_utf8_lossy(&o.stderr)
        );
        let ev = events(t);
        assert_eq!(
            ev.iter().filter(|e| e["event"] == "transition").count(),
            6,
            "{}",
            t.display()
        );
        assert_eq!(ev.last().unwrap()["outcome"], "success");
    }
}

#[test]
fn an_api_key_is_sent_and_a_wrong_one_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let _s = server(port, &["--api-key", "s3cret"]);
    let trace = dir.path().join("ok.jsonl");
    let o = run_openpi(
        "tasks/candy.yaml",
        port,
        &trace,
        &["--vla-api-key", "s3cret"],
    );
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let trace = dir.path().join("refused.jsonl");
    let o = run_openpi(
        "tasks/candy.yaml",
        port,
        &trace,
        &["--vla-api-key", "wrong", "--connect-timeout", "2"],
    );
    assert_eq!(o.status.code(), Some(3));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--vla-api-key"), "{err}");
    // Even a run that never started leaves a complete trace.
    let ev = events(&trace);
    assert_eq!(ev.last().unwrap()["outcome"], "aborted");
}

#[test]
fn a_traceback_is_a_fault_with_its_text_and_the_engine_reconnects() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let _s = server(port, &["--fail-on", "kinder"]);
    let trace = dir.path().join("t.jsonl");
    let o = run_openpi("tasks/candy.yaml", port, &trace, &[]);
    assert_eq!(
        o.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let ev = events(&trace);
    let f = faults(&ev);
    // Three faults in a row (the default limit), each the server's traceback: after each the
    // server closed the connection, so each came over a new one.
    assert_eq!(f.len(), 3, "{f:?}");
    for (kind, message) in &f {
        assert_eq!(kind, "error_reply");
        assert!(
            message.contains("Traceback") && message.contains("RuntimeError"),
            "{message}"
        );
    }
    let last = ev.last().unwrap();
    assert_eq!(last["outcome"], "aborted");
    assert_eq!(last["reason"], "failure in kinder#1");
}

/// A misbehaving server: the run ends within its bounds, the trace says why.
fn misbehaving(mode: &str, args: &[&str]) -> (Option<i32>, Vec<serde_json::Value>, Duration) {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let _s = server(port, &["--misbehave", mode]);
    let trace = dir.path().join("t.jsonl");
    let t0 = Instant::now();
    let o = run_openpi("tasks/candy.yaml", port, &trace, args);
    (o.status.code(), events(&trace), t0.elapsed())
}

#[test]
fn a_server_that_never_sends_its_metadata_exits_3_within_the_connect_timeout() {
    let (code, ev, took) = misbehaving("no-metadata", &["--connect-timeout", "2"]);
    assert_eq!(code, Some(3));
    assert!(took < Duration::from_secs(15), "{took:?}");
    let last = ev.last().unwrap();
    assert!(
        last["reason"].as_str().unwrap().contains("metadata"),
        "{last}"
    );
}

#[test]
fn a_frame_that_is_not_msgpack_is_a_malformed_reply() {
    let (code, ev, _) = misbehaving("garbage", &[]);
    assert_eq!(code, Some(1));
    let f = faults(&ev);
    assert_eq!(f.len(), 3, "{f:?}");
    assert!(f.iter().all(|(k, _)| k == "malformed"), "{f:?}");
    assert_eq!(ev.last().unwrap()["outcome"], "aborted");
}

#[test]
fn a_connection_closed_in_the_middle_of_a_reply_is_a_fault_not_a_hang() {
    let (code, ev, took) = misbehaving("close-mid-reply", &[]);
    assert_eq!(code, Some(1));
    assert!(took < Duration::from_secs(30), "{took:?}");
    let f = faults(&ev);
    assert_eq!(f.len(), 3, "{f:?}");
    assert!(f.iter().all(|(k, _)| k == "disconnected"), "{f:?}");
}

#[test]
fn a_reply_that_echoes_another_requests_id_is_refused_and_the_run_goes_on() {
    // The server answers its third request with another request's id.
    let (code, ev, _) = misbehaving("wrong-id", &["--prefix", "lab/r1"]);
    assert_eq!(code, Some(0), "{:?}", ev.last());
    let wrong: Vec<_> = ev
        .iter()
        .filter(|e| e["event"] == "fault")
        .inspect(|e| {
            assert_eq!(e["kind"], "wrong_reply", "{e}");
            assert_eq!(e["field"], "request_id", "{e}");
        })
        .collect();
    assert_eq!(wrong.len(), 1, "{wrong:?}");
    // Every reply taken answers the request it was sent for: its id is the engine's own and
    // none is taken twice; a refused reply's request is not among them.
    let taken: Vec<&str> = ev
        .iter()
        .filter(|e| e["event"] == "inference")
        .map(|e| e["reply"]["request_id"].as_str().expect("echoed"))
        .collect();
    let unique: std::collections::BTreeSet<_> = taken.iter().collect();
    assert_eq!(unique.len(), taken.len(), "a request answered twice");
    assert!(
        taken.iter().all(|id| id.starts_with("lab/r1:")),
        "{taken:?}"
    );
    for f in &wrong {
        let m = f["message"].as_str().unwrap();
        let refused = m
            .split(", not ")
            .nth(1)
            .unwrap()
            .trim_end_matches(": refused");
        assert!(!taken.contains(&refused), "{m}");
    }
    // Each refusal cost one request: the ids are numbered without a gap.
    let mut numbers: Vec<u64> = taken
        .iter()
        .map(|id| id.rsplit(':').next().unwrap().parse().unwrap())
        .collect();
    numbers.sort_unstable();
    assert_eq!(
        numbers.len() + wrong.len(),
        *numbers.last().unwrap() as usize
    );
}

#[test]
fn an_absent_server_exits_3_within_the_connect_timeout() {
    let dir = tempfile::tempdir().unwrap();
    let trace = dir.path().join("t.jsonl");
    let t0 = Instant::now();
    let o = run_openpi(
        "tasks/candy.yaml",
        free_port(),
        &trace,
        &["--connect-timeout", "1"],
    );
    assert_eq!(o.status.code(), Some(3));
    assert!(t0.elapsed() < Duration::from_secs(10));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("no openpi server answers"), "{err}");
    // --vla openpi without a URL is invalid input.
    let o = engine(&["run", "tasks/candy.yaml", "--vla", "openpi", "-q"]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn hwc_cameras_reach_the_server_chw_as_openpis_aloha_example_sends_them() {
    // The server raises (a traceback, a fault) on anything but uint8 CHW images.
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let _s = server(port, &["--schedule", "0.9,0.1"]);
    let trace = dir.path().join("t.jsonl");
    let o = run_openpi(
        "tasks/candy.yaml",
        port,
        &trace,
        &["--sim-layout", "hwc", "--sim-image", "48x64"],
    );
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(faults(&events(&trace)).is_empty());
}
