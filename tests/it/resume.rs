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

/// Sends an interrupt when the `n`-th transition (of any branch) is recorded, like an operator
/// pressing Ctrl-C.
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
    let cfg = SimConfig {
        seed: 4,
        ..SimConfig::default()
    };
    interrupted(dir, "candy.yaml", cfg, 3)
}

/// Copies `tasks/NAME` into `dir` and runs it until its `n`-th transition, then interrupts it.
fn interrupted(
    dir: &std::path::Path,
    name: &str,
    cfg: SimConfig,
    n: usize,
) -> (std::path::PathBuf, std::path::PathBuf) {
    let task = dir.join(name);
    std::fs::copy(format!("tasks/{name}"), &task).unwrap();
    let loaded = load_path(&task).unwrap();
    let graph = compile(&loaded.task).unwrap();
    let trace = dir.join("first.jsonl");
    let (tx, rx) = watch::channel(None);
    let tracer = Tracer::new()
        .with(JsonlFile::create(&trace).unwrap())
        .with(InterruptAfter { n, seen: 0, tx });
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
fn resume_of_an_any_order_run_packs_only_what_is_left_and_succeeds() {
    // Interrupted after gummies, kinder#1 and lollipop: the resumed run keeps the group's
    // progress and packs kinder#2 and both snickers, in the uninterrupted run's order.
    let dir = tempfile::tempdir().unwrap();
    let cfg = SimConfig {
        seed: 4,
        block_rate: 0.5,
        block_s: 8.0,
        ..SimConfig::default()
    };
    let (_, first) = interrupted(dir.path(), "candy-any-order.yaml", cfg, 3);
    let ev = events(&first);
    assert_eq!(ev.last().unwrap()["outcome"], "interrupted");
    assert_eq!(
        completed(&ev),
        ["sweets/gummies", "sweets/kinder#1", "sweets/lollipop"]
    );
    let second = dir.path().join("second.jsonl");
    let o = Command::new(BIN)
        .args(["resume", first.to_str().unwrap(), "--trace"])
        .arg(&second)
        .arg("-q")
        .output()
        .unwrap();
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let ev2 = events(&second);
    assert_eq!(ev2[0]["resumed_from"]["stage"], "sweets/snickers#1");
    assert_eq!(
        completed(&ev2),
        ["sweets/snickers#1", "sweets/kinder#2", "sweets/snickers#2"]
    );
    let last = ev2.last().unwrap();
    assert_eq!(last["outcome"], "success");
    assert_eq!(last["completed"], 6);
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

/// Runs `graph` on the simulator, interrupted at the `n`-th transition if given, resuming
/// `from` if given.
fn sim_run(
    loaded: &seqrun::spec::LoadedTask,
    graph: &seqrun::compile::TaskGraph,
    cfg: &SimConfig,
    interrupt: Option<usize>,
    from: Option<&[Event]>,
) -> Vec<Event> {
    let memory = seqrun::trace::Memory::default();
    let (tx, rx) = watch::channel(None);
    let mut tracer = Tracer::new().with(memory.clone());
    if let Some(n) = interrupt {
        tracer = tracer.with(InterruptAfter { n, seen: 0, tx });
    }
    let info = RunInfo {
        file: loaded.path.clone(),
        file_hash: loaded.hash.clone(),
        replay: from.map(seqrun::exec::Replay::from_events),
        ..RunInfo::default()
    };
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(sim::run(graph, cfg.clone(), tracer, info, Some(rx)))
        .unwrap();
    memory.events()
}

fn outcome(ev: &[Event]) -> String {
    match ev.last() {
        Some(Event::RunFinished { outcome, .. }) => outcome.as_str().to_owned(),
        other => panic!("the trace ends with {other:?}"),
    }
}

/// The stages in the order their work was done, by the simulator's ground truth, per branch
/// (the branches of a region run at once: their interleaving is timing, not order).
fn packed(ev: &[Event]) -> std::collections::BTreeMap<String, Vec<String>> {
    let mut by_branch = std::collections::BTreeMap::<String, Vec<String>>::new();
    for e in ev {
        if let Event::Truth {
            stage,
            what,
            branch,
            ..
        } = e
        {
            if what == "complete" {
                by_branch
                    .entry(branch.clone().unwrap_or_default())
                    .or_default()
                    .push(stage.clone());
            }
        }
    }
    by_branch
}

fn transitions(ev: &[Event]) -> usize {
    ev.iter()
        .filter(|e| matches!(e, Event::Transition { .. }))
        .count()
}

/// The stage attempts a run's own walk started, in order.
fn started(ev: &[Event]) -> Vec<(String, u32)> {
    ev.iter()
        .filter_map(|e| match e {
            Event::StageStarted {
                stage,
                attempt,
                branch: None,
                ..
            } => Some((stage.clone(), *attempt)),
            _ => None,
        })
        .collect()
}

/// Interrupts a run of `graph` at each of its transitions in turn and resumes it; returns
/// how many runs were resumed.
fn check_resumes(
    label: &str,
    loaded: &seqrun::spec::LoadedTask,
    graph: &seqrun::compile::TaskGraph,
    cfg: &SimConfig,
) -> usize {
    let whole = sim_run(loaded, graph, cfg, None, None);
    let whole_packed = packed(&whole);
    let mut resumed = 0;
    for n in 1..=transitions(&whole) {
        let first = sim_run(loaded, graph, cfg, Some(n), None);
        if outcome(&first) != "interrupted" {
            continue;
        }
        let second = sim_run(loaded, graph, cfg, None, Some(&first));
        resumed += 1;
        let at = format!("{label} interrupted at transition {n}");
        assert_eq!(outcome(&second), outcome(&whole), "{at}");
        // Completed work is never done again, and what is left is done in the order of the
        // uninterrupted run.
        let (before, after) = (packed(&first), packed(&second));
        let mut all = before.clone();
        for (branch, stages) in after {
            let done = all.entry(branch).or_default();
            for s in stages {
                assert!(!done.contains(&s), "{at}: `{s}` was done again");
                done.push(s);
            }
        }
        assert_eq!(all, whole_packed, "{at}");
        // Taken up at a stage of the run's own walk, the resumed run starts the attempts the
        // uninterrupted one started from there, retries included.
        if let Some(k) = seqrun::exec::Replay::from_events(&first).live_stage() {
            assert_eq!(started(&second), started(&whole)[k - 1..], "{at}");
        }
    }
    resumed
}

#[test]
fn every_shipped_task_interrupted_at_every_transition_resumes_without_repeating_work() {
    let mut scenarios: Vec<_> = std::fs::read_dir("tasks")
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.to_string_lossy().ends_with(".scenario.yaml"))
        .collect();
    scenarios.sort();
    let mut tasks = std::collections::BTreeSet::new();
    let mut resumed = 0;
    for path in &scenarios {
        let sc = seqrun::scenario::load(path).unwrap();
        tasks.insert(sc.task.path.clone());
        let seed = sc.file.seeds[0];
        let label = format!("{} (seed {seed})", path.display());
        resumed += check_resumes(&label, &sc.task, &sc.graph, &sc.sim_config(seed));
        // The same task with items the scene blocks for a while (what `select: state` and
        // retries read).
        let blocked = SimConfig {
            seed: 4,
            block_rate: 0.5,
            block_s: 8.0,
            ..SimConfig::default()
        };
        let label = format!("{} with blocked items", sc.task.path);
        resumed += check_resumes(&label, &sc.task, &sc.graph, &blocked);
    }
    // Every shipped task has a scenario.
    let shipped = std::fs::read_dir("tasks")
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".yaml") && !n.ends_with(".scenario.yaml"))
        .count();
    assert_eq!(tasks.len(), shipped, "{tasks:?}");
    assert!(resumed >= 100, "{resumed}");
}

