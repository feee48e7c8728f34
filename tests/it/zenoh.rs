//! The engine across processes over zenoh, on loopback: against `seqrun sim serve`, against the
//! Python reference VLA peer, with malformed replies, an absent peer and an e-stop. Each test
//! starts its peers and stops them (a guard kills them, also when the test fails).

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::common::{BIN, PACE, engine, events, free_port, python_vla, sim_serve, start};

/// The trace without what legitimately differs between runs over the network and in process:
/// wall-clock fields (`*_ms`) and how `run_started` describes the peers.
fn redacted(trace: &Path) -> Vec<serde_json::Value> {
    events(trace)
        .into_iter()
        .map(|mut e| {
            let m = e.as_object_mut().unwrap();
            m.retain(|k, _| !k.ends_with("_ms"));
            if m["event"] == "run_started" {
                for k in ["vla", "robot", "seed", "sim"] {
                    m.remove(k);
                }
            }
            e
        })
        .collect()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn engine_against_sim_serve_matches_the_in_process_simulator() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let _serve = sim_serve(port, &["--seed", "5"]);
    let remote = dir.path().join("remote.jsonl");
    let o = engine(&[
        "run",
        "tasks/candy.yaml",
        "--connect",
        &format!("tcp/127.0.0.1:{port}"),
        "-q",
        "--trace",
        s(&remote),
    ]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let local = dir.path().join("local.jsonl");
    let o = engine(&[
        "run",
        "tasks/candy.yaml",
        "--seed",
        "5",
        "-q",
        "--trace",
        s(&local),
    ]);
    assert_eq!(o.status.code(), Some(0));
    let (r, l) = (redacted(&remote), redacted(&local));
    assert_eq!(r.len(), l.len());
    for (a, b) in r.iter().zip(&l) {
        assert_eq!(a, b);
    }
    // Ground truth crossed the wire too.
    assert!(r.iter().any(|e| e["event"] == "truth"));
    assert_eq!(events(&remote)[0]["vla"], "zenoh");
}

/// Runs `task` with the VLA at `port` and the simulated robot (paced); it must succeed. The
/// trace's events.
fn against_python_vla(dir: &Path, task: &str, port: u16) -> Vec<serde_json::Value> {
    let trace = dir.join("t.jsonl");
    let o = engine(&[
        "run",
        task,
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
        s(&trace),
    ]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    events(&trace)
}

fn python_vla_drives_candy(dtype: &str) {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let _vla = python_vla(port, &["--schedule", "0.9*5,0.1", "--dtype", dtype]);
    let ev = against_python_vla(dir.path(), "tasks/candy.yaml", port);
    crate::common::assert_candy_ends_on_the_sixth_reply(&ev);
    // Extra reply fields are kept.
    let first = ev.iter().find(|e| e["event"] == "inference").unwrap();
    assert_eq!(first["reply"]["policy_timing"]["infer_ms"], 0.0);
}

#[test]
fn python_vla_with_f4_actions_drives_candy() {
    python_vla_drives_candy("f4");
}

#[test]
fn python_vla_with_f8_actions_drives_candy() {
    python_vla_drives_candy("f8");
}

#[test]
fn malformed_replies_become_faults_naming_the_field_and_the_trace_closes() {
    let dir = tempfile::tempdir().unwrap();
    for (mode, field) in [
        ("garbage", "$"),
        ("nan", "actions"),
        ("shape", "actions.shape"),
        ("dtype", "actions.dtype"),
        ("p", "p"),
        ("missing-p", "p"),
    ] {
        let port = free_port();
        let _vla = python_vla(port, &["--malform", mode]);
        let trace = dir.path().join(format!("{mode}.jsonl"));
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
            "-q",
            "--trace",
            s(&trace),
        ]);
        assert_eq!(
            o.status.code(),
            Some(1),
            "{mode}: {}",
            String::from_utf8_lossy(&o.stdout)
        );
        let ev = events(&trace);
        let faults: Vec<&serde_json::Value> = ev.iter().filter(|e| e["event"] == "fault").collect();
        // Retried with backoff up to the limit (3 in a row), then the stage fails: abort.
        assert_eq!(faults.len(), 3, "{mode}");
        for f in &faults {
            assert_eq!(f["field"], field, "{f}");
            assert_eq!(f["kind"], "malformed");
        }
        assert!(
            !ev.iter().any(|e| e["event"] == "actions"),
            "a malformed chunk was executed"
        );
        let last = ev.last().unwrap();
        assert_eq!(
            (last["event"].as_str(), last["outcome"].as_str()),
            (Some("run_finished"), Some("aborted"))
        );
    }
}

