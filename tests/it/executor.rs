//! The executor against a scripted VLA and a recording robot: gates, faults, interrupts, a
//! failing trace, and the branching hook (a guard added without touching the executor).

use std::collections::VecDeque;
use std::io;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use seqrun::compile::{Guard, GuardContext, Outcome, TaskGraph, compile};
use seqrun::exec::{
    Actions, Clock, Executor, Observation, Reply, Robot, RobotError, RunInfo, StopRequest, Vla,
    VlaError,
};
use seqrun::spec::load_bytes;
use seqrun::trace::{Event, GateDecision, Memory, RunOutcome, TraceSink, Tracer};

const TASK: &str = "task: t
defaults: {timeout_s: 5, actions_per_chunk: 2}
robot:
  dof: 2
  arms:
    left: {joints: [0], limits: [[-1, 1]]}
    right: {joints: [1], limits: [[-1, 1]]}
  home: [0, 0]
subtasks:
  - {id: a, prompt: A, arm: left}
  - {id: b, prompt: B, arm: right, on_failure: {retry: 1}}
  - {id: c, prompt: C, arm: both}
";

fn graph(text: &str) -> TaskGraph {
    let t = load_bytes("t.yaml", text.as_bytes()).unwrap_or_else(|e| panic!("{}", e.short()));
    compile(&t.task).unwrap()
}

#[derive(Clone, Default)]
struct TestClock(Arc<AtomicU64>);

impl TestClock {
    fn advance_ms(&self, ms: u64) {
        self.0.fetch_add(ms * 1_000_000, Ordering::Relaxed);
    }
}

impl Clock for TestClock {
    fn now(&self) -> Duration {
        Duration::from_nanos(self.0.load(Ordering::Relaxed))
    }

    async fn sleep(&self, d: Duration) {
        self.0.fetch_add(d.as_nanos() as u64, Ordering::Relaxed);
    }
}

/// Answers from a script; when it runs out, `p = 0` (done).
struct Script {
    replies: VecDeque<Result<Reply, VlaError>>,
    prompts: Arc<Mutex<Vec<String>>>,
    clock: TestClock,
}

fn reply(p: f64, marker: f32) -> Result<Reply, VlaError> {
    Ok(Reply {
        actions: Actions {
            horizon: 3,
            dof: 2,
            data: vec![marker; 6],
        },
        p: Some(p),
        features: None,
        outputs: Default::default(),
        extra: Default::default(),
    })
}

impl Vla for Script {
    async fn infer(&mut self, _: &Observation, prompt: &str) -> Result<Reply, VlaError> {
        self.clock.advance_ms(10);
        self.prompts.lock().unwrap().push(prompt.to_owned());
        let next = self.replies.pop_front().unwrap_or_else(|| reply(0.0, 0.0));
        match &next {
            // Script words: a VLA that never answers, and one that answers after 6 s.
            Err(e) if e.kind == "hang" => std::future::pending().await,
            Err(e) if e.kind == "slow" => {
                self.clock.advance_ms(6000);
                reply(0.9, 0.25)
            }
            _ => next,
        }
    }
}

/// Logs every command; fails `execute` when told to.
#[derive(Clone)]
struct Recorder {
    log: Arc<Mutex<Vec<String>>>,
    clock: TestClock,
    fail_execute_on: Option<f32>,
    state: Vec<f32>,
}

impl Robot for Recorder {
    async fn observe(&mut self) -> Result<Observation, RobotError> {
        Ok(Observation {
            state: self.state.clone(),
            images: vec![],
        })
    }
    async fn execute(&mut self, actions: &[f32], dof: usize) -> Result<(), RobotError> {
        self.clock.advance_ms(20 * (actions.len() / dof) as u64);
        // The state is all zeros, so a held arm adds nothing: the sum is the stage arm's value.
        let marker: f32 = actions[..dof].iter().sum();
        if Some(marker) == self.fail_execute_on {
            return Err(RobotError::new("driver", "arm overheated"));
        }
        self.log
            .lock()
            .unwrap()
            .push(format!("execute {}x{marker}", actions.len() / dof));
        Ok(())
    }
    async fn stop(&mut self) -> Result<(), RobotError> {
        self.log.lock().unwrap().push("stop".into());
        Ok(())
    }
    async fn home(&mut self, _: &[f32]) -> Result<(), RobotError> {
        self.clock.advance_ms(100);
        self.log.lock().unwrap().push("home".into());
        Ok(())
    }
}

