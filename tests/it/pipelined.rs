//! Pipelined inference: the next inference is asked while a chunk executes, a low `p` stops
//! the robot in the middle of a chunk, a reply still in flight when its stage ends is never
//! executed, and on the simulator the robot stops sooner than with synchronous chunking.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use seqrun::compile::{TaskGraph, compile};
use seqrun::exec::{Actions, Clock, Executor, Observation, Reply, Robot, RobotError, RunInfo, Vla};
use seqrun::exec::{RunResult, VlaError};
use seqrun::sim::{self, SimClock, SimConfig, Truth};
use seqrun::spec::load_bytes;
use seqrun::trace::{Event, GateDecision, Memory, RunOutcome, Tracer};

const TASK: &str = "task: t
defaults: {timeout_s: 5, actions_per_chunk: 25, inference: pipelined}
robot:
  dof: 2
  arms:
    left: {joints: [0], limits: [[-1, 1]]}
    right: {joints: [1], limits: [[-1, 1]]}
  home: [0, 0]
subtasks:
  - {id: a, prompt: A, arm: both}
  - {id: b, prompt: B, arm: both}
";

fn graph(text: &str) -> TaskGraph {
    let t = load_bytes("t.yaml", text.as_bytes()).unwrap_or_else(|e| panic!("{}", e.short()));
    compile(&t.task).unwrap()
}

/// Per prompt, the `p` of each successive reply (then 0: done); each reply takes `latency`.
/// Row `k` of a chunk is `[marker, k / 100]`, the marker naming the prompt and the request.
struct Scripted {
    script: HashMap<String, Vec<f64>>,
    asked: HashMap<String, usize>,
    latency: Duration,
    clock: SimClock,
    /// Requests that were answered, by prompt.
    answered: Arc<Mutex<Vec<String>>>,
}

fn marker(prompt: &str, request: usize) -> f32 {
    let base = if prompt == "A" { 0.1 } else { 0.5 };
    base + request as f32 * 0.001
}

impl Vla for Scripted {
    async fn infer(&mut self, _: &Observation, prompt: &str) -> Result<Reply, VlaError> {
        let n = self.asked.entry(prompt.to_owned()).or_default();
        *n += 1;
        let request = *n;
        let p = self.script[prompt].get(request - 1).copied().unwrap_or(0.0);
        self.clock.until(self.clock.now() + self.latency).await;
        self.answered.lock().unwrap().push(prompt.to_owned());
        let data = (0..50)
            .flat_map(|k| [marker(prompt, request), k as f32 / 100.0])
            .collect();
        Ok(Reply {
            actions: Actions {
                horizon: 50,
                dof: 2,
                data,
            },
            p: Some(p),
            features: None,
            outputs: Default::default(),
            extra: Default::default(),
        })
    }
}

#[derive(Debug, Clone, PartialEq)]
enum Cmd {
    Row { t_ms: u64, row: Vec<f32> },
    Stop { t_ms: u64 },
    Home,
}

/// Executes each row in 20 ms of virtual time and logs every command.
#[derive(Clone)]
struct Logger {
    clock: SimClock,
    log: Arc<Mutex<Vec<Cmd>>>,
}

impl Robot for Logger {
    async fn observe(&mut self) -> Result<Observation, RobotError> {
        Ok(Observation {
            state: vec![0.0; 2],
            images: vec![],
        })
    }
    async fn execute(&mut self, actions: &[f32], dof: usize) -> Result<(), RobotError> {
        for row in actions.chunks_exact(dof) {
            self.clock.advance(Duration::from_millis(20));
            let t_ms = self.clock.now().as_millis() as u64;
            self.log.lock().unwrap().push(Cmd::Row {
                t_ms,
                row: row.to_vec(),
            });
        }
        Ok(())
    }
    async fn stop(&mut self) -> Result<(), RobotError> {
        let t_ms = self.clock.now().as_millis() as u64;
        self.log.lock().unwrap().push(Cmd::Stop { t_ms });
        Ok(())
    }
    async fn home(&mut self, _: &[f32]) -> Result<(), RobotError> {
        self.clock.advance(Duration::from_millis(500));
        self.log.lock().unwrap().push(Cmd::Home);
        Ok(())
    }
}

