//! The operator in the loop on the simulator, in this process: pause and resume (the gate
//! state kept, paused time not stage time), skip, redo, goto, done (handover), abort,
//! confirmations with and without an operator, requests that do not fit the state, and the
//! same per branch in a parallel region. Requests are sent by a trace sink when a given event
//! is recorded, or by a script on the simulator's clock, so every run is deterministic.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use seqrun::analysis::Summary;
use seqrun::compile::compile;
use seqrun::exec::operator::{self, Ack, Action, OperatorHandle, Request};
use seqrun::exec::{Clock, Executor, RunInfo, RunResult};
use seqrun::sim::{Sim, SimConfig};
use seqrun::spec::load_path;
use seqrun::trace::{Event, Memory, RunOutcome, TraceSink, Tracer};
use tokio::sync::oneshot;

use crate::common::seed;

type Trigger = Box<dyn Fn(&Event) -> bool + Send>;
/// A request to send, taken when sent.
type Pending = Option<(Action, Option<String>)>;

/// Sends a request the first time an event matches; keeps the answers.
struct OnEvent {
    rules: Vec<(Trigger, Pending)>,
    handle: OperatorHandle,
    acks: Arc<Mutex<Vec<oneshot::Receiver<Ack>>>>,
}

impl TraceSink for OnEvent {
    fn record(&mut self, event: &Event, _: &str) -> std::io::Result<()> {
        for (when, what) in &mut self.rules {
            if what.is_some() && when(event) {
                let (action, branch) = what.take().unwrap();
                let (mut req, rx) = Request::new(action, "test");
                req.branch = branch;
                let _ = self.handle.send(req);
                self.acks.lock().unwrap().push(rx);
            }
        }
        Ok(())
    }
}

/// The `n`-th inference of `stage`.
fn nth_inference(stage: &'static str, n: u32) -> Trigger {
    Box::new(move |e| matches!(e, Event::Inference { stage: s, n: k, .. } if s == stage && *k == n))
}

fn started(stage: &'static str) -> Trigger {
    Box::new(move |e| matches!(e, Event::StageStarted { stage: s, .. } if s == stage))
}

fn confirmation(stage: &'static str) -> Trigger {
    Box::new(move |e| matches!(e, Event::Confirmation { stage: s, .. } if s == stage))
}

struct Operated {
    events: Vec<Event>,
    result: RunResult,
    summary: Summary,
    acks: Vec<Ack>,
}

/// Runs `task` on the simulator with these requests; `script` may also send some on the
/// simulator's clock.
fn operated<F, Fut>(
    task: &str,
    cfg: SimConfig,
    rules: Vec<(Trigger, Action, Option<&str>)>,
    script: F,
) -> Operated
where
    F: FnOnce(OperatorHandle, seqrun::sim::SimClock, Memory) -> Fut,
    Fut: std::future::Future<Output = ()>,
{
    operated_and_stopped(task, cfg, rules, Vec::new(), script)
}

/// Sends a stop request (Ctrl-C, e-stop) the first time an event matches.
struct StopOn {
    rules: Vec<(Trigger, Option<seqrun::exec::StopRequest>)>,
    tx: tokio::sync::watch::Sender<Option<seqrun::exec::StopRequest>>,
}

impl TraceSink for StopOn {
    fn record(&mut self, event: &Event, _: &str) -> std::io::Result<()> {
        for (when, req) in &mut self.rules {
            if req.is_some() && when(event) {
                let _ = self.tx.send(req.take());
            }
        }
        Ok(())
    }
}

/// As [`operated`], with stop requests sent on events too.
fn operated_and_stopped<F, Fut>(
    task: &str,
    cfg: SimConfig,
    rules: Vec<(Trigger, Action, Option<&str>)>,
    stops: Vec<(Trigger, seqrun::exec::StopRequest)>,
    script: F,
) -> Operated
where
    F: FnOnce(OperatorHandle, seqrun::sim::SimClock, Memory) -> Fut,
    Fut: std::future::Future<Output = ()>,
{
    let loaded = load_path(task.as_ref()).unwrap();
    let graph = compile(&loaded.task).unwrap();
    let memory = Memory::default();
    let (handle, requests) = operator::channel();
    let acks = Arc::new(Mutex::new(Vec::new()));
    let tracer = Tracer::new().with(memory.clone()).with(OnEvent {
        rules: rules
            .into_iter()
            .map(|(t, a, b)| (t, Some((a, b.map(str::to_owned)))))
            .collect(),
        handle: handle.clone(),
        acks: acks.clone(),
    });
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(None);
    let tracer = tracer.with(StopOn {
        rules: stops.into_iter().map(|(t, r)| (t, Some(r))).collect(),
        tx: stop_tx,
    });
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let sim = Sim::new(&graph, cfg, Some(tracer.clone()));
    let clock = sim.clock.clone();
    let result = rt.block_on(async {
        let mut ex = Executor::new(&graph, sim.vla, sim.robot, sim.clock, tracer)
            .with_operator(requests)
            .with_stop(stop_rx);
        let script = script(handle, clock, memory.clone());
        let run = ex.run(RunInfo::default());
        tokio::pin!(run);
        tokio::pin!(script);
        // The script may end first; the run goes on alone.
        let mut script_done = false;
        loop {
            tokio::select! {
                biased;
                r = &mut run => break r.unwrap(),
                () = &mut script, if !script_done => script_done = true,
            }
        }
    });
    let events = memory.events();
    let acks = acks
        .lock()
        .unwrap()
        .drain(..)
        .map(|mut rx| rx.try_recv().expect("every request was answered"))
        .collect();
    Operated {
        summary: Summary::from_events(&events),
        events,
        result,
        acks,
    }
}

/// Waits on the simulator's clock until the trace holds `n` events for which `f` holds.
async fn seen(
    clock: &seqrun::sim::SimClock,
    memory: &Memory,
    n: usize,
    f: impl Fn(&Event) -> bool,
) {
    loop {
        clock.sleep(Duration::from_millis(10)).await;
        if memory.events().iter().filter(|e| f(e)).count() >= n {
            return;
        }
    }
}

/// An accepted request for `action`.
fn accepted(action: &'static str) -> impl Fn(&Event) -> bool {
    move |e| matches!(e, Event::Operator { action: a, accepted: true, .. } if a == action)
}

/// Sends `action` from a script and waits for its answer.
async fn ask(handle: &OperatorHandle, action: Action) -> Ack {
    let (req, ack) = Request::new(action, "script");
    handle.send(req).unwrap();
    ack.await.unwrap()
}

fn no_script(_: OperatorHandle, _: seqrun::sim::SimClock, _: Memory) -> std::future::Ready<()> {
    std::future::ready(())
}

fn transitions(r: &Operated) -> Vec<(String, String, String)> {
    r.events
        .iter()
        .filter_map(|e| match e {
            Event::Transition {
                from, to, reason, ..
            } => Some((from.clone(), to.clone(), reason.clone())),
            _ => None,
        })
        .collect()
}