/// Confirms every confirmation but the `interrupt`-th, at which it sends an interrupt.
struct Confirmer {
    interrupt: Option<usize>,
    seen: usize,
    handle: seqrun::exec::OperatorHandle,
    acks: Vec<tokio::sync::oneshot::Receiver<seqrun::exec::Ack>>,
    tx: watch::Sender<Option<StopRequest>>,
}

impl TraceSink for Confirmer {
    fn record(&mut self, event: &Event, _: &str) -> std::io::Result<()> {
        if let Event::Confirmation { .. } = event {
            self.seen += 1;
            if Some(self.seen) == self.interrupt {
                let _ = self.tx.send(Some(StopRequest::Interrupt("SIGINT".into())));
            } else {
                let (req, ack) = seqrun::exec::Request::new(seqrun::exec::Action::Confirm, "test");
                let _ = self.handle.send(req);
                self.acks.push(ack);
            }
        }
        Ok(())
    }
}

/// Runs a task whose stages ask the operator to confirm, with an operator who confirms.
fn confirmed_run(task: &str, interrupt: Option<usize>, from: Option<&[Event]>) -> Vec<Event> {
    let loaded = load_path(task.as_ref()).unwrap();
    let graph = compile(&loaded.task).unwrap();
    let memory = seqrun::trace::Memory::default();
    let (tx, rx) = watch::channel(None);
    let (handle, requests) = seqrun::exec::operator::channel();
    let tracer = Tracer::new().with(memory.clone()).with(Confirmer {
        interrupt,
        seen: 0,
        handle,
        acks: Vec::new(),
        tx,
    });
    let cfg = SimConfig {
        seed: 4,
        ..SimConfig::default()
    };
    let info = RunInfo {
        replay: from.map(seqrun::exec::Replay::from_events),
        ..RunInfo::default()
    };
    operated(&graph, cfg, tracer, (requests, rx), info);
    memory.events()
}