struct Harness {
    log: Arc<Mutex<Vec<String>>>,
    prompts: Arc<Mutex<Vec<String>>>,
    memory: Memory,
    outcome: Result<seqrun::exec::RunResult, seqrun::exec::ExecError>,
}

fn run_with(
    g: &TaskGraph,
    replies: Vec<Result<Reply, VlaError>>,
    fail_execute_on: Option<f32>,
    extra_sink: Option<Box<dyn FnOnce(Tracer) -> Tracer>>,
    stop: Option<tokio::sync::watch::Receiver<Option<StopRequest>>>,
) -> Harness {
    run_observing(g, replies, fail_execute_on, extra_sink, stop, vec![0.0; 2])
}

/// `run_with` against a robot whose observed state is `state`.
fn run_observing(
    g: &TaskGraph,
    replies: Vec<Result<Reply, VlaError>>,
    fail_execute_on: Option<f32>,
    extra_sink: Option<Box<dyn FnOnce(Tracer) -> Tracer>>,
    stop: Option<tokio::sync::watch::Receiver<Option<StopRequest>>>,
    state: Vec<f32>,
) -> Harness {
    let clock = TestClock::default();
    let log = Arc::new(Mutex::new(Vec::new()));
    let prompts = Arc::new(Mutex::new(Vec::new()));
    let vla = Script {
        replies: replies.into(),
        prompts: prompts.clone(),
        clock: clock.clone(),
    };
    let robot = Recorder {
        log: log.clone(),
        clock: clock.clone(),
        fail_execute_on,
        state,
    };
    let memory = Memory::default();
    let mut tracer = Tracer::new().with(memory.clone());
    if let Some(f) = extra_sink {
        tracer = f(tracer);
    }
    let mut ex = Executor::new(g, vla, robot, clock, tracer);
    if let Some(rx) = stop {
        ex = ex.with_stop(rx);
    }
    let rt = tokio::runtime::Builder::new_current_thread()
        .build()
        .unwrap();
    let outcome = rt.block_on(ex.run(RunInfo::default()));
    Harness {
        log,
        prompts,
        memory,
        outcome,
    }
}

fn log(h: &Harness) -> Vec<String> {
    h.log.lock().unwrap().clone()
}

#[test]
fn low_p_stops_homes_and_switches_the_prompt_without_executing_its_chunk() {
    let g = graph(TASK);
    let h = run_with(
        &g,
        vec![
            reply(0.9, 0.25),
            reply(0.1, 0.5),
            reply(0.9, 0.75),
            reply(0.05, 0.875),
        ],
        None,
        None,
        None,
    );
    assert_eq!(h.outcome.as_ref().unwrap().outcome, RunOutcome::Success);
    // Chunks 2 and 4 came with p < 0.2: never executed. 2 of 3 actions per chunk are.
    assert_eq!(
        log(&h)[..6],
        [
            "execute 2x0.25",
            "stop",
            "home",
            "execute 2x0.75",
            "stop",
            "home"
        ]
    );
    assert_eq!(h.prompts.lock().unwrap()[..4], ["A", "A", "B", "B"]);
}