struct Outcome {
    result: RunResult,
    events: Vec<Event>,
    log: Vec<Cmd>,
    answered: Vec<String>,
}

fn run(text: &str, script: &[(&str, &[f64])], latency_ms: u64) -> Outcome {
    let g = graph(text);
    let clock = SimClock::default();
    let answered = Arc::new(Mutex::new(Vec::new()));
    let vla = Scripted {
        script: script
            .iter()
            .map(|(k, v)| ((*k).to_owned(), v.to_vec()))
            .collect(),
        asked: HashMap::new(),
        latency: Duration::from_millis(latency_ms),
        clock: clock.clone(),
        answered: answered.clone(),
    };
    let log = Arc::new(Mutex::new(Vec::new()));
    let robot = Logger {
        clock: clock.clone(),
        log: log.clone(),
    };
    let memory = Memory::default();
    let tracer = Tracer::new().with(memory.clone());
    let mut ex = Executor::new(&g, vla, robot, clock, tracer);
    let rt = tokio::runtime::Builder::new_current_thread()
        .build()
        .unwrap();
    let result = rt.block_on(ex.run(RunInfo::default())).unwrap();
    Outcome {
        result,
        events: memory.events(),
        log: log.lock().unwrap().clone(),
        answered: answered.lock().unwrap().clone(),
    }
}

/// The rows executed between the start and the first stop after `from` commands.
fn rows_until_stop(log: &[Cmd], from: usize) -> (Vec<(u64, Vec<f32>)>, Option<u64>) {
    let mut rows = Vec::new();
    for c in &log[from..] {
        match c {
            Cmd::Row { t_ms, row } => rows.push((*t_ms, row.clone())),
            Cmd::Stop { t_ms } => return (rows, Some(*t_ms)),
            Cmd::Home => {}
        }
    }
    (rows, None)
}

#[test]
fn a_low_p_stops_the_robot_in_the_middle_of_a_chunk() {
    // Stage a: two replies in progress, then p = 0.1; 100 ms per inference, 20 ms per action.
    let o = run(TASK, &[("A", &[0.9, 0.9, 0.1]), ("B", &[0.1])], 100);
    assert_eq!(o.result.outcome, RunOutcome::Success);
    let (rows, stop) = rows_until_stop(&o.log, 0);
    // Reply 1 at 100 ms (the robot waits for the first one); replies 2 and 3 each come after
    // five actions, while the robot executes; the third stops it at 300 ms.
    assert_eq!(stop, Some(300));
    assert_eq!(rows.len(), 10, "{rows:?}");
    // Far fewer than the 25 actions of a chunk: stopped in its middle.
    let times: Vec<u64> = rows.iter().map(|r| r.0).collect();
    assert_eq!(times, (6..=15).map(|k| k * 20).collect::<Vec<u64>>());
    // Rows 0-4 of chunk 1, then chunk 2 from its row 5: the five actions executed while it
    // was computed are skipped.
    let expected: Vec<Vec<f32>> = (0..5)
        .map(|k| vec![marker("A", 1), k as f32 / 100.0])
        .chain((5..10).map(|k| vec![marker("A", 2), k as f32 / 100.0]))
        .collect();
    let got: Vec<Vec<f32>> = rows.into_iter().map(|r| r.1).collect();
    assert_eq!(got, expected);
    // p was checked three times within the first chunk's 25 actions.
    let gates: Vec<GateDecision> = o
        .events
        .iter()
        .filter_map(|e| match e {
            Event::Inference { stage, gate, .. } if stage == "a" => Some(*gate),
            _ => None,
        })
        .collect();
    assert_eq!(
        gates,
        [
            GateDecision::Continue,
            GateDecision::Continue,
            GateDecision::Complete
        ]
    );
    // The trace counts the actions of each chunk as they were executed.
    let steps: Vec<usize> = o
        .events
        .iter()
        .filter_map(|e| match e {
            Event::Actions { stage, steps, .. } if stage == "a" => Some(*steps),
            _ => None,
        })
        .collect();
    assert_eq!(steps, [5, 5]);
}

