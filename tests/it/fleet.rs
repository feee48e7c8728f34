//! A fleet on loopback, with real processes: engines on their own prefixes behind one zenoh
//! router (`seqrun router`), the VLA on a Ray Serve deployment of replicas
//! (`examples/fleet/serve_vla.py`, openpi's protocol), `seqrun fleet status` watching them,
//! and the router's access-control list keeping each robot to its own keys.

use std::io::{BufRead, BufReader};
use std::os::unix::process::CommandExt;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use crate::common::*;

/// `seqrun router` on `port`, with `extra` arguments (a config with access control).
fn router(port: u16, extra: &[&str]) -> Peer {
    let mut cmd = Command::new(BIN);
    cmd.args(["router", "--listen", &format!("tcp/127.0.0.1:{port}")])
        .args(extra);
    start(cmd, "seqrun router", "seqrun router:")
}

/// The Ray Serve deployment, in a process group of its own (Ray's processes go with it).
struct Serve {
    child: Child,
    /// The process ids of its model replicas.
    replicas: Vec<u32>,
}

impl Drop for Serve {
    fn drop(&mut self) {
        let group = format!("-{}", self.child.id());
        let _ = Command::new("kill").args(["-TERM", "--", &group]).status();
        let deadline = Instant::now() + Duration::from_secs(20);
        while Instant::now() < deadline && matches!(self.child.try_wait(), Ok(None)) {
            std::thread::sleep(Duration::from_millis(100));
        }
        let _ = Command::new("kill")
            .args(["-KILL", "--", &group])
            .stderr(Stdio::null())
            .status();
        let _ = self.child.wait();
    }
}

fn serve_vla(port: u16, replicas: usize, extra: &[&str]) -> Serve {
    let py = python();
    let ok = Command::new(&py)
        .args(["-c", "import ray.serve, fastapi, openpi_client"])
        .status()
        .is_ok_and(|s| s.success());
    assert!(ok, "{py} lacks ray[serve]: `bash tests/run` installs it");
    let mut child = Command::new(py)
        .args(["examples/fleet/serve_vla.py", "--port", &port.to_string()])
        .args(["--replicas", &replicas.to_string()])
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .process_group(0)
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let mut serve = Serve {
        child,
        replicas: Vec::new(),
    };
    // Ray starts in a few seconds on an idle machine, slower beside a build.
    let deadline = Instant::now() + Duration::from_secs(240);
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(line) if line.contains("serving on") => break,
            Ok(line) => {
                if let Some(pid) = line.strip_prefix("serve_vla: replica ") {
                    serve.replicas.push(pid.trim().parse().unwrap());
                }
            }
            Err(_) => panic!("serve_vla.py did not come up"),
        }
    }
    assert_eq!(serve.replicas.len(), replicas, "{:?}", serve.replicas);
    serve
}

/// An engine of the fleet: `task` on the simulated robot, the VLA over openpi's protocol.
fn engine(task: &str, robot: &str, router: u16, vla: u16, trace: &std::path::Path) -> Peer {
    let child = Command::new(BIN)
        .args(["run", task, "--vla", "openpi", "--robot", "sim"])
        .args(["--vla-url", &format!("ws://127.0.0.1:{vla}")])
        .args(["--connect", &format!("tcp/127.0.0.1:{router}")])
        .args([
            "--zenoh-mode",
            "client",
            "--prefix",
            &format!("lab/{robot}"),
        ])
        .args(["--sim-pace", PACE, "-q", "--trace"])
        .arg(trace)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    Peer {
        child,
        name: format!("engine {robot}"),
    }
}