#[test]
fn malformed_replies_become_faults_naming_the_field_and_are_never_executed() {
    // One fault fails the stage, so each reply below meets a fresh attempt.
    let g = graph(&TASK.replace("defaults: {", "defaults: {faults: {max_consecutive: 1}, "));
    let mut nan = reply(0.9, 0.7).unwrap();
    nan.actions.data[3] = f32::NAN;
    let mut short = reply(0.9, 0.8).unwrap();
    short.actions.dof = 1;
    short.actions.data.truncate(3);
    let h = run_with(
        &g,
        vec![
            reply(0.0, 0.0), // a done
            Ok(nan),         // b attempt 1: fault, retried
            reply(1.5, 0.9), // b attempt 2: p out of range, no retry left: abort
            Ok(short),
        ],
        None,
        None,
        None,
    );
    let r = h.outcome.as_ref().unwrap();
    assert_eq!(r.outcome, RunOutcome::Aborted);
    assert_eq!(r.reason.as_deref(), Some("failure in b"));
    let faults: Vec<(String, Option<String>)> = h
        .memory
        .events()
        .into_iter()
        .filter_map(|e| match e {
            Event::Fault { field, message, .. } => Some((message, field)),
            _ => None,
        })
        .collect();
    assert_eq!(faults.len(), 2);
    assert_eq!(faults[0].1.as_deref(), Some("actions"));
    assert!(
        faults[0].0.contains("actions[1][1] is not finite"),
        "{}",
        faults[0].0
    );
    assert_eq!(faults[1].1.as_deref(), Some("p"));
    assert!(
        !log(&h).iter().any(|l| l.starts_with("execute")),
        "{:?}",
        log(&h)
    );
}

#[test]
fn robot_errors_fail_the_stage_with_a_robot_fault() {
    let g = graph(TASK);
    let h = run_with(&g, vec![reply(0.9, 0.5)], Some(0.5), None, None);
    let r = h.outcome.as_ref().unwrap();
    assert_eq!(r.outcome, RunOutcome::Aborted);
    let ev = h.memory.events();
    assert!(ev.iter().any(
        |e| matches!(e, Event::Fault { source, kind, .. } if source == "robot" && kind == "driver")
    ));
    assert_eq!(log(&h), ["stop", "home"]);
}

#[test]
fn debounce_holds_without_executing() {
    let g = graph(&TASK.replace("defaults: {", "defaults: {debounce: 2, "));
    let h = run_with(
        &g,
        vec![
            reply(0.1, 0.25),
            reply(0.9, 0.5),
            reply(0.1, 0.75),
            reply(0.1, 0.875),
        ],
        None,
        None,
        None,
    );
    let gates: Vec<GateDecision> = h
        .memory
        .events()
        .into_iter()
        .filter_map(|e| match e {
            Event::Inference { stage, gate, .. } if stage == "a" => Some(gate),
            _ => None,
        })
        .collect();
    use GateDecision::*;
    assert_eq!(gates, [Hold, Continue, Hold, Complete]);
    assert_eq!(log(&h)[..3], ["execute 2x0.5", "stop", "home"]);
}

#[test]
fn an_interrupt_stops_homes_and_closes_the_trace() {
    let g = graph(TASK);
    let (tx, rx) = tokio::sync::watch::channel(None);
    tx.send(Some(StopRequest::Interrupt("SIGINT".into())))
        .unwrap();
    let h = run_with(&g, vec![], None, None, Some(rx));
    let r = h.outcome.as_ref().unwrap();
    assert_eq!(r.outcome, RunOutcome::Interrupted);
    assert_eq!(log(&h), ["stop", "home"]);
    let ev = h.memory.events();
    assert!(
        matches!(ev.last(), Some(Event::RunFinished { outcome: RunOutcome::Interrupted, reason: Some(r), .. }) if r == "SIGINT")
    );
}

/// Fails every write after the first `ok` events, like a full disk.
struct FailingSink {
    ok: usize,
}

impl TraceSink for FailingSink {
    fn record(&mut self, _: &Event, _: &str) -> io::Result<()> {
        if self.ok == 0 {
            return Err(io::Error::other("disk full"));
        }
        self.ok -= 1;
        Ok(())
    }
}