#[test]
fn a_reply_in_flight_when_its_stage_ends_is_never_executed() {
    // Stage a never completes and times out after 0.5 s, with a request in flight; the run
    // skips to b, whose replies must be the only ones executed from then on.
    let text = TASK.replace(
        "  - {id: a, prompt: A, arm: both}",
        "  - {id: a, prompt: A, arm: both, timeout_s: 0.5, on_timeout: skip}",
    );
    let o = run(
        &text,
        &[("A", &[0.9; 100]), ("B", &[0.9, 0.9, 0.9, 0.05])],
        100,
    );
    assert_eq!(o.result.outcome, RunOutcome::Failed, "a was skipped");
    let (rows_a, stop_a) = rows_until_stop(&o.log, 0);
    let stop_a = stop_a.expect("a stops");
    assert!(rows_a.iter().all(|(_, r)| r[0] < 0.5), "{rows_a:?}");
    // Every row after a's stop comes from a reply about B.
    let after: Vec<&Cmd> = o
        .log
        .iter()
        .skip_while(|c| !matches!(c, Cmd::Stop { .. }))
        .collect();
    for c in &after {
        if let Cmd::Row { row, .. } = c {
            assert!(row[0] >= 0.5, "a row of stage a after its stop: {row:?}");
        }
    }
    assert!(after.iter().any(|c| matches!(c, Cmd::Row { .. })));
    // The request in flight at a's timeout was dropped: asked, never answered, recorded.
    let dropped: Vec<&Event> = o
        .events
        .iter()
        .filter(|e| matches!(e, Event::Dropped { .. }))
        .collect();
    assert_eq!(dropped.len(), 1, "{dropped:?}");
    let Event::Dropped {
        stage,
        t_ms,
        waited_ms,
        ..
    } = dropped[0]
    else {
        unreachable!()
    };
    assert_eq!(stage, "a");
    assert_eq!(*t_ms, stop_a as f64);
    assert!(*waited_ms > 0.0 && *waited_ms <= 100.0, "{waited_ms}");
    let inferences_a = o
        .events
        .iter()
        .filter(|e| matches!(e, Event::Inference { stage, .. } if stage == "a"))
        .count();
    let answered_a = o.answered.iter().filter(|p| *p == "A").count();
    assert_eq!(answered_a, inferences_a);
    // The stop came within one action of the timeout, and the trace records a's actions
    // before it, as they happened.
    assert!((500..=520).contains(&stop_a), "{stop_a}");
    let position = |f: &dyn Fn(&Event) -> bool| o.events.iter().rposition(f).unwrap();
    let last_actions = position(&|e| matches!(e, Event::Actions { stage, .. } if stage == "a"));
    let stop = position(&|e| matches!(e, Event::Stop { stage, .. } if stage == "a"));
    assert!(last_actions < stop);
    let steps_a: usize = o
        .events
        .iter()
        .map(|e| match e {
            Event::Actions { stage, steps, .. } if stage == "a" => *steps,
            _ => 0,
        })
        .sum();
    assert_eq!(steps_a, rows_a.len());
}

#[test]
fn the_stage_timeout_and_a_low_p_reply_are_checked_between_actions() {
    // Every reply of a continues; with 60 ms per inference three actions fit in each.
    let o = run(
        TASK,
        &[("A", &[0.9, 0.9, 0.9, 0.9, 0.15]), ("B", &[0.1])],
        60,
    );
    let (rows, stop) = rows_until_stop(&o.log, 0);
    // Replies at 60, 120, ..., 300 ms; each after three actions of 20 ms.
    assert_eq!(stop, Some(300));
    assert_eq!(rows.len(), 12);
    assert_eq!(o.result.outcome, RunOutcome::Success);
}