fn operator_events(r: &Operated) -> Vec<(String, bool, Option<String>)> {
    r.events
        .iter()
        .filter_map(|e| match e {
            Event::Operator {
                action,
                accepted,
                state,
                error,
                ..
            } => Some((action.clone(), *accepted, error.clone().or(state.clone()))),
            _ => None,
        })
        .collect()
}

fn t(s: &str) -> (String, String, String) {
    let mut p = s.split(' ');
    let (a, b, c) = (p.next().unwrap(), p.next().unwrap(), p.next().unwrap());
    (a.into(), b.into(), c.into())
}

#[test]
fn done_hands_a_stage_over_and_the_run_completes() {
    let r = operated(
        "tasks/candy.yaml",
        seed(1),
        vec![(nth_inference("kinder#1", 2), Action::Done, None)],
        no_script,
    );
    assert_eq!(r.result.outcome, RunOutcome::Success);
    let tr = transitions(&r);
    assert_eq!(tr[1], t("kinder#1 kinder#2 operator"), "{tr:?}");
    assert_eq!(tr[0].2, "completion");
    assert_eq!(r.acks[0].state.as_deref(), Some("homing"));
    assert!(r.acks[0].ok);
    // The robot stopped for the operator, then went home, before the transition.
    let k = r
        .events
        .iter()
        .position(|e| matches!(e, Event::Operator { action, .. } if action == "done"))
        .unwrap();
    assert!(
        matches!(&r.events[k + 1], Event::Stop { reason, stage, .. } if reason == "operator" && stage == "kinder#1")
    );
    assert!(matches!(&r.events[k + 2], Event::Home { .. }));
    // Handed over: it counts as done.
    assert_eq!(r.result.completed, 6);
}

#[test]
fn pause_stops_at_once_keeps_the_gate_and_paused_time_is_not_stage_time() {
    // Paused at gummies' second reply, resumed 30 s later (the stage's timeout is 60 s).
    let paused = |handle: OperatorHandle, clock: seqrun::sim::SimClock, memory: Memory| async move {
        seen(&clock, &memory, 1, accepted("pause")).await;
        clock.sleep(Duration::from_secs(30)).await;
        ask(&handle, Action::Resume).await;
    };
    let base = operated("tasks/candy.yaml", seed(1), vec![], no_script);
    let r = operated(
        "tasks/candy.yaml",
        seed(1),
        vec![(nth_inference("gummies", 2), Action::Pause, None)],
        paused,
    );
    assert_eq!(r.result.outcome, RunOutcome::Success);
    let ops = operator_events(&r);
    assert_eq!(
        ops,
        [
            ("pause".into(), true, Some("paused".into())),
            ("resume".into(), true, Some("running".into()))
        ]
    );
    let k = r
        .events
        .iter()
        .position(|e| matches!(e, Event::Operator { action, .. } if action == "pause"))
        .unwrap();
    // Stopped at once, no home.
    assert!(matches!(&r.events[k + 1], Event::Stop { reason, .. } if reason == "pause"));
    let resumed = r
        .events
        .iter()
        .position(|e| matches!(e, Event::Operator { action, .. } if action == "resume"))
        .unwrap();
    assert!(
        !r.events[k..resumed].iter().any(|e| matches!(
            e,
            Event::Home { .. } | Event::Inference { .. } | Event::Actions { .. }
        )),
        "nothing moved or was asked while paused"
    );
    let t_of = |i: usize| match &r.events[i] {
        Event::Operator { t_ms, .. } => *t_ms,
        _ => unreachable!(),
    };
    assert!(t_of(resumed) - t_of(k) >= 30_000.0);
    // The same attempt: inference numbers go on, no second stage_started.
    let gummies_starts = r
        .events
        .iter()
        .filter(|e| matches!(e, Event::StageStarted { stage, .. } if stage == "gummies"))
        .count();
    assert_eq!(gummies_starts, 1);
    assert!(matches!(
        &r.events[resumed + 1..]
            .iter()
            .find(|e| matches!(e, Event::Inference { .. })),
        Some(Event::Inference { n: 3, .. })
    ));
    // Paused time is not stage time: gummies' transition is about as long as without the pause.
    let dur = |o: &Operated| {
        o.events
            .iter()
            .find_map(|e| match e {
                Event::Transition {
                    from, duration_ms, ..
                } if from == "gummies" => Some(*duration_ms),
                _ => None,
            })
            .unwrap()
    };
    assert!(
        (dur(&r) - dur(&base)).abs() < 2_000.0,
        "{} vs {}",
        dur(&r),
        dur(&base)
    );
    assert!(r.summary.operator_actions == 2 && r.summary.operator_refused == 0);
}

#[test]
fn skip_goes_on_but_the_run_does_not_succeed() {
    let r = operated(
        "tasks/candy.yaml",
        seed(2),
        vec![(nth_inference("snickers#1", 1), Action::Skip, None)],
        no_script,
    );
    let tr = transitions(&r);
    assert!(tr.contains(&t("snickers#1 snickers#2 skipped")), "{tr:?}");
    assert_eq!(r.result.outcome, RunOutcome::Failed);
    assert_eq!(
        r.result.reason.as_deref(),
        Some("stages skipped: snickers#1 (skipped by the operator)")
    );
    assert_eq!(r.result.completed, 5);
}

#[test]
fn redo_runs_the_stage_again_from_home_as_its_next_attempt() {
    let r = operated(
        "tasks/candy.yaml",
        seed(3),
        vec![(nth_inference("gummies", 3), Action::Redo, None)],
        no_script,
    );
    assert_eq!(r.result.outcome, RunOutcome::Success);
    assert_eq!(transitions(&r)[0], t("gummies gummies redo"));
    let attempts: Vec<u32> = r
        .events
        .iter()
        .filter_map(|e| match e {
            Event::StageStarted { stage, attempt, .. } if stage == "gummies" => Some(*attempt),
            _ => None,
        })
        .collect();
    assert_eq!(attempts, [1, 2]);
}

#[test]
fn goto_jumps_to_a_stage_and_an_unknown_one_is_refused_with_a_suggestion() {
    let r = operated(
        "tasks/candy.yaml",
        seed(4),
        vec![
            (
                nth_inference("gummies", 1),
                Action::Goto("snicker#1".into()),
                None,
            ),
            (
                nth_inference("gummies", 2),
                Action::Goto("snickers#1".into()),
                None,
            ),
        ],
        no_script,
    );
    let ops = operator_events(&r);
    assert_eq!(ops[0].0, "goto");
    assert!(!ops[0].1);
    assert_eq!(
        ops[0].2.as_deref(),
        Some("no stage `snicker#1`; did you mean `snickers#1`?")
    );
    assert!(!r.acks[0].ok && r.acks[0].error.as_deref().unwrap().contains("snickers#1"));
    // The refused request changed nothing: gummies went on to its second reply.
    assert!(ops[1].1);
    assert_eq!(transitions(&r)[0], t("gummies snickers#1 goto"));
    // Like a rule's jump: the stages jumped over are not run, and the run reaches its end.
    assert_eq!(r.result.outcome, RunOutcome::Success);
    assert_eq!(r.result.completed, 3);
    assert!(
        !r.events
            .iter()
            .any(|e| matches!(e, Event::StageStarted { stage, .. } if stage.starts_with("kinder")))
    );
}

