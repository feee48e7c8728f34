//! Helpers for tests that run real processes: peers that are killed when dropped, free
//! loopback ports, waiting for a peer to be ready, running the engine within a bound.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Output, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use seqrun::analysis::Summary;
use seqrun::compile::compile;
use seqrun::exec::{RunInfo, RunResult};
use seqrun::sim::{self, SimConfig, Truth};
use seqrun::spec::load_path;
use seqrun::trace::{Event, Memory, Tracer};

pub const BIN: &str = env!("CARGO_BIN_EXE_seqrun");

/// Runs a Python script (`python -c`) to its end and returns what it printed; it must succeed.
pub fn python_script(script: &str) -> String {
    let out = Command::new(python())
        .args(["-c", script])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Runs the seqrun binary to its end, colours off.
pub fn seqrun(args: &[&str]) -> Output {
    Command::new(BIN)
        .args(args)
        .env("NO_COLOR", "1")
        .output()
        .unwrap()
}

/// A child process that is killed when dropped.
pub struct Peer {
    pub child: Child,
    pub name: String,
}

impl Drop for Peer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// Starts a peer and waits until it prints a line containing `ready`.
pub fn start(mut cmd: Command, name: &str, ready: &str) -> Peer {
    let mut child = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {name}: {e}"));
    let stdout = child.stdout.take().unwrap();
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            let _ = tx.send(line);
        }
    });
    let peer = Peer {
        child,
        name: name.into(),
    };
    // A Python peer imports MuJoCo, zenoh and numpy before it is ready: 30 s was once too
    // short with three tests at a time on two busy cores. This bounds a start, not a speed.
    let deadline = Instant::now() + Duration::from_secs(90);
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(line) if line.contains(ready) => return peer,
            Ok(_) => {}
            Err(_) => panic!("{} did not get ready", peer.name),
        }
    }
}

/// How fast the simulated half of a run beside real peers goes in tests that are not about its
/// pace: paced on the wall clock, 20 times faster than a robot.
pub const PACE: &str = "20x";

/// `seqrun sim serve` of candy, paced at [`PACE`].
pub fn sim_serve(port: u16, extra: &[&str]) -> Peer {
    sim_serve_task("tasks/candy.yaml", port, extra)
}

/// `seqrun sim serve TASK`, paced, listening on `port`.
pub fn sim_serve_task(task: &str, port: u16, extra: &[&str]) -> Peer {
    let mut cmd = Command::new(BIN);
    cmd.args([
        "sim",
        "serve",
        task,
        "--sim-pace",
        PACE,
        "--listen",
        &format!("tcp/127.0.0.1:{port}"),
    ])
    .args(extra);
    start(cmd, "seqrun sim serve", "serving the simulated")
}

pub fn python() -> String {
    let py = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
    let ok = Command::new(&py)
        .args(["-c", "import zenoh, msgpack, numpy"])
        .status()
        .is_ok_and(|s| s.success());
    assert!(
        ok,
        "{py} lacks eclipse-zenoh, msgpack or numpy: `bash tests/run` installs them"
    );
    py
}

pub fn python_vla(port: u16, extra: &[&str]) -> Peer {
    let mut cmd = Command::new(python());
    cmd.args([
        "examples/vla_server.py",
        "--listen",
        &format!("tcp/127.0.0.1:{port}"),
    ])
    .args(extra);
    start(cmd, "examples/vla_server.py", "vla_server: answering")
}