#[test]
fn an_absent_peer_exits_3_within_the_connect_timeout() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let started = Instant::now();
    let o = engine(&[
        "run",
        "tasks/candy.yaml",
        "--connect",
        &format!("tcp/127.0.0.1:{port}"),
        "--connect-timeout",
        "1",
        "-q",
        "--trace",
        s(&dir.path().join("t.jsonl")),
    ]);
    assert_eq!(
        o.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        started.elapsed() < Duration::from_secs(10),
        "took {:?}",
        started.elapsed()
    );
    assert!(String::from_utf8_lossy(&o.stderr).contains(&format!("tcp/127.0.0.1:{port}")));
}

#[test]
fn a_peer_without_the_vla_queryable_exits_3() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let _serve = sim_serve(port, &["--prefix", "lab/aloha-2"]);
    let o = engine(&[
        "run",
        "tasks/candy.yaml",
        "--connect",
        &format!("tcp/127.0.0.1:{port}"),
        "--prefix",
        "lab/aloha-1",
        "--connect-timeout",
        "1",
        "-q",
        "--trace",
        s(&dir.path().join("t.jsonl")),
    ]);
    assert_eq!(o.status.code(), Some(3));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("no VLA server answers on `lab/aloha-1/vla/infer`"),
        "{err}"
    );
}

#[test]
fn an_estop_put_stops_the_run_without_going_home_and_events_are_live() {
    let dir = tempfile::tempdir().unwrap();
    let (serve_port, engine_port) = (free_port(), free_port());
    // A stall keeps the first stage running until the e-stop.
    let _serve = sim_serve(serve_port, &["--sim-stall", "gummies"]);
    let trace = dir.path().join("t.jsonl");
    let mut child = Command::new(BIN)
        .args([
            "run",
            "tasks/candy.yaml",
            "--connect",
            &format!("tcp/127.0.0.1:{serve_port}"),
            "--listen",
            &format!("tcp/127.0.0.1:{engine_port}"),
            "-q",
            "--trace",
            s(&trace),
        ])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let received = rt.block_on(async {
        let opts = seqrun::transport::peer::PeerOptions {
            connect: vec![format!("tcp/127.0.0.1:{engine_port}")],
            ..Default::default()
        };
        let session = seqrun::transport::peer::open(&opts).await.unwrap();
        let events = session.declare_subscriber("seqrun/events").await.unwrap();
        let mut received = Vec::new();
        // Watch the run go on for a while, then press the e-stop.
        let deadline = Instant::now() + Duration::from_secs(30);
        while received.len() < 20 {
            assert!(Instant::now() < deadline, "no live events");
            if let Ok(Ok(s)) =
                tokio::time::timeout(Duration::from_secs(1), events.recv_async()).await
            {
                received.push(s.payload().try_to_string().unwrap().into_owned());
            }
        }
        session.put("seqrun/estop", "test").await.unwrap();
        let deadline = Instant::now() + Duration::from_secs(10);
        while !received.last().unwrap().contains("run_finished") {
            assert!(
                Instant::now() < deadline,
                "no run_finished after the e-stop"
            );
            if let Ok(Ok(s)) =
                tokio::time::timeout(Duration::from_secs(1), events.recv_async()).await
            {
                received.push(s.payload().try_to_string().unwrap().into_owned());
            }
        }
        let _ = session.close().await;
        received
    });
    let status = crate::common::wait_exit(&mut child, 20);
    assert_eq!(status.code(), Some(1));
    let ev = events(&trace);
    let n = ev.len();
    assert_eq!(ev[n - 1]["event"], "run_finished");
    assert_eq!(ev[n - 1]["outcome"], "aborted");
    assert_eq!(ev[n - 1]["reason"], "estop");
    assert_eq!(ev[n - 2]["event"], "stop");
    assert_eq!(ev[n - 2]["reason"], "estop");
    assert!(
        !ev.iter().any(|e| e["event"] == "home"),
        "went home after an e-stop"
    );
    // Every live event is a line of the trace, in the same order.
    let lines: Vec<String> = std::fs::read_to_string(&trace)
        .unwrap()
        .lines()
        .map(str::to_owned)
        .collect();
    let start = lines
        .iter()
        .position(|l| *l == received[0])
        .expect("live event in the trace");
    assert_eq!(&lines[start..], &received[..]);
}