#[test]
fn abort_stops_sends_home_and_ends_the_run_aborted() {
    let r = operated(
        "tasks/candy.yaml",
        seed(5),
        vec![(nth_inference("kinder#2", 2), Action::Abort, None)],
        no_script,
    );
    assert_eq!(r.result.outcome, RunOutcome::Aborted);
    assert_eq!(r.result.reason.as_deref(), Some("operator abort (test)"));
    let n = r.events.len();
    assert!(matches!(&r.events[n - 2], Event::Home { stage, .. } if stage == "kinder#2"));
    assert!(matches!(&r.events[n - 1], Event::RunFinished { .. }));
}

#[test]
fn requests_that_do_not_fit_are_refused_and_change_nothing() {
    let base = operated("tasks/candy.yaml", seed(6), vec![], no_script);
    let r = operated(
        "tasks/candy.yaml",
        seed(6),
        vec![
            (nth_inference("gummies", 1), Action::Resume, None),
            (nth_inference("gummies", 2), Action::Confirm, None),
            (nth_inference("kinder#1", 1), Action::Reject, Some("left")),
        ],
        no_script,
    );
    let ops = operator_events(&r);
    assert_eq!(
        ops,
        [
            (
                "resume".into(),
                false,
                Some("`gummies` is not paused".into())
            ),
            (
                "confirm".into(),
                false,
                Some("`gummies` is not waiting for a confirmation".into())
            ),
            (
                "reject".into(),
                false,
                Some("no parallel region is running: leave out the branch".into())
            ),
        ]
    );
    assert!(r.acks.iter().all(|a| !a.ok && a.error.is_some()));
    // Apart from the refusals, the run is the one without them, event for event.
    let rest: Vec<&Event> = r
        .events
        .iter()
        .filter(|e| !matches!(e, Event::Operator { .. }))
        .collect();
    assert_eq!(rest.len(), base.events.len());
    for (a, b) in rest.iter().zip(&base.events) {
        assert_eq!(*a, b);
    }
}

/// Candy whose kinder stages ask the operator to confirm, with these extra settings.
fn candy_confirming(dir: &std::path::Path, extra: &str) -> String {
    let text = std::fs::read_to_string("tasks/candy.yaml")
        .unwrap()
        .replace(
            "    arm: left\n    repeat: 2\n",
            &format!("    arm: left\n    repeat: 2\n    confirm: operator\n{extra}"),
        );
    assert!(text.contains("confirm: operator"));
    let path = dir.join("candy.yaml");
    std::fs::write(&path, text).unwrap();
    path.to_str().unwrap().to_owned()
}

#[test]
fn without_an_operator_a_confirmation_aborts_by_default_and_proceeds_if_told() {
    let dir = tempfile::tempdir().unwrap();
    let task = candy_confirming(dir.path(), "");
    // No operator channel at all: the simulator run of `seqrun run` without a console.
    let r = crate::common::run(&task, seed(1));
    assert_eq!(r.result.outcome, RunOutcome::Aborted);
    assert_eq!(
        r.result.reason.as_deref(),
        Some("no operator confirmed `kinder#1`")
    );
    assert!(r.events.iter().any(|e| matches!(e, Event::NoOperator { then, reason, .. } if then == "abort" && reason == "no operator channel")));
    // An operator channel nobody answers: the timeout, then `proceed`.
    let task = candy_confirming(
        dir.path(),
        "    confirm_timeout_s: 5\n    if_no_operator: proceed\n",
    );
    let r = operated(&task, seed(1), vec![], no_script);
    assert_eq!(r.result.outcome, RunOutcome::Success);
    let waits: Vec<(f64, f64)> = r
        .events
        .iter()
        .filter_map(|e| match e {
            Event::Confirmation {
                t_ms, timeout_ms, ..
            } => Some((*t_ms, *timeout_ms)),
            _ => None,
        })
        .collect();
    let timeouts: Vec<f64> = r
        .events
        .iter()
        .filter_map(|e| match e {
            Event::NoOperator {
                t_ms, then, reason, ..
            } => {
                assert_eq!((then.as_str(), reason.as_str()), ("proceed", "timeout"));
                Some(*t_ms)
            }
            _ => None,
        })
        .collect();
    assert_eq!(waits.len(), 2);
    assert_eq!(timeouts.len(), 2);
    for ((t0, timeout), t1) in waits.iter().zip(&timeouts) {
        assert_eq!(*timeout, 5000.0);
        assert!((t1 - t0 - 5000.0).abs() < 1.0);
    }
    assert_eq!(r.summary.unanswered_confirmations, 2);
}

#[test]
fn an_operator_confirms_one_stage_and_rejects_the_other_which_runs_again() {
    let dir = tempfile::tempdir().unwrap();
    let task = candy_confirming(dir.path(), "");
    let r = operated(
        &task,
        seed(1),
        vec![
            (confirmation("kinder#1"), Action::Confirm, None),
            (confirmation("kinder#2"), Action::Reject, None),
            (started("snickers#1"), Action::Pause, None),
        ],
        |handle, clock, memory| async move {
            // The second confirmation of kinder#2 (after the reject) is confirmed later.
            seen(&clock, &memory, 2, confirmation("kinder#2")).await;
            clock.sleep(Duration::from_secs(2)).await;
            assert!(ask(&handle, Action::Confirm).await.ok);
            // Resume the pause of snickers#1.
            clock.sleep(Duration::from_secs(1)).await;
            assert!(ask(&handle, Action::Resume).await.ok);
        },
    );
    assert_eq!(r.result.outcome, RunOutcome::Success, "{:?}", r.result);
    let tr = transitions(&r);
    assert_eq!(tr[1], t("kinder#1 kinder#2 completion"));
    assert_eq!(tr[2], t("kinder#2 kinder#2 redo"));
    assert_eq!(tr[3], t("kinder#2 snickers#1 completion"));
    // Waiting for a confirmation, the robot is home: home comes before it.
    let k = r
        .events
        .iter()
        .position(|e| matches!(e, Event::Confirmation { .. }))
        .unwrap();
    assert!(matches!(&r.events[k - 1], Event::Home { stage, .. } if stage == "kinder#1"));
}