/// `fleet status --json` asked again until its rows satisfy `ready`, for at most a minute: an
/// engine's status reaches a watcher that has just joined within its 2 s wait on an idle
/// machine, not always on a loaded one.
fn fleet_rows_until(
    router: u16,
    extra: &[&str],
    what: &str,
    ready: impl Fn(&[serde_json::Value]) -> bool,
) -> Vec<serde_json::Value> {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let rows = fleet_status_with(router, extra);
        if ready(&rows) {
            return rows;
        }
        assert!(
            Instant::now() < deadline,
            "the fleet never showed {what}: {rows:?}"
        );
        std::thread::sleep(Duration::from_millis(300));
    }
}

fn fleet_status_with(router: u16, extra: &[&str]) -> Vec<serde_json::Value> {
    let out = Command::new(BIN)
        .args([
            "fleet", "status", "--json", "--prefix", "lab", "--wait", "2",
        ])
        .args(["--connect", &format!("tcp/127.0.0.1:{router}")])
        .args(extra)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn four_engines_on_two_ray_serve_replicas_finish_when_one_replica_is_killed() {
    let dir = tempfile::tempdir().unwrap();
    let (rport, vport) = (free_port(), free_port());
    let _router = router(rport, &[]);
    // The kill below lands while a replica holds a batch, at a moment the test controls: once
    // `stall` exists, the first replica to start a batch writes its process id to `stall.held`
    // and never finishes that batch (serve_vla.py --stall-file).
    let stall = dir.path().join("stall");
    let serve = serve_vla(vport, 2, &["--stall-file", stall.to_str().unwrap()]);
    let traces: Vec<_> = (1..=4)
        .map(|k| dir.path().join(format!("r{k}.jsonl")))
        .collect();
    // Pipelined: every engine has a request in flight all the time, so that the replica
    // killed below holds some. Six faults in a row (backoff doubling from 0.2 s to 2 s: 5 s)
    // is what a lab sharing a server allows: longer than Serve's router takes to stop sending
    // to a dead replica.
    let task = candy_with(
        dir.path(),
        "  inference: pipelined\n  faults: {max_consecutive: 6}",
    );
    let mut engines: Vec<Peer> = traces
        .iter()
        .enumerate()
        .map(|(k, t)| engine(&task, &format!("r{}", k + 1), rport, vport, t))
        .collect();

    // Every engine is on the network, found from its status and its events.
    let rows = fleet_rows_until(rport, &[], "four running engines", |rows| {
        rows.iter()
            .filter(|r| r["stage"]["index"].as_u64().is_some())
            .count()
            == 4
    });
    let names: Vec<&str> = rows.iter().map(|r| r["prefix"].as_str().unwrap()).collect();
    assert_eq!(names, ["lab/r1", "lab/r2", "lab/r3", "lab/r4"]);
    for r in &rows {
        assert_eq!(r["task"], "candy");
        assert_eq!(r["stages"], 6);
        assert_eq!(r["stage"]["of"], 6);
        assert!(r["elapsed_ms"].as_f64().unwrap() > 0.0, "{r}");
    }

    // Mid-run (every engine has been answered a few times), one replica's process dies.
    let deadline = Instant::now() + Duration::from_secs(60);
    while traces
        .iter()
        .any(|t| std::fs::read_to_string(t).map_or(0, |s| s.matches("\"inference\"").count()) < 3)
    {
        assert!(Instant::now() < deadline, "the engines were not answered");
        std::thread::sleep(Duration::from_millis(100));
    }
    std::fs::write(&stall, "").unwrap();
    let held = stall.with_extension("held");
    let deadline = Instant::now() + Duration::from_secs(60);
    let (pid, batch) = loop {
        // `PID BATCH`, once the replica has written it whole.
        let read = std::fs::read_to_string(&held).ok().and_then(|s| {
            let mut w = s.split_whitespace();
            Some((
                w.next()?.parse::<u32>().ok()?,
                w.next()?.parse::<usize>().ok()?,
            ))
        });
        if let Some(v) = read {
            break v;
        }
        assert!(Instant::now() < deadline, "no replica started a batch");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(
        serve.replicas.contains(&pid),
        "{pid} is not one of {:?}",
        serve.replicas
    );
    assert!(batch >= 1);
    let killed = Command::new("kill")
        .args(["-KILL", &pid.to_string()])
        .status()
        .unwrap();
    assert!(killed.success(), "replica {pid} could not be killed");
    eprintln!("replica {pid} killed holding a batch of {batch}");

    let mut failed_requests = 0;
    for (e, t) in engines.iter_mut().zip(&traces) {
        let status = wait_exit(&mut e.child, 240);
        let ev = events(t);
        assert_eq!(status.code(), Some(0), "{}: {:?}", e.name, ev.last());
        assert_eq!(ev.last().unwrap()["outcome"], "success");
        // No sequence error: the stages in order, each left on its completion, and only on the
        // reply that said so (the schedule's low `p` ends a stage and nothing else does).
        let left: Vec<(&str, &str)> = ev
            .iter()
            .filter(|e| e["event"] == "transition")
            .map(|e| (e["from"].as_str().unwrap(), e["reason"].as_str().unwrap()))
            .collect();
        let stages = [
            "gummies",
            "kinder#1",
            "kinder#2",
            "snickers#1",
            "snickers#2",
            "lollipop",
        ];
        assert_eq!(left, stages.map(|s| (s, "completion")), "{}", t.display());
        for (i, e) in ev
            .iter()
            .enumerate()
            .filter(|(_, e)| e["event"] == "inference")
        {
            let low = e["p"].as_f64().unwrap() < 0.2;
            assert_eq!(e["gate"] == "complete", low, "{e}");
            if low {
                let next = ev[i + 1..]
                    .iter()
                    .find(|n| n["event"] == "inference" || n["event"] == "transition");
                assert_eq!(next.unwrap()["event"], "transition", "{e}");
            }
        }
        // Every reply taken answers its own request, once: the ids are this engine's and none
        // repeats.
        let ids: Vec<&str> = ev
            .iter()
            .filter(|e| e["event"] == "inference")
            .map(|e| e["reply"]["request_id"].as_str().expect("echoed"))
            .collect();
        let robot = t.file_stem().unwrap().to_str().unwrap();
        assert!(
            ids.iter()
                .all(|id| id.starts_with(&format!("lab/{robot}:"))),
            "{ids:?}"
        );
        let unique: std::collections::BTreeSet<_> = ids.iter().collect();
        assert_eq!(unique.len(), ids.len(), "a request answered twice");
        // The requests that failed are in the trace as faults, each followed by the request
        // that retried it (the next inference of the same stage).
        for (i, f) in ev.iter().enumerate().filter(|(_, e)| e["event"] == "fault") {
            assert_eq!(f["source"], "vla", "{f}");
            let retried = ev[i..]
                .iter()
                .find(|e| e["event"] == "inference")
                .expect("a retry");
            assert_eq!(retried["stage"], f["stage"], "{f}");
            failed_requests += 1;
        }
        // Each reply taken answers a newer request than the one before it: none taken late, out
        // of its turn, after the request that retried it.
        let seq: Vec<u64> = ids
            .iter()
            .map(|id| id.rsplit_once(':').unwrap().1.parse().unwrap())
            .collect();
        assert!(seq.windows(2).all(|w| w[0] < w[1]), "{ids:?}");
    }
    // Every request the killed replica held failed, and each was asked again.
    eprintln!("requests failed and retried across the fleet: {failed_requests}");
    assert!(
        failed_requests >= batch,
        "{failed_requests} requests failed; the killed replica held {batch}"
    );
}

/// An engine of candy on the simulator, on zenoh as `robot` of the lab, with its console; its
/// first stage stalls until an operator hands it over.
fn watched_engine(robot: &str, router: u16, console: u16, trace: &std::path::Path) -> Peer {
    let child = Command::new(BIN)
        .args(["run", "tasks/candy.yaml", "--vla", "sim", "--robot", "sim"])
        .args(["--connect", &format!("tcp/127.0.0.1:{router}")])
        .args([
            "--zenoh-mode",
            "client",
            "--prefix",
            &format!("lab/{robot}"),
        ])
        .args(["--console", &format!("127.0.0.1:{console}")])
        .args([
            "--sim-stall",
            "gummies",
            "--sim-pace",
            "2x",
            "-q",
            "--trace",
        ])
        .arg(trace)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    Peer {
        child,
        name: format!("engine {robot}"),
    }
}

#[test]
fn the_console_lists_the_fleet_and_links_each_engine_to_its_console() {
    let dir = tempfile::tempdir().unwrap();
    let rport = free_port();
    let _router = router(rport, &[]);
    let consoles = [free_port(), free_port()];
    let traces = [dir.path().join("r1.jsonl"), dir.path().join("r2.jsonl")];
    // r2 starts after r1's console began watching: r1's fleet page finds it by its events,
    // then asks it for its console.
    let r1 = watched_engine("r1", rport, consoles[0], &traces[0]);
    wait_lines(&traces[0], 2);
    let r2 = watched_engine("r2", rport, consoles[1], &traces[1]);
    wait_lines(&traces[1], 2);
    let _engines = [r1, r2];
    // The table and --json agree with the page: both engines, running their first stage.
    let rows = fleet_rows_until(rport, &[], "both engines' rows", |rows| {
        rows.len() == 2 && rows.iter().all(|r| r["stage"]["index"].as_u64().is_some())
    });
    for (r, port) in rows.iter().zip(consoles) {
        assert_eq!(r["console"], format!("http://127.0.0.1:{port}/"));
        assert_eq!(r["stage"]["id"], "gummies");
        assert_eq!(r["stage"]["index"], 1);
    }
    let shots = std::path::Path::new("target/screenshots");
    std::fs::create_dir_all(shots).unwrap();
    let want = format!(
        "lab/r1=http://127.0.0.1:{}/,lab/r2=http://127.0.0.1:{}/",
        consoles[0], consoles[1]
    );
    crate::browser::check(&[
        "fleet",
        &format!("http://127.0.0.1:{}/", consoles[0]),
        &want,
        shots.to_str().unwrap(),
    ]);
}

/// `seqrun ctl ACTION` on `lab/ROBOT` with a role's credentials of the fleet: its exit code.
fn ctl_as(role: &str, robot: &str, router: u16, action: &str) -> (i32, String) {
    let out = Command::new(BIN)
        .args(["ctl", action, "--zenoh-config"])
        .arg(format!("examples/fleet/{role}.json5"))
        .args(["--connect", &format!("tcp/127.0.0.1:{router}")])
        .args(["--prefix", &format!("lab/{robot}"), "--timeout", "3"])
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn driver(role: &str, robot: &str, router: u16) -> Peer {
    let mut c = Command::new(python());
    c.args(["examples/robot_driver.py", "--zenoh-config"])
        .arg(format!("examples/fleet/{role}.json5"))
        .args(["--connect", &format!("tcp/127.0.0.1:{router}")])
        .args([
            "--prefix",
            &format!("lab/{robot}"),
            "--hz",
            "0",
            "--image",
            "3x8x8",
        ]);
    start(c, "robot driver", "robot_driver: answering")
}

#[test]
fn a_driver_with_another_robots_credentials_cannot_answer_its_keys() {
    let dir = tempfile::tempdir().unwrap();
    let rport = free_port();
    let _router = router(rport, &["--config", "examples/fleet/router.json5"]);
    let r2 = |trace: &std::path::Path, timeout: &str| {
        Command::new(BIN)
            .args([
                "run",
                "tasks/candy.yaml",
                "--vla",
                "sim",
                "--robot",
                "zenoh",
            ])
            .args(["--zenoh-config", "examples/fleet/engine-r2.json5"])
            .args(["--connect", &format!("tcp/127.0.0.1:{rport}")])
            .args(["--prefix", "lab/r2", "--connect-timeout", timeout])
            .args(["--sim-stall", "gummies", "-q", "--trace"])
            .arg(trace)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };

    // r1's driver, declaring r2's keys: the router does not let its queryables through, so r2's
    // engine finds no robot.
    let rogue = driver("robot-r1", "r2", rport);
    let trace = dir.path().join("rogue.jsonl");
    let out = r2(&trace, "3").wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(3), "{err}");
    assert!(err.contains("lab/r2/robot/"), "{err}");
    drop(rogue);

    // r2's own driver: the engine runs, and only r2's operator may act on it.
    let _own = driver("robot-r2", "r2", rport);
    let trace = dir.path().join("r2.jsonl");
    let mut engine = Peer {
        child: r2(&trace, "10"),
        name: "engine r2".into(),
    };
    wait_lines(&trace, 2);
    // The fleet's watcher sees r2's run; a driver's credentials see nothing of it.
    let seen = fleet_rows_until(
        rport,
        &["--zenoh-config", "examples/fleet/fleet.json5"],
        "r2's row",
        |rows| !rows.is_empty() && rows.iter().all(|r| r["stage"]["index"].as_u64().is_some()),
    );
    assert_eq!(seen.len(), 1, "{seen:?}");
    assert_eq!(seen[0]["prefix"], "lab/r2");
    assert_eq!(seen[0]["stage"]["id"], "gummies");
    let unseen = fleet_status_with(rport, &["--zenoh-config", "examples/fleet/robot-r1.json5"]);
    assert!(unseen.is_empty(), "{unseen:?}");
    let (code, err) = ctl_as("operator-r1", "r2", rport, "done");
    assert_eq!(code, 3, "r1's operator acted on r2: {err}");
    let (code, err) = ctl_as("operator-r2", "r2", rport, "done");
    assert_eq!(code, 0, "{err}");
    let status = wait_exit(&mut engine.child, 60);
    let ev = events(&trace);
    assert_eq!(status.code(), Some(0), "{:?}", ev.last());
    let ops: Vec<&str> = ev
        .iter()
        .filter(|e| e["event"] == "operator")
        .map(|e| e["action"].as_str().unwrap())
        .collect();
    assert_eq!(ops, ["done"]);
}

/// A reference VLA server over zenoh, one of several on `lab/r1`, named in its replies.
fn zenoh_replica(name: &str, router: u16) -> Peer {
    let mut c = Command::new(python());
    c.args(["examples/vla_server.py", "--name", name])
        .args(["--connect", &format!("tcp/127.0.0.1:{router}")])
        .args([
            "--prefix",
            "lab/r1",
            "--schedule",
            "0.9*5,0.1",
            "--delay",
            "0.05",
        ]);
    start(c, "VLA server", "vla_server: answering")
}

#[test]
fn replicas_over_zenoh_a_hung_one_or_a_dead_one_costs_the_run_nothing() {
    for signal in ["STOP", "KILL"] {
        let dir = tempfile::tempdir().unwrap();
        let rport = free_port();
        let _router = router(rport, &[]);
        let mut a = zenoh_replica("a", rport);
        let _b = zenoh_replica("b", rport);
        let trace = dir.path().join("t.jsonl");
        let mut engine = Command::new(BIN)
            .args([
                "run",
                "tasks/candy.yaml",
                "--vla",
                "zenoh",
                "--robot",
                "sim",
            ])
            .args(["--connect", &format!("tcp/127.0.0.1:{rport}")])
            .args(["--zenoh-mode", "client", "--prefix", "lab/r1"])
            .args([
                "--request-timeout",
                "2",
                "--sim-pace",
                PACE,
                "-q",
                "--trace",
            ])
            .arg(&trace)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        // A third of the way through (candy takes 36 inferences), one replica stops answering.
        let deadline = Instant::now() + Duration::from_secs(60);
        while std::fs::read_to_string(&trace).map_or(0, |s| s.matches("\"inference\"").count()) < 12
        {
            assert!(Instant::now() < deadline, "the run did not get going");
            std::thread::sleep(Duration::from_millis(5));
        }
        let pid = a.child.id().to_string();
        let _ = Command::new("kill")
            .args([&format!("-{signal}"), &pid])
            .status();
        let status = wait_exit(&mut engine, 60);
        let ev = events(&trace);
        assert_eq!(status.code(), Some(0), "{signal}: {:?}", ev.last());
        let replicas: String = ev
            .iter()
            .filter(|e| e["event"] == "inference")
            .map(|e| e["reply"]["replica"].as_str().unwrap())
            .collect();
        eprintln!("{signal}: replies by replica {replicas}");
        // Every server on the key is asked and the first answer taken: no request waits for
        // the one that stopped, none times out.
        let faults: Vec<_> = ev.iter().filter(|e| e["event"] == "fault").collect();
        assert!(faults.is_empty(), "{signal}: {faults:?}");
        assert!(replicas.ends_with("bbbbbbbbbb"), "{signal}: {replicas}");
        if signal == "STOP" {
            let _ = Command::new("kill").args(["-CONT", &pid]).status();
        }
        let _ = a.child.kill();
    }
}

#[test]
fn a_runs_status_follows_its_events_stage_by_stage_to_its_outcome() {
    use seqrun::trace::{Event, RunStatus};
    let r = run("tasks/candy.yaml", seed(0));
    // Midway: the third stage started and was asked once.
    let third = r
        .events
        .iter()
        .position(|e| matches!(e, Event::StageStarted { index: 3, .. }))
        .unwrap();
    let asked = third
        + r.events[third..]
            .iter()
            .position(|e| matches!(e, Event::Inference { .. }))
            .unwrap();
    let mid = RunStatus::of(&r.events[..=asked]);
    assert_eq!(
        (mid.task.as_str(), mid.stages, mid.completed),
        ("candy", 6, 2)
    );
    assert_eq!(mid.outcome, None);
    let s = mid.stage.as_ref().unwrap();
    assert_eq!(
        (s.id.as_str(), s.index, s.of, s.attempt),
        ("kinder#2", 3, 6, 1)
    );
    assert_eq!(s.prompt, "Pick up the kinder");
    let Event::Inference { p, t_ms, .. } = &r.events[asked] else {
        unreachable!()
    };
    assert_eq!((s.p, mid.t_ms), (Some(*p), *t_ms));
    // At the end: the outcome, every stage completed, none running.
    let end = RunStatus::of(&r.events);
    assert_eq!(end.outcome.as_deref(), Some("success"));
    assert_eq!(end.completed, 6);
    assert!(end.stage.is_none());
    // It travels as JSON (the engine's `<prefix>/status`) and comes back the same.
    let back: RunStatus = serde_json::from_str(&serde_json::to_string(&mid).unwrap()).unwrap();
    assert_eq!(back, mid);
}

#[test]
fn the_fleet_table_off_a_terminal_is_printed_once() {
    // Piped (as here, or to a log) a refresh cannot replace the table in place: it is printed
    // once, then only rows that change, and the command exits once every engine has ended
    // (here none is there), where on a terminal it refreshes until interrupted.
    let rport = free_port();
    let _router = router(rport, &[]);
    let mut child = Command::new(BIN)
        .args(["fleet", "status", "--prefix", "lab", "--wait", "1"])
        .args([
            "--every",
            "0.1",
            "--connect",
            &format!("tcp/127.0.0.1:{rport}"),
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    while Instant::now() < deadline && matches!(child.try_wait(), Ok(None)) {
        std::thread::sleep(Duration::from_millis(100));
    }
    let exited = !matches!(child.try_wait(), Ok(None));
    if !exited {
        let _ = child.kill();
    }
    let out = child.wait_with_output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(exited, "still refreshing after 30 s: {text}");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(text, "no engine under `lab` yet\n");
}