#[test]
fn a_failing_trace_stops_the_run_and_makes_the_robot_safe() {
    let g = graph(TASK);
    let h = run_with(
        &g,
        vec![reply(0.9, 1.0); 10],
        None,
        Some(Box::new(|t: Tracer| t.with(FailingSink { ok: 4 }))),
        None,
    );
    let err = h.outcome.as_ref().unwrap_err();
    assert!(err.to_string().contains("disk full"), "{err}");
    let l = log(&h);
    assert_eq!(l[l.len() - 2..], ["stop", "home"]);
}

/// A guard a lab might add: skip ahead when a stage finished very quickly.
#[derive(Debug)]
struct FinishedFast {
    within: Duration,
}

impl Guard for FinishedFast {
    fn fires(&self, ctx: &GuardContext<'_>) -> bool {
        ctx.outcome == Outcome::Completed && ctx.elapsed < self.within
    }
    fn reason(&self) -> &str {
        "finished_fast"
    }
}

#[test]
fn a_new_guard_branches_without_changing_the_executor() {
    let mut g = graph(TASK);
    g.add_edge(
        "a",
        "c",
        Arc::new(FinishedFast {
            within: Duration::from_millis(50),
        }),
        -1,
    )
    .unwrap();
    // `a` completes on its first inference (10 ms): the new edge jumps over `b`.
    let h = run_with(&g, vec![reply(0.0, 0.0)], None, None, None);
    assert_eq!(h.outcome.as_ref().unwrap().outcome, RunOutcome::Success);
    let transitions: Vec<(String, String, String)> = h
        .memory
        .events()
        .into_iter()
        .filter_map(|e| match e {
            Event::Transition {
                from, to, reason, ..
            } => Some((from, to, reason)),
            _ => None,
        })
        .collect();
    assert_eq!(
        transitions,
        [
            ("a".into(), "c".into(), "finished_fast".into()),
            ("c".into(), "end".into(), "completion".into()),
        ]
    );
    // The graph renders the new edge too.
    assert!(seqrun::compile::render::dot(&g).contains("\"a\" -> \"c\" [label=\"finished_fast\""));
}

fn fault(kind: &str) -> Result<Reply, VlaError> {
    Err(VlaError::new(kind, "scripted"))
}

fn faults(h: &Harness) -> Vec<(String, u32)> {
    h.memory
        .events()
        .into_iter()
        .filter_map(|e| match e {
            Event::Fault {
                kind, consecutive, ..
            } => Some((kind, consecutive)),
            _ => None,
        })
        .collect()
}

fn t_of(h: &Harness, pick: impl Fn(&Event) -> bool) -> Vec<f64> {
    h.memory
        .events()
        .iter()
        .filter(|e| pick(e))
        .map(|e| serde_json::to_value(e).unwrap()["t_ms"].as_f64().unwrap())
        .collect()
}

#[test]
fn vla_faults_stop_the_robot_back_off_and_the_stage_resumes() {
    let g = graph(TASK);
    let h = run_with(
        &g,
        vec![
            reply(0.9, 0.25),
            fault("no_reply"),
            fault("no_reply"),
            reply(0.9, 0.5),
        ],
        None,
        None,
        None,
    );
    assert_eq!(h.outcome.as_ref().unwrap().outcome, RunOutcome::Success);
    assert_eq!(faults(&h), [("no_reply".into(), 1), ("no_reply".into(), 2)]);
    // Stopped once, at the first fault; no home until the stage completes.
    assert_eq!(
        log(&h)[..4],
        ["execute 2x0.25", "stop", "execute 2x0.5", "stop"]
    );
    // Backoff 0.2 s, then 0.4 s (plus 10 ms per inference).
    let f = t_of(&h, |e| matches!(e, Event::Fault { .. }));
    let resumed = t_of(
        &h,
        |e| matches!(e, Event::Inference { n: 2, stage, .. } if stage == "a"),
    );
    assert_eq!(f[1] - f[0], 210.0);
    assert_eq!(resumed[0] - f[1], 410.0);
}