/// Candy-dual with the operator acting on its branches.
#[test]
fn in_a_region_pause_reaches_every_branch_and_done_names_its_branch() {
    let r = operated(
        "tasks/candy-dual.yaml",
        seed(7),
        vec![
            // Without a branch, done is ambiguous in a region of two running branches.
            (nth_inference("kinder#1", 1), Action::Done, None),
            (nth_inference("kinder#1", 2), Action::Done, Some("left")),
            // Without a branch, pause and resume reach every running branch.
            (nth_inference("snickers#2", 1), Action::Pause, None),
        ],
        |handle, clock, memory| async move {
            seen(&clock, &memory, 2, accepted("pause")).await;
            clock.sleep(Duration::from_secs(3)).await;
            let ack = ask(&handle, Action::Resume).await;
            assert!(ack.ok);
            assert_eq!(ack.state.as_deref(), Some("left: running, right: running"));
        },
    );
    let ops: Vec<(String, Option<String>, bool)> = r
        .events
        .iter()
        .filter_map(|e| match e {
            Event::Operator {
                action,
                branch,
                accepted,
                ..
            } => Some((action.clone(), branch.clone(), *accepted)),
            _ => None,
        })
        .collect();
    assert_eq!(ops[0], ("done".into(), None, false));
    assert!(ops.contains(&("done".into(), Some("left".into()), true)));
    assert!(r.acks[0].error.as_deref().unwrap().contains("name one"));
    let ack = |a: &str| r.acks.iter().find(|k| k.action == a && k.ok).unwrap();
    assert_eq!(ack("done").state.as_deref(), Some("left: homing"));
    let tr: Vec<_> = r
        .events
        .iter()
        .filter_map(|e| match e {
            Event::Transition {
                from,
                reason,
                branch,
                ..
            } if from == "kinder#1" => Some((reason.clone(), branch.clone())),
            _ => None,
        })
        .collect();
    assert_eq!(tr, [("operator".to_owned(), Some("left".to_owned()))]);
    let paused: Vec<&Option<String>> = ops
        .iter()
        .filter(|(a, _, ok)| a == "pause" && *ok)
        .map(|(_, b, _)| b)
        .collect();
    assert_eq!(paused.len(), 2);
    assert!(paused.contains(&&Some("left".into())) && paused.contains(&&Some("right".into())));
    assert_eq!(
        ack("pause").state.as_deref(),
        Some("left: paused, right: paused")
    );
    // Both arms stopped, each in its own branch, and nothing moved until the resume.
    let stops = r
        .events
        .iter()
        .filter(|e| matches!(e, Event::Stop { reason, .. } if reason == "pause"))
        .count();
    assert_eq!(stops, 2);
    assert_eq!(r.result.outcome, RunOutcome::Success, "{:?}", r.result);
}

// --- From outside the process: `seqrun ctl` over zenoh, the console over HTTP. ---

use crate::common::{BIN, Peer, events, free_port, wait_exit};
use std::process::{Command, Stdio};