/// Runs `graph` on the simulator (resumed where `info` holds a replay) with an operator's
/// requests and a stop channel.
fn operated(
    graph: &seqrun::compile::TaskGraph,
    cfg: SimConfig,
    tracer: Tracer,
    (requests, rx): (seqrun::exec::Requests, watch::Receiver<Option<StopRequest>>),
    info: RunInfo,
) {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let sim = match &info.replay {
            Some(r) => sim::Sim::resumed(graph, cfg, Some(tracer.clone()), r).await,
            None => sim::Sim::new(graph, cfg, Some(tracer.clone())),
        };
        let mut ex = seqrun::exec::Executor::new(graph, sim.vla, sim.robot, sim.clock, tracer)
            .with_operator(requests)
            .with_stop(rx);
        ex.run(info).await.unwrap();
    });
}

#[test]
fn a_run_interrupted_while_waiting_for_a_confirmation_asks_it_again_and_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let task = crate::common::candy_with(dir.path(), "  confirm: operator");
    let whole = confirmed_run(&task, None, None);
    assert_eq!(outcome(&whole), "success");
    // Interrupted while the operator is asked to confirm kinder#2's completion.
    let first = confirmed_run(&task, Some(3), None);
    assert_eq!(outcome(&first), "interrupted");
    let Some(Event::Confirmation { stage, .. }) = first
        .iter()
        .rev()
        .find(|e| matches!(e, Event::Confirmation { .. }))
    else {
        panic!("no confirmation")
    };
    assert_eq!(stage, "kinder#2");
    let second = confirmed_run(&task, None, Some(&first));
    assert_eq!(outcome(&second), "success");
    // The resumed run asks that confirmation before anything moves, and goes on from it.
    let steps: Vec<String> = second
        .iter()
        .filter_map(|e| match e {
            Event::Confirmation { stage, .. } => Some(format!("confirm {stage}")),
            Event::StageStarted { stage, .. } => Some(format!("start {stage}")),
            Event::Transition { from, to, .. } => Some(format!("{from} -> {to}")),
            _ => None,
        })
        .take(4)
        .collect();
    assert_eq!(
        steps,
        [
            "confirm kinder#2",
            "kinder#2 -> snickers#1",
            "start snickers#1",
            "confirm snickers#1"
        ]
    );
    let (before, after) = (packed(&first), packed(&second));
    assert_eq!(before[""], ["gummies", "kinder#1", "kinder#2"]);
    assert_eq!(after[""], ["snickers#1", "snickers#2", "lollipop"]);
    assert_eq!(started(&second)[..], started(&whole)[3..]);
}

#[test]
fn a_trace_whose_decisions_this_task_does_not_make_is_refused_before_anything_moves() {
    let loaded = load_path("tasks/candy.yaml".as_ref()).unwrap();
    let graph = compile(&loaded.task).unwrap();
    let cfg = SimConfig {
        seed: 4,
        ..SimConfig::default()
    };
    let mut first = sim_run(&loaded, &graph, &cfg, Some(3), None);
    // The record says the run went from gummies to kinder#2, which candy never does.
    for e in &mut first {
        if let Event::StageStarted { stage, .. } = e {
            if stage == "kinder#1" {
                *stage = "kinder#2".into();
            }
        }
    }
    let second = sim_run(&loaded, &graph, &cfg, None, Some(&first));
    let Some(Event::RunFinished {
        outcome, reason, ..
    }) = second.last()
    else {
        panic!("no run_finished")
    };
    assert_eq!(outcome.as_str(), "aborted");
    assert_eq!(
        reason.as_deref(),
        Some(
            "cannot resume: the earlier run went on to `kinder#2` here, but this run's decisions lead to `kinder#1`"
        )
    );
    // Nothing ran: the trace holds its start and its end.
    assert_eq!(second.len(), 2, "{second:?}");
}

/// Sends the operator's `done`, naming no branch, at the `n`-th inference of `stage` (in a
/// region where that stage's branch is the only one running), and interrupts the run when the
/// next stage starts.
struct DoneThenInterrupt {
    stage: String,
    n: u32,
    handle: seqrun::exec::OperatorHandle,
    sent: bool,
    tx: watch::Sender<Option<StopRequest>>,
    interrupted: bool,
}

