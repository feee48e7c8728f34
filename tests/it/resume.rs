//! `seqrun resume`: an interrupted candy run is finished from its trace; a changed task file
//! is refused.

use std::process::Command;

use seqrun::compile::compile;
use seqrun::exec::{RunInfo, StopRequest};
use seqrun::sim::{self, SimConfig};
use seqrun::spec::load_path;
use seqrun::trace::{Event, JsonlFile, TraceSink, Tracer};
use tokio::sync::watch;

const BIN: &str = env!("CARGO_BIN_EXE_seqrun");

/// Sends an interrupt when the `n`-th transition is recorded, like an operator pressing Ctrl-C.
struct InterruptAfter {
    n: usize,
    seen: usize,
    tx: watch::Sender<Option<StopRequest>>,
}

impl TraceSink for InterruptAfter {
    fn record(&mut self, event: &Event, _: &str) -> std::io::Result<()> {
        if let Event::Transition { .. } = event {
            self.seen += 1;
            if self.seen == self.n {
                let _ = self.tx.send(Some(StopRequest::Interrupt("SIGINT".into())));
            }
        }
        Ok(())
    }
}

/// Copies candy into `dir` and runs it until it is interrupted in its fourth stage.
fn interrupted_run(dir: &std::path::Path) -> (std::path::PathBuf, std::path::PathBuf) {
    let task = dir.join("candy.yaml");
    std::fs::copy("tasks/candy.yaml", &task).unwrap();
    let loaded = load_path(&task).unwrap();
    let graph = compile(&loaded.task).unwrap();
    let trace = dir.join("first.jsonl");
    let (tx, rx) = watch::channel(None);
    let tracer = Tracer::new()
        .with(JsonlFile::create(&trace).unwrap())
        .with(InterruptAfter { n: 3, seen: 0, tx });
    let info = RunInfo {
        file: task.to_string_lossy().into_owned(),
        file_hash: loaded.hash.clone(),
        vla: "sim".into(),
        robot: "sim".into(),
        ..RunInfo::default()
    };
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let cfg = SimConfig {
        seed: 4,
        ..SimConfig::default()
    };
    rt.block_on(sim::run(&graph, cfg, tracer, info, Some(rx)))
        .unwrap();
    (task, trace)
}

fn events(path: &std::path::Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn completed(ev: &[serde_json::Value]) -> Vec<String> {
    ev.iter()
        .filter(|e| e["event"] == "transition" && e["reason"] == "completion")
        .map(|e| e["from"].as_str().unwrap().to_owned())
        .collect()
}

#[test]
fn resume_finishes_an_interrupted_candy_run() {
    let dir = tempfile::tempdir().unwrap();
    let (_, first) = interrupted_run(dir.path());
    let ev = events(&first);
    assert_eq!(ev.last().unwrap()["outcome"], "interrupted");
    assert_eq!(completed(&ev), ["gummies", "kinder#1", "kinder#2"]);

    let second = dir.path().join("second.jsonl");
    let o = Command::new(BIN)
        .args([
            "resume",
            first.to_str().unwrap(),
            "--trace",
            second.to_str().unwrap(),
            "-q",
        ])
        .output()
        .unwrap();
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let ev2 = events(&second);
    let from = &ev2[0]["resumed_from"];
    assert_eq!(from["stage"], "snickers#1");
    assert_eq!(from["trace"], first.to_str().unwrap());
    assert_eq!(from["trace_hash"].as_str().unwrap().len(), 64);
    assert_eq!(completed(&ev2), ["snickers#1", "snickers#2", "lollipop"]);
    assert_eq!(ev2.last().unwrap()["outcome"], "success");
    // The simulator's ground truth: the resumed run packed the rest, in order.
    let packed: Vec<&str> = ev2
        .iter()
        .filter(|e| e["event"] == "truth" && e["what"] == "complete")
        .map(|e| e["stage"].as_str().unwrap())
        .collect();
    assert_eq!(packed, ["snickers#1", "snickers#2", "lollipop"]);

    // A finished run has nothing left to resume.
    let again = Command::new(BIN)
        .args(["resume", second.to_str().unwrap(), "-q"])
        .output()
        .unwrap();
    assert_eq!(again.status.code(), Some(0));
    assert!(String::from_utf8_lossy(&again.stdout).contains("nothing to resume"));
}

#[test]
fn resume_refuses_a_changed_task_file() {
    let dir = tempfile::tempdir().unwrap();
    let (task, first) = interrupted_run(dir.path());
    let mut text = std::fs::read_to_string(&task).unwrap();
    text = text.replace("threshold: 0.2 ", "threshold: 0.3 ");
    std::fs::write(&task, text).unwrap();
    let o = Command::new(BIN)
        .args(["resume", first.to_str().unwrap(), "-q"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("refusing to resume: the task file") && err.contains("changed"),
        "{err}"
    );
}

#[test]
fn resume_rejects_what_is_not_a_trace() {
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.jsonl");
    std::fs::write(&junk, "{\"event\": \"run_started\"\nnot json\n").unwrap();
    let o = Command::new(BIN)
        .args(["resume", junk.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("line 1"));
}