#[test]
fn reaching_the_fault_limit_fails_the_stage_and_aborts_at_home() {
    let g = graph(TASK);
    let h = run_with(&g, vec![fault("no_reply"); 3], None, None, None);
    let r = h.outcome.as_ref().unwrap();
    assert_eq!(
        (r.outcome, r.reason.as_deref()),
        (RunOutcome::Aborted, Some("failure in a"))
    );
    assert_eq!(faults(&h).len(), 3);
    assert_eq!(log(&h), ["stop", "home"]);
}

#[test]
fn hold_at_the_limit_keeps_asking_until_the_vla_is_back() {
    let g = graph(&TASK.replace(
        "defaults: {",
        "defaults: {faults: {max_consecutive: 2, on_limit: hold, backoff_max_s: 1}, ",
    ));
    let mut script = vec![fault("disconnected"); 5];
    script.push(reply(0.9, 0.25));
    let h = run_with(&g, script, None, None, None);
    assert_eq!(h.outcome.as_ref().unwrap().outcome, RunOutcome::Success);
    let holds: Vec<Event> = h
        .memory
        .events()
        .into_iter()
        .filter(|e| matches!(e, Event::Hold { .. }))
        .collect();
    assert_eq!(holds.len(), 1, "one hold event when the limit is reached");
    assert_eq!(faults(&h).len(), 5);
    assert_eq!(log(&h)[..2], ["stop", "execute 2x0.25"]);
}

#[test]
fn a_reply_after_the_timeout_is_ignored_and_a_silent_vla_times_out() {
    let g = graph(&TASK.replace("defaults: {", "defaults: {faults: {max_consecutive: 1}, "));
    let h = run_with(&g, vec![fault("slow")], None, None, None);
    assert_eq!(faults(&h), [("late".into(), 1)]);
    assert!(
        !log(&h).iter().any(|l| l.starts_with("execute")),
        "{:?}",
        log(&h)
    );
    let h = run_with(&g, vec![fault("hang")], None, None, None);
    assert_eq!(faults(&h), [("timeout".into(), 1)]);
    assert_eq!(h.outcome.as_ref().unwrap().outcome, RunOutcome::Aborted);
}

#[test]
fn actions_beyond_the_limits_are_clamped_and_the_other_arm_holds_before_the_robot_sees_them() {
    let g = graph(TASK);
    // 5.0 on both joints: joint 0 (left, the stage's arm) is clamped to its limit 1.0, joint 1
    // (the right arm) holds its observed position 0.
    let h = run_with(&g, vec![reply(0.9, 5.0)], None, None, None);
    assert_eq!(log(&h)[0], "execute 2x1");
    let safety = h
        .memory
        .events()
        .into_iter()
        .find_map(|e| match e {
            Event::Actions { safety, .. } => safety,
            _ => None,
        })
        .expect("the interventions are in the trace");
    assert_eq!(
        (safety.clamped_steps, safety.max_clamp, safety.held_steps),
        (2, 4.0, 2)
    );
}

#[test]
fn the_rules_measure_from_the_states_first_dof_values_when_the_robot_reports_more() {
    let g = graph(TASK);
    // Two positions, then a value the robot measures besides (say a gripper's opening): the
    // right arm holds its observed 0.5, not home's 0, and the left is clamped to 1.0 as before.
    let h = run_observing(
        &g,
        vec![reply(0.9, 5.0)],
        None,
        None,
        None,
        vec![0.0, 0.5, 7.0],
    );
    assert_eq!(log(&h)[0], "execute 2x1.5");
    // Shorter than the robot's joints: nothing to measure from but home.
    let h = run_observing(&g, vec![reply(0.9, 5.0)], None, None, None, vec![0.5]);
    assert_eq!(log(&h)[0], "execute 2x1");
}