fn candy(inference: &str) -> TaskGraph {
    let text = std::fs::read_to_string("tasks/candy.yaml")
        .unwrap()
        .replace(
            "defaults:\n",
            &format!("defaults:\n  inference: {inference}\n"),
        );
    graph(&text)
}

fn sim_run(g: &TaskGraph, seed: u64) -> (RunResult, Truth, Vec<Event>) {
    let memory = Memory::default();
    let tracer = Tracer::new().with(memory.clone());
    let cfg = SimConfig {
        seed,
        image_height: 8,
        image_width: 8,
        ..SimConfig::default()
    };
    let rt = tokio::runtime::Builder::new_current_thread()
        .build()
        .unwrap();
    let (r, t) = rt
        .block_on(sim::run(g, cfg, tracer, RunInfo::default(), None))
        .unwrap();
    (r, t, memory.events())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

#[test]
fn on_the_simulator_pipelining_stops_sooner_with_no_more_sequence_errors() {
    let sync = candy("synchronous");
    let piped = candy("pipelined");
    let mut latency = (Vec::new(), Vec::new());
    let mut undone = (0, 0);
    let mut steps_per_inference = (Vec::new(), Vec::new());
    for seed in 0..30 {
        for (g, lat, und, spi) in [
            (
                &sync,
                &mut latency.0,
                &mut undone.0,
                &mut steps_per_inference.0,
            ),
            (
                &piped,
                &mut latency.1,
                &mut undone.1,
                &mut steps_per_inference.1,
            ),
        ] {
            let (r, truth, events) = sim_run(g, seed);
            assert_eq!(r.outcome, RunOutcome::Success, "seed {seed}");
            assert_eq!(truth.stop_latency.len(), 6, "seed {seed}: {truth:?}");
            lat.extend(truth.stop_latency.iter().map(|(_, d)| d.as_secs_f64()));
            *und += truth.left_undone.len();
            let steps: usize = events
                .iter()
                .map(|e| match e {
                    Event::Actions { steps, .. } => *steps,
                    _ => 0,
                })
                .sum();
            spi.push(steps as f64 / r.inferences as f64);
            // After a stage's stop, nothing of it is executed.
            let mut stopped: Option<&str> = None;
            for e in &events {
                match e {
                    Event::Stop { stage, .. } => stopped = Some(stage),
                    Event::StageStarted { .. } => stopped = None,
                    Event::Actions { stage, .. } => assert_ne!(Some(stage.as_str()), stopped),
                    _ => {}
                }
            }
        }
    }
    let (s, p) = (median(latency.0.clone()), median(latency.1.clone()));
    assert!(
        p < 0.5 * s,
        "median stop latency: synchronous {s} s, pipelined {p} s"
    );
    // One inference (86 ms) and one action (20 ms) bound how late a pipelined stop can be.
    assert!(latency.1.iter().all(|&l| l <= 0.086 * 2.0 + 0.02 + 1e-9));
    assert!(undone.1 <= undone.0, "sequence errors: {undone:?}");
    // p is checked several times per chunk: about 5 actions per inference, not 25.
    assert!(median(steps_per_inference.1) < 8.0);
    assert!(median(steps_per_inference.0) > 20.0);
}

#[test]
fn a_vla_that_answers_at_once_still_moves_the_robot() {
    // Replies take no time at all: each one is in before the next action could be sent, yet
    // one action of every chunk is executed. Each chunk after the first starts at its action
    // 1: one action was executed between its observation and its reply.
    let o = run(TASK, &[("A", &[0.9; 10]), ("B", &[0.1])], 0);
    assert_eq!(o.result.outcome, RunOutcome::Success);
    let (rows, _) = rows_until_stop(&o.log, 0);
    assert_eq!(rows.len(), 10);
    for (k, (_, row)) in rows.iter().enumerate() {
        let first = if k == 0 { 0.0 } else { 0.01 };
        assert_eq!(row, &vec![marker("A", k + 1), first], "action {k}");
    }
}