impl TraceSink for DoneThenInterrupt {
    fn record(&mut self, event: &Event, _: &str) -> std::io::Result<()> {
        match event {
            Event::Inference { stage, n, .. }
                if *stage == self.stage && *n == self.n && !self.sent =>
            {
                self.sent = true;
                let (req, _) = seqrun::exec::Request::new(seqrun::exec::Action::Done, "test");
                let _ = self.handle.send(req);
            }
            Event::StageStarted { .. } if self.sent && !self.interrupted => {
                self.interrupted = true;
                let _ = self.tx.send(Some(StopRequest::Interrupt("SIGINT".into())));
            }
            _ => {}
        }
        Ok(())
    }
}

/// A region of uneven branches on the simulator with an operator channel; with `done_at` (a stage and its
/// inference), the operator's branch-less `done` there and an interrupt at the next stage
/// start; resuming `from`.
fn dual_run(seed: u64, done_at: Option<(&str, u32)>, from: Option<&[Event]>) -> Vec<Event> {
    // candy-dual's robot, with a region whose left branch runs on alone for three stages
    // after its right one's single stage.
    let dual = std::fs::read_to_string("tasks/candy-dual.yaml").unwrap();
    let text = format!(
        "{}subtasks:\n  - parallel:\n      id: pack\n      branches:\n        - - {{id: gummies, prompt: Pick up the gummies, arm: left}}\n          - {{id: kinder, prompt: Pick up the kinder, arm: left, repeat: 3}}\n        - - {{id: snickers, prompt: Pick up the snickers, arm: right}}\n",
        &dual[..dual.find("subtasks:").unwrap()]
    );
    let loaded = seqrun::spec::load_bytes("uneven.yaml", text.as_bytes()).unwrap();
    let graph = compile(&loaded.task).unwrap();
    let memory = seqrun::trace::Memory::default();
    let (tx, rx) = watch::channel(None);
    let (handle, requests) = seqrun::exec::operator::channel();
    let mut tracer = Tracer::new().with(memory.clone());
    if let Some((stage, n)) = done_at {
        tracer = tracer.with(DoneThenInterrupt {
            stage: stage.to_owned(),
            n,
            handle,
            sent: false,
            tx,
            interrupted: false,
        });
    }
    let cfg = SimConfig {
        seed,
        ..SimConfig::default()
    };
    let info = RunInfo {
        file: loaded.path.clone(),
        file_hash: loaded.hash.clone(),
        replay: from.map(seqrun::exec::Replay::from_events),
        ..RunInfo::default()
    };
    operated(&graph, cfg, tracer, (requests, rx), info);
    memory.events()
}

#[test]
fn a_done_naming_no_branch_in_a_region_is_the_running_branchs_and_a_resume_keeps_it() {
    // A seed whose run has one branch running alone with a stage still to come: the first
    // inference of that branch after the other branch's last transition.
    let alone_at = |whole: &[Event]| {
        let last_of = |b: &str| {
            whole
                .iter()
                .rposition(|e| matches!(e, Event::Transition { branch: Some(x), .. } if x == b))
        };
        let (left, right) = (last_of("left")?, last_of("right")?);
        let (first_done, alone) = if left < right {
            (left, "right")
        } else {
            (right, "left")
        };
        let (at, stage, n) =
            whole
                .iter()
                .enumerate()
                .skip(first_done)
                .find_map(|(i, e)| match e {
                    Event::Inference {
                        stage,
                        n,
                        branch: Some(b),
                        ..
                    } if b == alone => Some((i, stage.clone(), *n)),
                    _ => None,
                })?;
        let more = whole[at..]
            .iter()
            .any(|e| matches!(e, Event::StageStarted { branch: Some(b), .. } if b == alone));
        more.then_some((alone, stage, n))
    };
    let (seed, (alone, stage, n)) = (1..=40)
        .find_map(|seed| Some((seed, alone_at(&dual_run(seed, None, None))?)))
        .expect("a seed where one branch runs alone before its last stage");
    let first = dual_run(seed, Some((&stage, n)), None);
    assert_eq!(outcome(&first), "interrupted");
    // The done was the running branch's: recorded on it, and it ended the stage.
    let done: Vec<Option<String>> = first
        .iter()
        .filter_map(|e| match e {
            Event::Operator {
                action,
                branch,
                accepted: true,
                ..
            } if action == "done" => Some(branch.clone()),
            _ => None,
        })
        .collect();
    assert_eq!(done, [Some(alone.to_owned())]);
    assert!(first.iter().any(|e| matches!(e,
        Event::Transition { from, reason, branch: Some(b), .. }
            if *from == stage && reason == "operator" && b == alone)));
    // The resumed run takes the branch up after that stage: it never starts it again.
    let second = dual_run(seed, None, Some(&first));
    assert_eq!(outcome(&second), "success");
    let again: Vec<&Event> = second
        .iter()
        .filter(|e| matches!(e, Event::StageStarted { stage: s, .. } if *s == stage))
        .collect();
    assert!(
        again.is_empty(),
        "`{stage}` ran again after the resume: {again:?}"
    );
}