/// The first stage of candy alone, for runs that take real time.
fn gummies_only(dir: &Path) -> String {
    let text = std::fs::read_to_string("tasks/candy.yaml").unwrap();
    let cut = text.find("  - id: kinder").unwrap();
    let path = dir.join("gummies.yaml");
    std::fs::write(&path, &text[..cut]).unwrap();
    path.to_str().unwrap().to_owned()
}

fn executed_steps(ev: &[serde_json::Value]) -> u64 {
    ev.iter()
        .filter(|e| e["event"] == "actions")
        .map(|e| e["steps"].as_u64().unwrap())
        .sum()
}

fn first(ev: &[serde_json::Value], event: &str) -> serde_json::Value {
    ev.iter().find(|e| e["event"] == event).unwrap().clone()
}

#[test]
fn beside_a_real_vla_the_simulated_robot_acts_at_the_control_rate_in_real_time() {
    let dir = tempfile::tempdir().unwrap();
    let task = gummies_only(dir.path());
    let port = free_port();
    // Three chunks, then p = 0.1: the stage executes 75 actions, 1.5 s at 50 Hz.
    let _vla = python_vla(port, &["--schedule", "0.9*3,0.1"]);
    let trace = dir.path().join("t.jsonl");
    let o = engine(&[
        "run",
        &task,
        "--vla",
        "zenoh",
        "--robot",
        "sim",
        "--connect",
        &format!("tcp/127.0.0.1:{port}"),
        "-q",
        "--trace",
        s(&trace),
    ]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let ev = events(&trace);
    assert_eq!(ev[0]["sim"]["pace"], "realtime");
    assert_eq!(executed_steps(&ev), 75);
    let stage = first(&ev, "transition")["duration_ms"].as_f64().unwrap();
    assert!(stage >= 1500.0, "75 actions at 50 Hz took {stage} ms");
    let home = first(&ev, "home")["duration_ms"].as_f64().unwrap();
    assert!(home >= 1500.0, "homing took {home} ms");
    // The summary tells the same time.
    let out = String::from_utf8_lossy(&o.stdout);
    let row = out.lines().find(|l| l.contains("gummies")).unwrap();
    let secs: f64 = row.split('┆').nth(5).unwrap().trim().parse().unwrap();
    assert!(secs >= 1.5, "{row}");
}

#[test]
fn sim_serve_paces_its_robot_and_model_and_keeps_the_replies_of_the_in_process_simulator() {
    let dir = tempfile::tempdir().unwrap();
    let task = gummies_only(dir.path());
    let port = free_port();
    let serve = {
        let mut c = std::process::Command::new(BIN);
        c.args(["sim", "serve", &task, "--seed", "2", "--sim-pace", "4x"])
            .args(["--listen", &format!("tcp/127.0.0.1:{port}")]);
        start(c, "seqrun sim serve", "serving the simulated VLA and robot")
    };
    let remote = dir.path().join("remote.jsonl");
    let o = engine(&[
        "run",
        &task,
        "--connect",
        &format!("tcp/127.0.0.1:{port}"),
        "-q",
        "--trace",
        s(&remote),
    ]);
    drop(serve);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let local = dir.path().join("local.jsonl");
    let o = engine(&["run", &task, "--seed", "2", "-q", "--trace", s(&local)]);
    assert_eq!(o.status.code(), Some(0));
    assert_eq!(redacted(&remote), redacted(&local));
    // On virtual time the stage took D; served at 4x it takes at least D / 4 on the wall clock.
    let (r, l) = (events(&remote), events(&local));
    let virtual_ms = first(&l, "transition")["duration_ms"].as_f64().unwrap();
    let wall_ms = first(&r, "transition")["duration_ms"].as_f64().unwrap();
    assert!(virtual_ms > 2000.0, "{virtual_ms}");
    assert!(
        wall_ms >= virtual_ms / 4.0,
        "{wall_ms} ms on the wall, {virtual_ms} ms simulated"
    );
    let home = first(&r, "home")["duration_ms"].as_f64().unwrap();
    assert!(home >= 1500.0 / 4.0, "homing took {home} ms");
}

/// Runs `task` against `seqrun sim serve` of it (with `sim` options) over zenoh; the exit code
/// must be `code`. The run's trace.
fn served_run(task: &str, sim: &[&str], code: i32) -> Vec<serde_json::Value> {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let _serve = crate::common::sim_serve_task(task, port, sim);
    let trace = dir.path().join("t.jsonl");
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let o = engine(&[
        "run",
        task,
        "--connect",
        &endpoint,
        "-q",
        "--trace",
        s(&trace),
    ]);
    assert_eq!(
        o.status.code(),
        Some(code),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    events(&trace)
}

#[test]
fn named_outputs_cross_the_wire_and_an_any_order_group_chooses_by_them() {
    let ev = served_run(
        "tasks/candy-any-order.yaml",
        &["--seed", "1", "--sim-block-rate", "0.5"],
        0,
    );
    let picks: Vec<&serde_json::Value> = ev
        .iter()
        .filter(|e| e["event"] == "decision" && e["rule"] == "sweets.select")
        .collect();
    assert_eq!(picks.len(), 6);
    // After the first pick, each one read the scores the served VLA sent in `outputs`.
    for p in &picks[1..] {
        let scores = p["values"]["scores"].as_object().unwrap();
        assert!(scores.values().all(|v| v.is_f64()), "{p}");
        assert_ne!(p["values"]["by"], "missing", "{p}");
    }
    let replied = ev
        .iter()
        .filter(|e| e["event"] == "inference" && e["outputs"].is_object())
        .count();
    assert!(replied > 0);
}

#[test]
fn the_python_vla_sends_named_outputs_that_a_rule_reads() {
    // The Python stand-in says `missing` is high on every reply: salad-recovery's check goes
    // back over the right-arm items once, then its `max: 1` is used up.
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let _vla = python_vla(
        port,
        &["--schedule", "0.9*2,0.1", "--outputs", "missing=0.9"],
    );
    let ev = against_python_vla(dir.path(), "tasks/salad-recovery.yaml", port);
    let checks: Vec<&serde_json::Value> = ev
        .iter()
        .filter(|e| e["event"] == "decision" && e["rule"] == "check.next[0]")
        .collect();
    assert_eq!(checks.len(), 2);
    assert_eq!(checks[0]["values"]["missing"], 0.9);
    assert_eq!(checks[0]["to"], "right_items/meatball");
    assert_eq!(checks[1]["exhausted"], true);
}

#[test]
fn over_zenoh_a_slip_of_the_right_arm_fails_only_the_right_branch() {
    // The served simulator's robot names the slipping arm's dimensions in its error reply.
    let slips = [
        "--seed",
        "2",
        "--sim-fail-rate",
        "0.05",
        "--sim-fail-on",
        "snickers",
    ];
    let ev = served_run("tasks/candy-dual.yaml", &slips, 1);
    let faults: Vec<(&str, &str)> = ev
        .iter()
        .filter(|e| e["event"] == "fault")
        .map(|e| (e["branch"].as_str().unwrap(), e["kind"].as_str().unwrap()))
        .collect();
    assert_eq!(faults, [("right", "dropped")]);
    let join = ev.iter().find(|e| e["event"] == "join").unwrap();
    assert_eq!(join["failed"], serde_json::json!(["right"]));
    assert_eq!(join["halted"], serde_json::json!(["left"]));
}

/// Runs `task` with `--clock steps` against a fresh `seqrun sim serve` of it (seed 3): the
/// trace, without what the peer's own wall clock stamps (the served simulator's `truth` times)
/// and the measured latencies.
fn stepped_run(task: &str) -> Vec<serde_json::Value> {
    stepped_run_with(task, &[])
}

/// [`stepped_run`] with more options for the engine.
fn stepped_run_with(task: &str, options: &[&str]) -> Vec<serde_json::Value> {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    // The served simulator as fast as it is asked: the engine's clock counts rows anyway.
    let mut serve = Command::new(BIN);
    serve.args(["sim", "serve", task, "--sim-pace", "virtual", "--seed", "3"]);
    serve.args(["--listen", &format!("tcp/127.0.0.1:{port}")]);
    let _serve = start(serve, "seqrun sim serve", "serving the simulated");
    let trace = dir.path().join("t.jsonl");
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut args = vec![
        "run",
        task,
        "--connect",
        &endpoint,
        "--clock",
        "steps",
        "-q",
        "--trace",
        s(&trace),
    ];
    args.extend_from_slice(options);
    let o = engine(&args);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    events(&trace)
        .into_iter()
        .map(|mut e| {
            let m = e.as_object_mut().unwrap();
            m.remove("latency_ms");
            if m["event"] == "truth" {
                m.remove("t_ms");
            }
            e
        })
        .collect()
}

#[test]
fn on_the_steps_clock_a_parallel_region_over_zenoh_is_the_same_run_every_time() {
    // On the wall clock what each arm does while the other waits for its reply depends on how
    // long the replies take; counted in executed rows, it does not.
    let (a, b) = (
        stepped_run("tasks/candy-dual.yaml"),
        stepped_run("tasks/candy-dual.yaml"),
    );
    assert_eq!(a.len(), b.len());
    assert_eq!(a, b);
    assert_eq!(a[0]["clock"], "steps");
    // Every time is a whole number of control periods (20 ms at the default 50 Hz).
    for e in &a {
        if let Some(t) = e["t_ms"].as_f64() {
            assert_eq!(t % 20.0, 0.0, "{e}");
        }
    }
    let both = a
        .iter()
        .filter(|e| e["event"] == "stage_started")
        .filter(|e| e["t_ms"] == 0.0)
        .count();
    assert_eq!(both, 2, "both branches start at once");
}

#[test]
fn on_the_steps_clock_a_pipelined_region_is_the_same_run_every_time() {
    // The requests share one lane: a pipelined branch's reply comes before its next row, so
    // it asks at every row, and the rows between replies no longer follow the wall clock.
    let dir = tempfile::tempdir().unwrap();
    let task = crate::common::candy_dual_pipelined(dir.path());
    let (a, b) = (stepped_run(&task), stepped_run(&task));
    assert_eq!(a.len(), b.len());
    assert_eq!(a, b);
    let asked = a.iter().filter(|e| e["event"] == "inference").count();
    let moved: u64 = a
        .iter()
        .filter(|e| e["event"] == "actions")
        .map(|e| e["steps"].as_u64().unwrap())
        .sum();
    // About one reply per executed row (each attempt's last reply moves nothing).
    assert!(asked as u64 >= moved, "{asked} replies for {moved} rows");
}

#[test]
fn on_the_steps_clock_a_run_lasts_its_executed_rows_and_nothing_else() {
    // At 25 Hz (`--record-fps`, the robot's control rate) a row takes 40 ms.
    let ev = stepped_run_with("tasks/candy.yaml", &["--record-fps", "25"]);
    let rows: u64 = ev
        .iter()
        .filter(|e| e["event"] == "actions")
        .map(|e| e["steps"].as_u64().unwrap())
        .sum();
    let end = ev.last().unwrap();
    assert_eq!(end["event"], "run_finished");
    assert_eq!(end["outcome"], "success");
    // The replies and the homings took no time; each row one period.
    assert_eq!(end["t_ms"].as_f64().unwrap(), rows as f64 * 40.0);
    assert!(
        ev.iter()
            .filter(|e| e["event"] == "home")
            .all(|e| e["duration_ms"] == 0.0)
    );
}

#[test]
fn the_steps_clock_needs_a_robot_driver() {
    let o = engine(&["run", "tasks/candy.yaml", "--clock", "steps", "-q"]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--clock steps") && err.contains("--robot zenoh"),
        "{err}"
    );
}