/// Runs the engine to its end, within a bound.
pub fn engine(args: &[&str]) -> Output {
    let mut child = Command::new(BIN)
        .args(args)
        .env("NO_COLOR", "1")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    while child.try_wait().unwrap().is_none() {
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("the engine did not finish: {args:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

pub fn events(trace: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(trace)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

pub fn python_robot(port: u16, extra: &[&str]) -> Peer {
    let mut cmd = Command::new(python());
    cmd.args([
        "examples/robot_driver.py",
        "--listen",
        &format!("tcp/127.0.0.1:{port}"),
    ])
    .args(extra);
    start(cmd, "examples/robot_driver.py", "robot_driver: answering")
}

/// `tasks/candy-dual.yaml` with `inference: pipelined` in its defaults, written in `dir`.
pub fn candy_dual_pipelined(dir: &Path) -> String {
    let text = std::fs::read_to_string("tasks/candy-dual.yaml")
        .unwrap()
        .replace(
            "  on_failure: abort\n",
            "  on_failure: abort\n  inference: pipelined\n",
        );
    assert!(text.contains("inference: pipelined"));
    let path = dir.join("candy-dual.yaml");
    std::fs::write(&path, text).unwrap();
    path.to_string_lossy().into_owned()
}

/// Candy with extra settings in `defaults`, written next to the trace.
pub fn candy_with(dir: &Path, defaults: &str) -> String {
    let text = std::fs::read_to_string("tasks/candy.yaml")
        .unwrap()
        .replace("defaults:\n", &format!("defaults:\n{defaults}\n"));
    let path = dir.join("candy.yaml");
    std::fs::write(&path, text).unwrap();
    path.to_str().unwrap().to_owned()
}

/// Waits until the trace has at least `n` lines.
pub fn wait_lines(trace: &Path, n: usize) {
    let deadline = Instant::now() + Duration::from_secs(30);
    while std::fs::read_to_string(trace).map_or(0, |t| t.lines().count()) < n {
        assert!(
            Instant::now() < deadline,
            "the trace did not grow to {n} lines"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Waits for a child to exit, within a bound.
pub fn wait_exit(child: &mut Child, secs: u64) -> std::process::ExitStatus {
    let deadline = Instant::now() + Duration::from_secs(secs);
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("the process did not exit within {secs} s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Whether every line parses as JSON and the file ends with a newline.
pub fn valid_jsonl(path: &Path) -> bool {
    let text = std::fs::read_to_string(path).unwrap();
    text.ends_with('\n')
        && text
            .lines()
            .all(|l| serde_json::from_str::<serde_json::Value>(l).is_ok())
}

/// A run on the simulator, in this process: its trace, result, ground truth and summary.
pub struct Run {
    pub jsonl: String,
    pub events: Vec<Event>,
    pub result: RunResult,
    pub truth: Truth,
    pub summary: Summary,
}

/// Runs a task file on the simulator with this configuration.
pub fn run(task: &str, cfg: SimConfig) -> Run {
    let loaded = load_path(task.as_ref()).unwrap();
    let graph = compile(&loaded.task).unwrap();
    let memory = Memory::default();
    let tracer = Tracer::new().with(memory.clone());
    let info = RunInfo {
        file: task.into(),
        file_hash: loaded.hash.clone(),
        ..RunInfo::default()
    };
    let rt = tokio::runtime::Builder::new_current_thread()
        .build()
        .unwrap();
    let (result, truth) = rt
        .block_on(sim::run(&graph, cfg, tracer, info, None))
        .unwrap();
    let events = memory.events();
    Run {
        jsonl: memory.jsonl(),
        summary: Summary::from_events(&events),
        events,
        result,
        truth,
    }
}

/// The default simulator with this seed.
pub fn seed(seed: u64) -> SimConfig {
    SimConfig {
        seed,
        ..SimConfig::default()
    }
}

/// A candy run whose VLA said `p` 0.9 five times, then 0.1: every stage in order, each ended
/// by its sixth reply, the first below the threshold.
pub fn assert_candy_ends_on_the_sixth_reply(ev: &[serde_json::Value]) {
    let transitions: Vec<&str> = ev
        .iter()
        .filter(|e| e["event"] == "transition")
        .map(|e| e["from"].as_str().unwrap())
        .collect();
    assert_eq!(
        transitions,
        [
            "gummies",
            "kinder#1",
            "kinder#2",
            "snickers#1",
            "snickers#2",
            "lollipop"
        ]
    );
    for e in ev.iter().filter(|e| e["event"] == "inference") {
        let low = e["p"].as_f64().unwrap() < 0.2;
        assert_eq!(low, e["n"] == 6, "{e}");
        assert_eq!(e["gate"] == "complete", low, "{e}");
    }
}

/// `seqrun run tasks/candy.yaml` on the simulator at `pace` on the wall clock, with `extra`
/// (zenoh, the console); its stdout and stderr piped.
pub fn paced_candy(trace: &Path, pace: &str, extra: &[&str]) -> Peer {
    let child = Command::new(BIN)
        .args([
            "run",
            "tasks/candy.yaml",
            "--sim-pace",
            pace,
            "-q",
            "--trace",
        ])
        .arg(trace)
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    Peer {
        child,
        name: "engine".into(),
    }
}