/// `seqrun ctl ...`: its exit code, stdout and stderr.
fn ctl(port: u16, args: &[&str]) -> (i32, String, String) {
    let out = Command::new(BIN)
        .arg("ctl")
        .args(args)
        .args([
            "--connect",
            &format!("tcp/127.0.0.1:{port}"),
            "--timeout",
            "5",
        ])
        .env("USER", "ana")
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Waits until the trace has an event for which `f` holds.
fn wait_for(trace: &std::path::Path, what: &str, f: impl Fn(&serde_json::Value) -> bool) {
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    loop {
        let text = std::fs::read_to_string(trace).unwrap_or_default();
        if text
            .lines()
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .any(|e| f(&e))
        {
            return;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "no {what} in the trace"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The engine on the simulator at 4x, with `extra` (zenoh or the console).
fn engine_at_pace(trace: &std::path::Path, extra: &[&str]) -> Peer {
    crate::common::paced_candy(trace, "4x", extra)
}

/// The engine on the simulator at 4x with a zenoh session on loopback (so `<prefix>/operator`
/// is served), and its port.
fn engine_over_zenoh(trace: &std::path::Path) -> (Peer, u16) {
    let port = free_port();
    let listen = format!("tcp/127.0.0.1:{port}");
    let engine = engine_at_pace(
        trace,
        &["--vla", "sim", "--robot", "sim", "--listen", &listen],
    );
    wait_for(trace, "an inference", |e| e["event"] == "inference");
    (engine, port)
}

#[test]
fn over_zenoh_ctl_pauses_resumes_hands_over_and_bad_requests_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let trace = dir.path().join("t.jsonl");
    let (mut engine, port) = engine_over_zenoh(&trace);
    let listen = format!("tcp/127.0.0.1:{port}");

    // Unknown actions are refused before anything is sent.
    let (code, _, err) = ctl(port, &["pase"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("did you mean `pause`"), "{err}");

    let (code, out, err) = ctl(port, &["pause"]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(out.trim(), "pause: paused (stage gummies)");
    let (code, _, err) = ctl(port, &["pause"]);
    assert_eq!(code, 1);
    assert!(
        err.contains("refused: pause: `gummies` is already paused"),
        "{err}"
    );
    let (code, _, err) = ctl(port, &["goto", "snicker#2"]);
    assert_eq!(code, 1);
    assert!(err.contains("did you mean `snickers#2`?"), "{err}");
    let (code, _, err) = ctl(port, &["done", "--stage", "kinder#1"]);
    assert_eq!(code, 1);
    assert!(
        err.contains("stage `kinder#1` is not the current stage (`gummies` is)"),
        "{err}"
    );

    // A malformed request on the wire: refused with the field, as reply_err.
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let (refused, ack) = rt.block_on(async {
        let mut cfg = zenoh::Config::default();
        cfg.insert_json5("mode", r#""client""#).unwrap();
        cfg.insert_json5("scouting/multicast/enabled", "false")
            .unwrap();
        cfg.insert_json5("connect/endpoints", &format!(r#"["{listen}"]"#))
            .unwrap();
        let s = zenoh::open(cfg).await.unwrap();
        let replies = s
            .get("seqrun/operator")
            .payload(r#"{"action": 7}"#)
            .timeout(Duration::from_secs(5))
            .await
            .unwrap();
        let reply = replies.recv_async().await.unwrap();
        let out = match reply.result() {
            Ok(_) => (false, String::new()),
            Err(e) => (true, e.payload().try_to_string().unwrap().into_owned()),
        };
        let _ = s.close().await;
        out
    });
    assert!(refused);
    let ack: serde_json::Value = serde_json::from_str(&ack).unwrap();
    assert_eq!(ack["ok"], false);
    assert_eq!(ack["error"], "`action`: must be a string, found 7");

    // Paused all along: the robot stopped, nothing asked.
    let ev = events(&trace);
    let paused = ev
        .iter()
        .position(|e| e["event"] == "operator" && e["action"] == "pause")
        .unwrap();
    assert_eq!(ev[paused]["origin"], "zenoh (ana)");
    assert_eq!(ev[paused + 1]["event"], "stop");
    assert_eq!(ev[paused + 1]["reason"], "pause");
    assert!(!ev[paused..].iter().any(|e| e["event"] == "inference"));

    let (code, out, err) = ctl(port, &["resume", "--json"]);
    assert_eq!(code, 0, "{err}");
    let ack: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(ack["state"], "running");
    wait_for(&trace, "kinder#1", |e| {
        e["event"] == "inference" && e["stage"] == "kinder#1"
    });
    let (code, out, err) = ctl(port, &["done"]);
    assert_eq!(code, 0, "{err}");
    assert!(out.starts_with("done: homing (stage kinder#1"), "{out}");

    let status = wait_exit(&mut engine.child, 60);
    assert_eq!(status.code(), Some(0));
    let ev = events(&trace);
    let handed: Vec<&serde_json::Value> = ev
        .iter()
        .filter(|e| e["event"] == "transition" && e["reason"] == "operator")
        .collect();
    assert_eq!(handed.len(), 1);
    assert_eq!(handed[0]["from"], "kinder#1");
    let refused: Vec<&str> = ev
        .iter()
        .filter(|e| e["event"] == "operator" && e["accepted"] == false)
        .map(|e| e["action"].as_str().unwrap())
        .collect();
    assert_eq!(refused, ["pause", "goto", "done", "?"]);
    let mut out = String::new();
    use std::io::Read;
    engine
        .child
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut out)
        .unwrap();
    assert!(
        out.contains("operator: 3 actions, 4 refused, 0 confirmations unanswered"),
        "{out}"
    );
    assert_eq!(ev.last().unwrap()["outcome"], "success");
    // No engine: exit 3.
    let (code, _, err) = ctl(free_port(), &["pause"]);
    assert_eq!(code, 3, "{err}");
}

/// One HTTP/1.1 request to the console: status and body.
fn http(port: u16, method: &str, path: &str, headers: &[&str], body: &str) -> (u16, String) {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let mut req = format!(
        "{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\nContent-Length: {}\r\n",
        body.len()
    );
    for h in headers {
        req.push_str(h);
        req.push_str("\r\n");
    }
    req.push_str("\r\n");
    req.push_str(body);
    s.write_all(req.as_bytes()).unwrap();
    let mut raw = Vec::new();
    let _ = s.read_to_end(&mut raw);
    let out = String::from_utf8_lossy(&raw);
    let status = out[9..12].parse().unwrap();
    let body = out.split_once("\r\n\r\n").map_or("", |(_, b)| b).to_owned();
    (status, body)
}

#[test]
fn the_console_asks_for_its_token_survives_a_dropped_stream_and_acts_on_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let trace = dir.path().join("t.jsonl");
    let port = free_port();
    let addr = format!("127.0.0.1:{port}");
    // Off loopback, a token is required.
    let out = Command::new(BIN)
        .args([
            "run",
            "tasks/candy.yaml",
            "--console",
            "0.0.0.0:0",
            "-q",
            "--trace",
        ])
        .arg(dir.path().join("refused.jsonl"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--console-token"));

    let mut engine = engine_at_pace(&trace, &["--console", &addr, "--console-token", "s3cret"]);
    wait_for(&trace, "gummies", |e| e["event"] == "inference");
    assert_eq!(http(port, "GET", "/", &[], "").0, 401);
    assert_eq!(
        http(
            port,
            "GET",
            "/api/task",
            &["Authorization: Bearer wrong"],
            ""
        )
        .0,
        401
    );
    let (code, page) = http(port, "GET", "/?token=s3cret", &[], "");
    assert_eq!(code, 200);
    assert!(page.contains("<title>seqrun console</title>"));
    let pause = r#"{"action": "pause"}"#;
    assert_eq!(http(port, "POST", "/api/operator", &[], pause).0, 401);

    // A stream dropped in the middle changes nothing.
    {
        use std::io::{Read, Write};
        let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
        s.write_all(b"GET /events?token=s3cret HTTP/1.1\r\nHost: x\r\n\r\n")
            .unwrap();
        let mut buf = [0u8; 4096];
        let n = s.read(&mut buf).unwrap();
        assert!(String::from_utf8_lossy(&buf[..n]).contains("text/event-stream"));
    }
    let auth = "Authorization: Bearer s3cret";
    let (code, body) = http(port, "POST", "/api/operator", &[auth], pause);
    assert_eq!(code, 200, "{body}");
    assert!(body.contains(r#""state":"paused""#), "{body}");
    let (code, body) = http(
        port,
        "POST",
        "/api/operator",
        &[auth],
        r#"{"action": "resume", "bogus": 1}"#,
    );
    assert_eq!(code, 400);
    assert!(body.contains("`bogus`: unknown field"), "{body}");
    let (code, _) = http(
        port,
        "POST",
        "/api/operator",
        &[auth],
        r#"{"action": "confirm"}"#,
    );
    assert_eq!(code, 409);
    let (code, body) = http(
        port,
        "POST",
        "/api/operator",
        &[auth],
        r#"{"action": "resume"}"#,
    );
    assert_eq!(code, 200, "{body}");
    let (code, cams) = http(port, "GET", "/api/images", &[auth], "");
    assert_eq!(code, 200);
    let cams: serde_json::Value = serde_json::from_str(&cams).unwrap();
    let cam = cams[0]["name"].as_str().unwrap().to_owned();
    let (code, png) = http(port, "GET", &format!("/image/{cam}?token=s3cret"), &[], "");
    assert_eq!(code, 200);
    assert!(png[..8].contains("PNG"), "not a PNG");

    let status = wait_exit(&mut engine.child, 60);
    assert_eq!(status.code(), Some(0));
    let ev = events(&trace);
    let ops: Vec<(&str, bool)> = ev
        .iter()
        .filter(|e| e["event"] == "operator")
        .map(|e| {
            (
                e["action"].as_str().unwrap(),
                e["accepted"].as_bool().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        ops,
        [
            // The POST without the token, refused (401) and recorded by the run.
            ("?", false),
            ("pause", true),
            ("resume", false),
            ("confirm", false),
            ("resume", true)
        ]
    );
    let unauthorised = ev.iter().find(|e| e["event"] == "operator").unwrap();
    assert_eq!(unauthorised["error"], "no valid console token (HTTP 401)");
    assert!(ev.iter().filter(|e| e["event"] == "operator").all(|e| {
        e["origin"]
            .as_str()
            .unwrap()
            .starts_with("console 127.0.0.1:")
    }));
}

#[derive(Clone, Copy, Debug)]
enum Via {
    Ctl,
    Console,
}

/// Every stage of candy asks for confirmation; each answer, by `a` or `b` in turn, is one of
/// the operator's actions. Returns the run's trace.
fn answered_by(a: Via, b: Via) -> Vec<serde_json::Value> {
    let dir = tempfile::tempdir().unwrap();
    let task = crate::common::candy_with(dir.path(), "  confirm: operator");
    let trace = dir.path().join("t.jsonl");
    let (zport, hport) = (free_port(), free_port());
    let listen = format!("tcp/127.0.0.1:{zport}");
    let console = format!("127.0.0.1:{hport}");
    let child = Command::new(BIN)
        .args([
            "run",
            &task,
            "--sim-pace",
            "4x",
            "-q",
            "--vla",
            "sim",
            "--robot",
            "sim",
        ])
        .args(["--listen", &listen, "--console", &console, "--trace"])
        .arg(&trace)
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let mut engine = Peer {
        child,
        name: "engine".into(),
    };
    let act = |via: Via, action: &str, target: Option<&str>| match via {
        Via::Ctl => {
            let mut args = vec![action];
            args.extend(target);
            let (code, _, err) = ctl(zport, &args);
            assert_eq!(code, 0, "ctl {action}: {err}");
        }
        Via::Console => {
            let body = match target {
                Some(t) => format!(r#"{{"action": "{action}", "target": "{t}"}}"#),
                None => format!(r#"{{"action": "{action}"}}"#),
            };
            let (code, ack) = http(hport, "POST", "/api/operator", &[], &body);
            assert_eq!(code, 200, "console {action}: {ack}");
        }
    };
    let mut asked = 0;
    let mut wait_confirmation = |stage: &str| {
        asked += 1;
        let n = asked;
        wait_for(&trace, &format!("confirmation {n} ({stage})"), |e| {
            e["event"] == "confirmation" && e["stage"] == stage && {
                let text = std::fs::read_to_string(&trace).unwrap();
                text.matches(r#""event":"confirmation""#).count() >= n
            }
        });
    };
    wait_confirmation("gummies");
    act(a, "redo", None);
    wait_confirmation("gummies");
    act(b, "confirm", None);
    wait_confirmation("kinder#1");
    act(a, "reject", None);
    wait_confirmation("kinder#1");
    act(b, "skip", None);
    wait_confirmation("kinder#2");
    act(a, "goto", Some("snickers#2"));
    wait_confirmation("snickers#2");
    act(b, "done", None);
    wait_confirmation("lollipop");
    act(a, "abort", None);
    let status = wait_exit(&mut engine.child, 60);
    assert_eq!(status.code(), Some(1));
    events(&trace)
}

fn check_answered(ev: &[serde_json::Value], a: &str, b: &str) {
    let ops: Vec<(&str, &str)> = ev
        .iter()
        .filter(|e| e["event"] == "operator")
        .map(|e| {
            assert_eq!(e["accepted"], true, "{e}");
            let origin = e["origin"].as_str().unwrap();
            (
                e["action"].as_str().unwrap(),
                if origin.starts_with("zenoh") {
                    "ctl"
                } else {
                    "console"
                },
            )
        })
        .collect();
    assert_eq!(
        ops,
        [
            ("redo", a),
            ("confirm", b),
            ("reject", a),
            ("skip", b),
            ("goto", a),
            ("done", b),
            ("abort", a)
        ]
    );
    let moves: Vec<String> = ev
        .iter()
        .filter(|e| e["event"] == "transition")
        .map(|e| {
            format!(
                "{} {} {}",
                e["from"].as_str().unwrap(),
                e["to"].as_str().unwrap(),
                e["reason"].as_str().unwrap()
            )
        })
        .collect();
    assert_eq!(
        moves,
        [
            "gummies gummies redo",
            "gummies kinder#1 completion",
            "kinder#1 kinder#1 redo",
            "kinder#1 kinder#2 skipped",
            "kinder#2 snickers#2 goto",
            "snickers#2 lollipop completion",
        ]
    );
    let last = ev.last().unwrap();
    assert_eq!(last["outcome"], "aborted");
    assert!(
        last["reason"]
            .as_str()
            .unwrap()
            .starts_with("operator abort (zenoh")
            == (a == "ctl")
    );
}

#[test]
fn every_answer_to_a_confirmation_works_from_ctl_and_from_the_console() {
    let ev = answered_by(Via::Ctl, Via::Console);
    check_answered(&ev, "ctl", "console");
    let ev = answered_by(Via::Console, Via::Ctl);
    check_answered(&ev, "console", "ctl");
}

#[test]
fn done_while_going_home_is_refused_and_the_next_stage_is_not_touched() {
    let stopped_for_completion: Trigger = Box::new(
        |e| matches!(e, Event::Stop { stage, reason, .. } if stage == "gummies" && reason == "completion"),
    );
    let r = operated(
        "tasks/candy.yaml",
        seed(9),
        vec![(stopped_for_completion, Action::Done, None)],
        no_script,
    );
    assert_eq!(
        operator_events(&r),
        [(
            "done".into(),
            false,
            Some("`gummies` is going home; ask again once it is home".into())
        )]
    );
    assert_eq!(r.acks[0].state.as_deref(), Some("homing"));
    assert!(!transitions(&r).iter().any(|t| t.2 == "operator"));
    assert_eq!(r.result.outcome, RunOutcome::Success);
}

#[test]
fn the_gate_keeps_its_count_across_a_pause() {
    // Debounce 3: gummies completes at its third low reply in a row. Paused at the first one
    // (the gate holds), resumed 2 s later: the two low replies after the pause complete it.
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string("tasks/candy.yaml")
        .unwrap()
        .replace("  debounce: 1 ", "  debounce: 3 ");
    let task = dir.path().join("candy.yaml");
    std::fs::write(&task, text).unwrap();
    let task = task.to_str().unwrap();
    let first_hold: Trigger = Box::new(
        |e| matches!(e, Event::Inference { stage, gate: seqrun::trace::GateDecision::Hold, .. } if stage == "gummies"),
    );
    let resume_later = |handle: OperatorHandle, clock: seqrun::sim::SimClock, memory: Memory| async move {
        seen(&clock, &memory, 1, accepted("pause")).await;
        clock.sleep(Duration::from_secs(2)).await;
        ask(&handle, Action::Resume).await;
    };
    let r = operated(
        task,
        seed(1),
        vec![(first_hold, Action::Pause, None)],
        resume_later,
    );
    let gates: Vec<String> = r
        .events
        .iter()
        .filter_map(|e| match e {
            Event::Inference { stage, gate, .. } if stage == "gummies" => {
                Some(format!("{gate:?}").to_lowercase())
            }
            Event::Operator { action, .. } => Some(action.clone()),
            _ => None,
        })
        .skip_while(|g| g != "hold")
        .collect();
    assert_eq!(gates, ["hold", "pause", "resume", "hold", "complete"]);
    assert_eq!(r.result.outcome, RunOutcome::Success);
}

#[test]
fn the_consoles_estop_stops_the_run_without_sending_the_robot_home() {
    let dir = tempfile::tempdir().unwrap();
    let trace = dir.path().join("t.jsonl");
    let port = free_port();
    let mut engine = engine_at_pace(&trace, &["--console", &format!("127.0.0.1:{port}")]);
    wait_for(&trace, "kinder#1", |e| {
        e["event"] == "inference" && e["stage"] == "kinder#1"
    });
    let (code, body) = http(port, "POST", "/api/estop", &[], "");
    assert_eq!(code, 200, "{body}");
    let status = wait_exit(&mut engine.child, 30);
    assert_eq!(status.code(), Some(1));
    let ev = events(&trace);
    let n = ev.len();
    assert_eq!(ev[n - 1]["outcome"], "aborted");
    assert_eq!(ev[n - 1]["reason"], "estop");
    assert_eq!(ev[n - 2]["event"], "stop");
    assert_eq!(ev[n - 2]["reason"], "estop");
}

#[test]
fn pipelined_a_pause_drops_the_request_in_flight_and_resumes_from_a_fresh_observation() {
    let dir = tempfile::tempdir().unwrap();
    let task = crate::common::candy_with(dir.path(), "  inference: pipelined");
    // At 1.23 s gummies is executing its chunk with the next request in flight.
    let pause_then_resume = |handle: OperatorHandle, clock: seqrun::sim::SimClock, _: Memory| async move {
        clock.sleep(Duration::from_millis(1230)).await;
        assert!(ask(&handle, Action::Pause).await.ok);
        clock.sleep(Duration::from_secs(1)).await;
        ask(&handle, Action::Resume).await;
    };
    let r = operated(
        &task,
        seed(2),
        vec![(nth_inference("kinder#1", 3), Action::Done, None)],
        pause_then_resume,
    );
    assert_eq!(r.result.outcome, RunOutcome::Success, "{:?}", r.result);
    let k = r
        .events
        .iter()
        .position(|e| matches!(e, Event::Operator { action, .. } if action == "pause"))
        .unwrap();
    // The actions executed so far, the request in flight dropped, then the stop.
    let after: Vec<&str> = r.events[k + 1..]
        .iter()
        .take_while(|e| !matches!(e, Event::Operator { .. }))
        .map(|e| match e {
            Event::Actions { .. } => "actions",
            Event::Dropped { .. } => "dropped",
            Event::Stop { reason, .. } if reason == "pause" => "stop",
            _ => "other",
        })
        .collect();
    assert!(after.ends_with(&["dropped", "stop"]), "{after:?}");
    let resumed = r
        .events
        .iter()
        .position(|e| matches!(e, Event::Operator { action, .. } if action == "resume"))
        .unwrap();
    // The same attempt goes on: the next reply is the next of gummies.
    let n_before = r.events[..k]
        .iter()
        .filter(|e| matches!(e, Event::Inference { .. }))
        .count() as u32;
    let next = r.events[resumed + 1..]
        .iter()
        .find_map(|e| match e {
            Event::Inference { n, stage, .. } => Some((stage.as_str(), *n)),
            _ => None,
        })
        .unwrap();
    assert_eq!(next, ("gummies", n_before + 1));
    assert!(transitions(&r).contains(&t("kinder#1 kinder#2 operator")));
}

#[test]
fn ctrl_c_while_paused_sends_the_robot_home_and_an_estop_while_confirming_does_not() {
    use seqrun::exec::StopRequest;
    let paused: Trigger = Box::new(
        |e| matches!(e, Event::Operator { action, accepted: true, .. } if action == "pause"),
    );
    let r = operated_and_stopped(
        "tasks/candy.yaml",
        seed(1),
        vec![(nth_inference("kinder#1", 2), Action::Pause, None)],
        vec![(paused, StopRequest::Interrupt("SIGINT".into()))],
        no_script,
    );
    assert_eq!(r.result.outcome, RunOutcome::Interrupted);
    let n = r.events.len();
    assert!(matches!(&r.events[n - 2], Event::Home { stage, .. } if stage == "kinder#1"));
    // Stopped once, for the pause: the interrupt found the robot stopped already.
    let stops = r
        .events
        .iter()
        .filter(|e| matches!(e, Event::Stop { stage, .. } if stage == "kinder#1"))
        .count();
    assert_eq!(stops, 1);

    let dir = tempfile::tempdir().unwrap();
    let task = candy_confirming(dir.path(), "");
    let r = operated_and_stopped(
        &task,
        seed(1),
        vec![],
        vec![(confirmation("kinder#1"), StopRequest::Estop("test".into()))],
        no_script,
    );
    assert_eq!(r.result.outcome, RunOutcome::Aborted);
    assert_eq!(r.result.reason.as_deref(), Some("estop"));
    // Home before the confirmation, and nothing after it but the end.
    let n = r.events.len();
    assert!(matches!(&r.events[n - 2], Event::Confirmation { .. }));
}

#[test]
fn in_a_region_an_abort_stops_both_arms_and_ends_the_run_and_goto_stays_in_its_branch() {
    let r = operated(
        "tasks/candy-dual.yaml",
        seed(3),
        vec![
            (
                nth_inference("gummies", 2),
                Action::Goto("lollipop".into()),
                Some("left"),
            ),
            (
                nth_inference("gummies", 3),
                Action::Goto("kinder#2".into()),
                Some("left"),
            ),
            (nth_inference("snickers#2", 1), Action::Abort, None),
        ],
        no_script,
    );
    let ops = operator_events(&r);
    assert_eq!(ops[0].0, "goto");
    assert!(!ops[0].1);
    assert_eq!(
        ops[0].2.as_deref(),
        Some("`lollipop` is not a stage of branch `left`: a branch's goto stays in its branch")
    );
    assert!(ops.iter().any(|o| o.0 == "goto" && o.1));
    assert!(transitions(&r).contains(&t("gummies kinder#2 goto")));
    assert_eq!(r.result.outcome, RunOutcome::Aborted);
    assert_eq!(r.result.reason.as_deref(), Some("operator abort (test)"));
    // Both arms went home after the abort.
    let k = r
        .events
        .iter()
        .position(|e| matches!(e, Event::Operator { action, .. } if action == "abort"))
        .unwrap();
    let homes: Vec<Option<&str>> = r.events[k..]
        .iter()
        .filter_map(|e| match e {
            Event::Home { branch, .. } => Some(branch.as_deref()),
            _ => None,
        })
        .collect();
    assert_eq!(homes.len(), 2, "{homes:?}");
}

#[test]
fn hold_waits_past_the_timeout_for_an_operator_and_aborts_without_one() {
    let dir = tempfile::tempdir().unwrap();
    let task = candy_confirming(
        dir.path(),
        "    confirm_timeout_s: 2\n    if_no_operator: hold\n",
    );
    // An operator who answers late: 10 s after each confirmation was asked.
    let late = |handle: OperatorHandle, clock: seqrun::sim::SimClock, memory: Memory| async move {
        for n in 1..=2 {
            seen(&clock, &memory, n, |e| {
                matches!(e, Event::Confirmation { .. })
            })
            .await;
            clock.sleep(Duration::from_secs(10)).await;
            assert!(ask(&handle, Action::Confirm).await.ok);
        }
    };
    let r = operated(&task, seed(1), vec![], late);
    assert_eq!(r.result.outcome, RunOutcome::Success, "{:?}", r.result);
    let seen: Vec<String> = r
        .events
        .iter()
        .filter_map(|e| match e {
            Event::Confirmation { t_ms, .. } => Some(format!("asked {t_ms}")),
            Event::NoOperator { t_ms, then, .. } => Some(format!("{then} {t_ms}")),
            Event::Operator { t_ms, action, .. } => Some(format!("{action} {t_ms}")),
            _ => None,
        })
        .collect();
    assert_eq!(seen.len(), 6, "{seen:?}");
    let t = |k: usize| seen[k].rsplit(' ').next().unwrap().parse::<f64>().unwrap();
    for k in [0, 3] {
        assert!(seen[k].starts_with("asked") && seen[k + 1].starts_with("hold"));
        assert!(seen[k + 2].starts_with("confirm"));
        assert!((t(k + 1) - t(k) - 2000.0).abs() < 1.0, "{seen:?}");
        assert!(t(k + 2) - t(k) >= 10_000.0, "{seen:?}");
    }
    // No operator channel at all: hold cannot be answered, so the run ends.
    let r = crate::common::run(&task, seed(1));
    assert_eq!(r.result.outcome, RunOutcome::Aborted);
    assert!(r.events.iter().any(|e| matches!(e, Event::NoOperator { then, reason, .. } if then == "hold" && reason == "no operator channel")));
}

#[test]
fn ctl_estop_stops_the_engine_over_zenoh() {
    let dir = tempfile::tempdir().unwrap();
    let trace = dir.path().join("t.jsonl");
    let (mut engine, port) = engine_over_zenoh(&trace);
    let (code, out, err) = ctl(port, &["estop"]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(out.trim(), "estop: sent");
    let status = wait_exit(&mut engine.child, 30);
    assert_eq!(status.code(), Some(1));
    let ev = events(&trace);
    let last = ev.last().unwrap();
    assert_eq!(last["outcome"], "aborted");
    assert_eq!(last["reason"], "estop");
}

#[test]
fn ctl_and_report_refuse_bad_arguments_with_exit_2() {
    let run = |args: &[&str]| {
        let out = Command::new(BIN).args(args).output().unwrap();
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let (code, err) = run(&["ctl", "pause"]);
    assert_eq!(code, Some(2));
    assert!(
        err.contains("--connect ENDPOINT or --zenoh-config FILE"),
        "{err}"
    );
    let (code, err) = run(&["ctl", "goto", "--connect", "tcp/127.0.0.1:1"]);
    assert_eq!(code, Some(2));
    assert!(err.contains("`goto` needs a `target` stage"), "{err}");
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.jsonl");
    std::fs::write(&bad, "{not json\n").unwrap();
    let html = dir.path().join("r.html");
    let (code, _) = run(&[
        "report",
        bad.to_str().unwrap(),
        "-o",
        html.to_str().unwrap(),
    ]);
    assert_eq!(code, Some(2));
    assert!(!html.exists());
}

/// candy-dual's sweets in a group `box` whose `next` rule asks the operator to confirm the
/// way on to `wrap`; the group's last item is `last` (a region, or a plain stage).
fn boxed(dir: &std::path::Path, last: &str) -> String {
    let dual = std::fs::read_to_string("tasks/candy-dual.yaml").unwrap();
    let head = &dual[..dual.find("subtasks:").unwrap()];
    let text = format!(
        "{head}subtasks:
  - group: box
    next:
      - when: {{outcome: completion}}
        goto: wrap
        confirm: operator
        if_no_operator: abort
    subtasks:
{last}  - id: wrap
    prompt: Pick up the lollipop
    arm: right
"
    );
    let path = dir.join("boxed.yaml");
    std::fs::write(&path, text).unwrap();
    path.to_str().unwrap().to_owned()
}

const REGION: &str = "      - parallel:
          id: pack
          join: all
          on_failure: halt
          branches:
            - - id: gummies
                prompt: Pick up the gummies
                arm: left
            - - id: snickers
                prompt: Pick up the snickers
                arm: right
";

#[test]
fn a_rule_after_a_region_asks_the_operator_as_after_a_stage() {
    let dir = tempfile::tempdir().unwrap();
    // The group ending in a plain stage: no operator, so the rule's confirmation aborts.
    let plain = boxed(
        dir.path(),
        "      - id: gummies\n        prompt: Pick up the gummies\n        arm: left\n",
    );
    let r = crate::common::run(&plain, seed(1));
    assert_eq!(r.result.outcome, RunOutcome::Aborted);
    assert_eq!(
        r.result.reason.as_deref(),
        Some("no operator confirmed `box/gummies`")
    );
    // The same group ending in a region: the rule after its join asks just the same.
    let region = boxed(dir.path(), REGION);
    let r = crate::common::run(&region, seed(1));
    let asked: Vec<(&str, Option<&str>)> = r
        .events
        .iter()
        .filter_map(|e| match e {
            Event::Confirmation { stage, rule, .. } => Some((stage.as_str(), rule.as_deref())),
            _ => None,
        })
        .collect();
    assert_eq!(
        asked.len(),
        1,
        "one confirmation, after the join: {asked:?}"
    );
    assert_eq!(asked[0].0, "box/pack");
    assert!(
        r.events
            .iter()
            .all(|e| !matches!(e, Event::StageStarted { stage, .. } if stage == "wrap")),
        "`wrap` never starts unconfirmed"
    );
    assert_eq!(r.result.outcome, RunOutcome::Aborted);
    assert_eq!(
        r.result.reason.as_deref(),
        Some("no operator confirmed `box/pack`")
    );
    // An operator who confirms: on to `wrap`, after both branches' stages.
    let r = operated(
        &region,
        seed(1),
        vec![(confirmation("box/pack"), Action::Confirm, None)],
        no_script,
    );
    assert_eq!(r.result.outcome, RunOutcome::Success);
    assert_eq!(r.result.completed, 3);
    let started: Vec<&str> = r
        .events
        .iter()
        .filter_map(|e| match e {
            Event::StageStarted { stage, .. } => Some(stage.as_str()),
            _ => None,
        })
        .collect();
    assert_eq!(started.last(), Some(&"wrap"));
    // A reject of the region's way out runs the region again, from its fork.
    let r = operated(
        &region,
        seed(1),
        vec![(confirmation("box/pack"), Action::Reject, None)],
        no_script,
    );
    let forks = r
        .events
        .iter()
        .filter(|e| matches!(e, Event::Fork { .. }))
        .count();
    assert_eq!(forks, 2, "the region ran again after the reject");
}

#[test]
fn a_request_still_queued_when_the_run_ends_is_answered_and_recorded_before_run_finished() {
    // Sent as the last transition is recorded: no stage is left to read it.
    let last: Trigger = Box::new(|e| matches!(e, Event::Transition { to, .. } if to == "end"));
    let r = operated(
        "tasks/candy.yaml",
        seed(1),
        vec![(last, Action::Pause, None)],
        no_script,
    );
    assert_eq!(r.result.outcome, RunOutcome::Success);
    assert_eq!(r.acks.len(), 1, "the request was answered");
    assert!(!r.acks[0].ok);
    assert_eq!(r.acks[0].error.as_deref(), Some("the run has ended"));
    let n = r.events.len();
    assert!(matches!(&r.events[n - 1], Event::RunFinished { .. }));
    assert!(
        matches!(&r.events[n - 2], Event::Operator { action, accepted: false, error: Some(e), .. }
            if action == "pause" && e == "the run has ended"),
        "{:?}",
        r.events[n - 2]
    );
}
