//! Parallel arms on the simulator: `candy-dual` snapshot-tested on fixed seeds (synchronous
//! and pipelined) and over 500 seeds in each branch's order with no sequence error and no arm
//! moved by a stage that does not own it; the join (`all`, `any`, `at_least`), `on_failure`
//! (`halt`, `continue`) and a stop request in the middle of a region, each on its own.

use seqrun::exec::{RunInfo, StopRequest};
use seqrun::sim::{self, SimConfig, Stall};
use seqrun::trace::{Event, Memory, RunOutcome, TraceSink, Tracer};
use tokio::sync::watch;

use crate::common::{BIN, Run, run, seed, seqrun};

const LEFT: [&str; 3] = ["gummies", "kinder#1", "kinder#2"];
const RIGHT: [&str; 3] = ["snickers#1", "snickers#2", "lollipop"];

/// The task file `tests/tasks/dual.yaml` with its join and failure policy filled in, in `dir`.
fn dual(dir: &std::path::Path, join: &str, on_failure: &str, timeout_s: u32) -> String {
    let text = std::fs::read_to_string("tests/tasks/dual.yaml")
        .unwrap()
        .replace("JOIN", join)
        .replace("ON_FAILURE", on_failure)
        .replace("TIMEOUT", &timeout_s.to_string());
    let path = dir.join("dual.yaml");
    std::fs::write(&path, text).unwrap();
    path.to_string_lossy().into_owned()
}

/// Ground truth's order of work done, restricted to `stages`.
fn done_in(r: &Run, stages: &[&str]) -> Vec<String> {
    r.truth
        .packed
        .iter()
        .filter(|s| stages.contains(&s.as_str()))
        .cloned()
        .collect()
}

fn events_of<'e>(r: &'e Run, what: &str) -> Vec<&'e Event> {
    r.events
        .iter()
        .filter(|e| {
            let v = serde_json::to_value(e).unwrap();
            v["event"] == what
        })
        .collect()
}

#[test]
fn candy_dual_trace() {
    let r = run("tasks/candy-dual.yaml", seed(1));
    assert_eq!(r.result.outcome, RunOutcome::Success);
    insta::assert_snapshot!(r.jsonl);
}

#[test]
fn candy_dual_pipelined_trace() {
    let dir = tempfile::tempdir().unwrap();
    let r = run(&crate::common::candy_dual_pipelined(dir.path()), seed(2));
    assert_eq!(r.result.outcome, RunOutcome::Success);
    // The file's path is in the trace: keep the snapshot independent of the temporary dir.
    let jsonl = r
        .jsonl
        .replace(&dir.path().to_string_lossy().into_owned(), "TMP");
    insta::assert_snapshot!(jsonl);
}

#[test]
fn every_event_of_a_branch_names_it_and_the_branches_overlap() {
    let r = run("tasks/candy-dual.yaml", seed(3));
    for e in &r.events {
        let v = serde_json::to_value(e).unwrap();
        if let Some(stage) = v["stage"].as_str().or(v["from"].as_str()) {
            let want = if LEFT.contains(&stage) {
                Some("left")
            } else if RIGHT.contains(&stage) {
                Some("right")
            } else {
                None
            };
            assert_eq!(v["branch"].as_str(), want, "{v}");
        }
    }
    // Both arms are at work at the same time: the right arm's first stage starts before the
    // left arm's first stage ends.
    let t = |what: &str, stage: &str| {
        r.events
            .iter()
            .find_map(|e| match e {
                Event::StageStarted { t_ms, stage: s, .. } if what == "start" && s == stage => {
                    Some(*t_ms)
                }
                Event::Transition { t_ms, from, .. } if what == "end" && from == stage => {
                    Some(*t_ms)
                }
                _ => None,
            })
            .unwrap()
    };
    assert!(t("start", "snickers#1") < t("end", "gummies"));
    assert!(t("start", "gummies") < t("end", "snickers#1"));
}

#[test]
fn five_hundred_seeds_of_candy_dual_keep_each_branch_in_order() {
    let dir = tempfile::tempdir().unwrap();
    let piped = crate::common::candy_dual_pipelined(dir.path());
    for task in ["tasks/candy-dual.yaml", piped.as_str()] {
        for s in 0..500 {
            let r = run(task, seed(s));
            assert_eq!(r.result.outcome, RunOutcome::Success, "{task} seed {s}");
            assert!(r.summary.sequence_errors.is_empty(), "{task} seed {s}");
            assert!(r.truth.left_undone.is_empty(), "{task} seed {s}");
            assert_eq!(done_in(&r, &LEFT), LEFT, "{task} seed {s}");
            assert_eq!(done_in(&r, &RIGHT), RIGHT, "{task} seed {s}");
            assert!(
                r.truth.unowned_moves.is_empty(),
                "{task} seed {s}: an arm moved in a stage that did not own it: {:?}",
                r.truth.unowned_moves
            );
        }
    }
}

#[test]
fn join_all_waits_for_both_branches_and_the_task_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let r = run(&dual(dir.path(), "all", "halt", 12), seed(4));
    assert_eq!(r.result.outcome, RunOutcome::Success);
    assert_eq!(
        r.truth.packed.first().map(String::as_str),
        Some("look"),
        "{:?}",
        r.truth.packed
    );
    assert_eq!(r.truth.packed.last().map(String::as_str), Some("close"));
    let join = events_of(&r, "join");
    assert_eq!(join.len(), 1);
    let Event::Join {
        outcome, completed, ..
    } = join[0]
    else {
        unreachable!()
    };
    assert_eq!(outcome, "completion");
    assert_eq!(completed, &["left", "right"]);
    assert!(events_of(&r, "halted").is_empty());
    assert!(r.truth.unowned_moves.is_empty());
}

#[test]
fn join_any_halts_the_other_branch_which_stops_and_goes_home() {
    let dir = tempfile::tempdir().unwrap();
    // The right arm's cup never comes free: only the left branch can finish.
    let cfg = SimConfig {
        stalls: vec!["grasp#1".parse::<Stall>().unwrap()],
        ..seed(5)
    };
    let r = run(&dual(dir.path(), "any", "halt", 60), cfg);
    assert_eq!(r.result.outcome, RunOutcome::Success, "{:?}", r.result);
    let halted = events_of(&r, "halted");
    assert_eq!(halted.len(), 1, "{halted:?}");
    let Event::Halted {
        branch,
        stage,
        reason,
        ..
    } = halted[0]
    else {
        unreachable!()
    };
    assert_eq!((branch.as_str(), stage.as_str()), ("right", "grasp#1"));
    assert_eq!(reason, "join any met");
    // Halting stopped that arm and sent it home, recorded in its branch.
    let stop_then_home: Vec<&str> = r
        .events
        .iter()
        .filter_map(|e| match e {
            Event::Stop { stage, reason, .. } if stage == "grasp#1" => Some(reason.as_str()),
            Event::Home { stage, .. } if stage == "grasp#1" => Some("home"),
            _ => None,
        })
        .collect();
    assert_eq!(stop_then_home, ["halt", "home"]);
    // The halt came right after the left branch's end, long before the stage's timeout.
    let left_end = r
        .events
        .iter()
        .find_map(|e| match e {
            Event::Transition { from, t_ms, .. } if from == "place" => Some(*t_ms),
            _ => None,
        })
        .unwrap();
    let Event::Halted { t_ms, .. } = halted[0] else {
        unreachable!()
    };
    assert!(*t_ms - left_end < 2000.0, "{t_ms} vs {left_end}");
    assert_eq!(r.truth.packed.last().map(String::as_str), Some("close"));
}

#[test]
fn a_failed_branch_halts_its_sibling_and_fails_the_region() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SimConfig {
        stalls: vec!["grasp#1".parse::<Stall>().unwrap()],
        ..seed(6)
    };
    let r = run(&dual(dir.path(), "all", "halt", 8), cfg);
    assert_eq!(r.result.outcome, RunOutcome::Aborted);
    assert_eq!(r.result.reason.as_deref(), Some("failure in pack"));
    let halted = events_of(&r, "halted");
    assert_eq!(halted.len(), 1);
    let Event::Halted { branch, reason, .. } = halted[0] else {
        unreachable!()
    };
    assert_eq!(branch, "left");
    assert_eq!(reason, "branch `right` failed");
    // `close` never ran.
    assert!(!r.truth.packed.iter().any(|s| s == "close"));
}

#[test]
fn with_continue_the_sibling_finishes_and_at_least_one_is_enough() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SimConfig {
        stalls: vec!["grasp#1".parse::<Stall>().unwrap()],
        ..seed(6)
    };
    let r = run(&dual(dir.path(), "{at_least: 1}", "continue", 8), cfg);
    assert_eq!(r.result.outcome, RunOutcome::Success, "{:?}", r.result);
    assert!(events_of(&r, "halted").is_empty());
    assert_eq!(
        done_in(&r, &["reach", "lift", "place"]),
        ["reach", "lift", "place"]
    );
    let Event::Join {
        completed, failed, ..
    } = events_of(&r, "join")[0]
    else {
        unreachable!()
    };
    assert_eq!(
        (completed.as_slice(), failed.as_slice()),
        (&["left".to_owned()][..], &["right".to_owned()][..])
    );
}

/// Sends a stop request when the `n`-th inference is recorded.
struct StopAfter {
    n: usize,
    seen: usize,
    req: StopRequest,
    tx: watch::Sender<Option<StopRequest>>,
}

impl TraceSink for StopAfter {
    fn record(&mut self, event: &Event, _: &str) -> std::io::Result<()> {
        if let Event::Inference { .. } = event {
            self.seen += 1;
            if self.seen == self.n {
                let _ = self.tx.send(Some(self.req.clone()));
            }
        }
        Ok(())
    }
}

fn stopped_run(req: StopRequest) -> Vec<Event> {
    let loaded = seqrun::spec::load_path("tasks/candy-dual.yaml".as_ref()).unwrap();
    let graph = seqrun::compile::compile(&loaded.task).unwrap();
    let memory = Memory::default();
    let (tx, rx) = watch::channel(None);
    let tracer = Tracer::new().with(memory.clone()).with(StopAfter {
        n: 15,
        seen: 0,
        req,
        tx,
    });
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(sim::run(
        &graph,
        seed(7),
        tracer,
        RunInfo::default(),
        Some(rx),
    ))
    .unwrap();
    memory.events()
}

#[test]
fn an_interrupt_stops_every_arm_and_sends_each_home() {
    let ev = stopped_run(StopRequest::Interrupt("SIGINT".into()));
    let stops: Vec<(&str, &str)> = ev
        .iter()
        .filter_map(|e| match e {
            Event::Stop { branch, reason, .. } if reason == "interrupt" => {
                Some((branch.as_deref().unwrap(), reason.as_str()))
            }
            _ => None,
        })
        .collect();
    assert_eq!(stops.len(), 2, "{stops:?}");
    let homes_after: Vec<&str> = ev
        .iter()
        .skip_while(|e| !matches!(e, Event::Stop { reason, .. } if reason == "interrupt"))
        .filter_map(|e| match e {
            Event::Home { branch, .. } => branch.as_deref(),
            _ => None,
        })
        .collect();
    let mut homes_after = homes_after;
    homes_after.sort_unstable();
    assert_eq!(homes_after, ["left", "right"]);
    let Some(Event::RunFinished {
        outcome, reason, ..
    }) = ev.last()
    else {
        panic!("the trace ends with run_finished")
    };
    assert_eq!(*outcome, RunOutcome::Interrupted);
    assert_eq!(reason.as_deref(), Some("SIGINT"));
}

#[test]
fn an_estop_stops_every_arm_and_sends_none_home() {
    let ev = stopped_run(StopRequest::Estop("test".into()));
    let at = ev
        .iter()
        .position(|e| matches!(e, Event::Stop { reason, .. } if reason == "estop"))
        .unwrap();
    assert!(!ev[at..].iter().any(|e| matches!(e, Event::Home { .. })));
    let Some(Event::RunFinished {
        outcome, reason, ..
    }) = ev.last()
    else {
        panic!("the trace ends with run_finished")
    };
    assert_eq!(*outcome, RunOutcome::Aborted);
    assert_eq!(reason.as_deref(), Some("estop"));
}

#[test]
fn graph_draws_fork_and_join() {
    let out = std::process::Command::new(BIN)
        .args(["graph", "tasks/candy-dual.yaml"])
        .output()
        .unwrap();
    assert!(out.status.success());
    insta::assert_snapshot!("candy_dual_dot", String::from_utf8(out.stdout).unwrap());
    let out = std::process::Command::new(BIN)
        .args(["graph", "tasks/candy-dual.yaml", "--format", "mermaid"])
        .output()
        .unwrap();
    insta::assert_snapshot!("candy_dual_mermaid", String::from_utf8(out.stdout).unwrap());
}

/// Runs candy-dual against the VLA and the robot driver at these loopback ports; it must
/// succeed. The trace's events.
fn candy_dual_over_zenoh(
    dir: &std::path::Path,
    vla_port: u16,
    robot_port: u16,
) -> Vec<serde_json::Value> {
    let trace = dir.join("t.jsonl");
    let o = crate::common::engine(&[
        "run",
        "tasks/candy-dual.yaml",
        "--vla",
        "zenoh",
        "--robot",
        "zenoh",
        "--connect",
        &format!("tcp/127.0.0.1:{vla_port}"),
        "--connect",
        &format!("tcp/127.0.0.1:{robot_port}"),
        "-q",
        "--trace",
        trace.to_str().unwrap(),
    ]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    crate::common::events(&trace)
}

/// The value `examples/vla_server.py --signature` fills a chunk with for a prompt.
fn signature(prompt: &str) -> f32 {
    0.01 + (crc32fast_like(prompt.as_bytes()) % 900) as f32 / 10000.0
}

/// zlib's CRC-32, as Python's `zlib.crc32`.
fn crc32fast_like(data: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in data {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

#[test]
fn over_zenoh_both_branches_ask_at_once_and_each_arm_takes_its_own_branch() {
    let dir = tempfile::tempdir().unwrap();
    let (vla_port, robot_port) = (crate::common::free_port(), crate::common::free_port());
    // Each chunk names its prompt in every value; each inference takes 50 ms, and the server
    // answers requests at the same time and says how many were in flight.
    let _vla = crate::common::python_vla(
        vla_port,
        &[
            "--schedule",
            "0.9*3,0.1",
            "--concurrent",
            "--signature",
            "--delay",
            "0.05",
        ],
    );
    let log = dir.path().join("robot.jsonl");
    let _robot = crate::common::python_robot(
        robot_port,
        &[
            "--hz",
            "200",
            "--image",
            "3x8x8",
            "--home-s",
            "0.2",
            "--log",
            log.to_str().unwrap(),
        ],
    );
    let ev = candy_dual_over_zenoh(dir.path(), vla_port, robot_port);
    // Two requests in flight at once: the server saw a second one arrive during the first.
    let overlapping = ev
        .iter()
        .filter(|e| e["event"] == "inference" && e["reply"]["server"]["in_flight"] == 2)
        .count();
    assert!(
        overlapping > 0,
        "no two requests were ever in flight together"
    );
    // Each arm's dimensions of every executed step are its own branch's, or held.
    let left: Vec<f32> = ["Pick up the gummies", "Pick up the kinder"]
        .map(signature)
        .to_vec();
    let right: Vec<f32> = ["Pick up the snickers", "Pick up the lollipop"]
        .map(signature)
        .to_vec();
    let home: Vec<f32> = vec![0.0, -0.96, 1.16, 0.0, -0.3, 0.0, 0.5];
    let steps: Vec<Vec<f32>> = std::fs::read_to_string(&log)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|e| e["op"] == "step")
        .map(|e| {
            e["state"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap() as f32)
                .collect()
        })
        .collect();
    assert!(!steps.is_empty());
    let mut both_moving = 0;
    let mut prev = vec![0.0f32; 14];
    for (k, row) in steps.iter().enumerate() {
        let arm = |r: &[f32], lo: usize| r[lo..lo + 7].to_vec();
        let mut moving = 0;
        for (lo, own) in [(0, &left), (7, &right)] {
            let now = arm(row, lo);
            if now == arm(&prev, lo) {
                continue;
            }
            // The driver holds a homing arm where it was; it only ever takes its own branch's
            // values (its prompt's signature on all seven) or home.
            // (The server adds a millionth per row of the chunk, 50 rows at most.)
            let own_signature = own
                .iter()
                .any(|s| now.iter().all(|v| *v >= s - 1e-6 && *v <= s + 1e-4));
            assert!(
                own_signature || now == home,
                "step {k}: arm at {lo} took {now:?}, not its own branch's"
            );
            moving += 1;
        }
        if moving == 2 {
            both_moving += 1;
        }
        prev.clone_from(row);
    }
    // Merged: in some control steps both arms moved, each to its own branch's values.
    assert!(both_moving > 0, "the arms never moved in the same step");
    // Per-arm homing went over the wire with its dimensions.
    let homes: Vec<serde_json::Value> = std::fs::read_to_string(&log)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|e| e["op"] == "home")
        .collect();
    assert_eq!(homes.len(), 6, "{homes:?}");
    for h in &homes {
        let dims: Vec<u64> = h["dims"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d.as_u64().unwrap())
            .collect();
        assert!(
            dims == (0..7).collect::<Vec<_>>() || dims == (7..14).collect::<Vec<_>>(),
            "{h}"
        );
    }
}

#[test]
fn over_zenoh_the_python_vla_and_sim_serve_run_both_branches_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let (vla_port, robot_port) = (crate::common::free_port(), crate::common::free_port());
    let _vla = crate::common::python_vla(
        vla_port,
        &["--schedule", "0.9*3,0.1", "--concurrent", "--delay", "0.02"],
    );
    let _robot = crate::common::sim_serve_task(
        "tasks/candy-dual.yaml",
        robot_port,
        &["--only", "robot", "--sim-image", "8x8"],
    );
    let ev = candy_dual_over_zenoh(dir.path(), vla_port, robot_port);
    // Requests of the two branches overlapped in time, seen from the engine: an inference of
    // one branch was sent before one of the other came back.
    let spans = |b: &str| -> Vec<(f64, f64)> {
        ev.iter()
            .filter(|e| e["event"] == "inference" && e["branch"] == b)
            .map(|e| {
                let t = e["t_ms"].as_f64().unwrap();
                (t - e["latency_ms"].as_f64().unwrap(), t)
            })
            .collect()
    };
    let (l, r) = (spans("left"), spans("right"));
    let overlaps = l
        .iter()
        .filter(|a| r.iter().any(|b| a.0 < b.1 && b.0 < a.1))
        .count();
    assert!(
        overlaps > 0,
        "no request of one branch overlapped one of the other"
    );
    assert!(ev.iter().any(|e| e["reply"]["server"]["in_flight"] == 2));
    // Both arms went home on their own, each stage once.
    let homes = ev.iter().filter(|e| e["event"] == "home").count();
    assert_eq!(homes, 6);
}

#[test]
fn the_summary_shows_the_branches_side_by_side_and_plot_draws_a_lane_each() {
    let dir = tempfile::tempdir().unwrap();
    let trace = dir.path().join("t.jsonl");
    let o = seqrun(&[
        "tasks/candy-dual.yaml",
        "-q",
        "--seed",
        "2",
        "--trace",
        trace.to_str().unwrap(),
    ]);
    assert!(o.status.success());
    let out = String::from_utf8(o.stdout).unwrap();
    let cells = |l: &str| -> Vec<String> {
        l.trim_matches('│')
            .split('┆')
            .map(|c| c.trim().to_owned())
            .collect()
    };
    let tables: Vec<Vec<Vec<String>>> = out
        .split("\n┌")
        .skip(1)
        .map(|t| {
            t.lines()
                .filter(|l| l.starts_with('│'))
                .map(cells)
                .collect()
        })
        .collect();
    assert_eq!(tables.len(), 2, "{out}");
    // The stage table has a branch column; every row as many cells as the header.
    assert_eq!(tables[0][0][2], "branch", "{out}");
    for t in &tables {
        assert!(t[0].iter().all(|h| !h.is_empty()), "{:?}", t[0]);
        assert!(t.iter().all(|r| r.len() == t[0].len()), "{out}");
    }
    // The region's table: a column per branch, its stages in order.
    assert!(out.contains("region pack (join all):"), "{out}");
    assert_eq!(tables[1][0], ["branch left", "branch right"]);
    let column = |k: usize| -> Vec<String> {
        tables[1][1..]
            .iter()
            .map(|r| r[k].split(' ').next().unwrap().to_owned())
            .collect()
    };
    assert_eq!(column(0), LEFT);
    assert_eq!(column(1), RIGHT);
    let svg = dir.path().join("p.svg");
    let o = seqrun(&["plot", trace.to_str().unwrap(), "-o", svg.to_str().unwrap()]);
    assert!(o.status.success());
    let text = std::fs::read_to_string(&svg).unwrap();
    for label in ["branch left", "branch right", "gummies", "lollipop"] {
        assert!(text.contains(label), "no `{label}` in the plot");
    }
}

#[test]
fn bench_parallel_finds_candy_dual_at_most_six_tenths_of_candy() {
    let o = seqrun(&["bench", "parallel", "--seeds", "20", "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rows: Vec<serde_json::Value> = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(rows.len(), 4);
    for r in &rows {
        assert_eq!(r["completed"], 20, "{r}");
        assert_eq!(r["sequence_errors"], 0, "{r}");
        assert_eq!(r["order_errors"], 0, "{r}");
        assert_eq!(r["unowned_moves"], 0, "{r}");
        // Makespan is virtual time on the simulator: a property of the run, not of the machine.
        if r["task"].as_str().unwrap().ends_with("candy-dual.yaml") {
            assert!(r["makespan_ratio"].as_f64().unwrap() <= 0.6, "{r}");
        } else {
            assert_eq!(r["makespan_ratio"], 1.0);
        }
    }
}

#[test]
fn a_run_interrupted_in_a_region_resumes_it_and_completes() {
    let dir = tempfile::tempdir().unwrap();
    let task = dir.path().join("candy-dual.yaml");
    std::fs::copy("tasks/candy-dual.yaml", &task).unwrap();
    let loaded = seqrun::spec::load_path(&task).unwrap();
    let graph = seqrun::compile::compile(&loaded.task).unwrap();
    let first = dir.path().join("first.jsonl");
    let (tx, rx) = watch::channel(None);
    let tracer = Tracer::new()
        .with(seqrun::trace::JsonlFile::create(&first).unwrap())
        .with(StopAfter {
            n: 40,
            seen: 0,
            req: StopRequest::Interrupt("SIGINT".into()),
            tx,
        });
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
    rt.block_on(sim::run(&graph, seed(8), tracer, info, Some(rx)))
        .unwrap();
    let ev = crate::common::events(&first);
    assert_eq!(ev.last().unwrap()["outcome"], "interrupted");
    let second = dir.path().join("second.jsonl");
    let o = seqrun(&[
        "resume",
        first.to_str().unwrap(),
        "--trace",
        second.to_str().unwrap(),
        "-q",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ev2 = crate::common::events(&second);
    assert!(
        ev2.iter().any(|e| e["event"] == "fork"),
        "the region runs again"
    );
    let last = ev2.last().unwrap();
    assert_eq!(last["outcome"], "success");
    assert_eq!(last["completed"], 6);
}

#[test]
fn sim_record_writes_a_dataset_of_a_task_with_parallel_regions() {
    // Each branch's stage attempts are episodes of their own, with the simulator's features
    // and ground-truth labels (every one of them ends done).
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("ds");
    let o = crate::common::engine(&[
        "sim",
        "record",
        "tasks/candy-dual.yaml",
        "--episodes",
        "2",
        "--sim-image",
        "24x32",
        "--lerobot",
        ds.to_str().unwrap(),
    ]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("recorded 12 episodes"),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    let script = format!(
        "import json, pyarrow.dataset as ds\n\
         t = ds.dataset('{d}/data', format='parquet').to_table().to_pydict()\n\
         eps = sorted(set(t['episode_index']))\n\
         last = [[l for l, i in zip(t['subtask.in_progress'], t['episode_index']) if i == e][-1] for e in eps]\n\
         print(json.dumps([len(eps), sorted(set(last)), sorted(set(t['subtask.label_source']))]))",
        d = ds.display()
    );
    assert_eq!(
        crate::common::python_script(&script).trim(),
        r#"[12, [0], ["truth"]]"#
    );
}

#[test]
fn a_region_inside_a_repeated_group_runs_once_per_repetition() {
    let dir = tempfile::tempdir().unwrap();
    let src = std::fs::read_to_string("tasks/candy-dual.yaml").unwrap();
    let head = &src[..src.find("subtasks:").unwrap()];
    let task = dir.path().join("boxes.yaml");
    std::fs::write(
        &task,
        format!(
            "{head}subtasks:
  - group: box
    repeat: 2
    subtasks:
      - parallel:
          branches:
            - - {{id: gummies, prompt: Pick up the gummies, arm: left}}
            - - {{id: snickers, prompt: Pick up the snickers, arm: right}}
      - {{id: close, prompt: Close the box, arm: both}}
"
        ),
    )
    .unwrap();
    let r = run(task.to_str().unwrap(), seed(9));
    assert_eq!(r.result.outcome, RunOutcome::Success);
    let forks: Vec<&str> = r
        .events
        .iter()
        .filter_map(|e| match e {
            Event::Fork { region, .. } => Some(region.as_str()),
            _ => None,
        })
        .collect();
    assert_eq!(forks, ["box#1/parallel", "box#2/parallel"]);
    // Each box is packed by both arms before it is closed.
    let p = &r.truth.packed;
    let at = |s: &str| p.iter().position(|x| x == s).unwrap();
    for k in 1..=2 {
        assert!(at(&format!("box#{k}/gummies")) < at(&format!("box#{k}/close")));
        assert!(at(&format!("box#{k}/snickers")) < at(&format!("box#{k}/close")));
    }
    assert!(at("box#1/close") < at("box#2/gummies"));
}

/// candy-dual with the right arm's snickers slipping from the gripper (seed 2).
fn right_arm_slips() -> SimConfig {
    SimConfig {
        fail_rate: 0.05,
        fail_on: vec!["snickers".into()],
        ..seed(2)
    }
}

fn faults(r: &Run) -> Vec<(Option<&str>, &str, &str)> {
    r.events
        .iter()
        .filter_map(|e| match e {
            Event::Fault {
                branch,
                stage,
                kind,
                ..
            } => Some((branch.as_deref(), stage.as_str(), kind.as_str())),
            _ => None,
        })
        .collect()
}

#[test]
fn a_slip_of_the_right_arm_fails_only_the_right_branchs_stage() {
    let r = run("tasks/candy-dual.yaml", right_arm_slips());
    assert_eq!(r.truth.dropped, ["snickers#1"]);
    // The fault is the right arm's alone; the left arm's gummies goes on until the join
    // (`all`, a branch failed) halts it.
    assert_eq!(faults(&r), [(Some("right"), "snickers#1", "dropped")]);
    let Event::Join { failed, halted, .. } = events_of(&r, "join")[0] else {
        unreachable!()
    };
    assert_eq!(
        (failed.as_slice(), halted.as_slice()),
        (&["right".to_owned()][..], &["left".to_owned()][..])
    );
    assert!(
        !r.events.iter().any(|e| matches!(e, Event::Stop { branch: Some(b), reason, .. } if b == "left" && reason == "fault")),
        "the left arm was not stopped for the right arm's fault"
    );
}

#[test]
fn with_continue_the_other_arm_packs_everything_despite_the_slip() {
    // The same slip, in a region that lets the other branch go on and is done with one: the
    // left arm packs its three sweets undisturbed, each at its first attempt.
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string("tasks/candy-dual.yaml")
        .unwrap()
        .replace("join: all ", "join: {at_least: 1} ")
        .replace("on_failure: halt ", "on_failure: continue ");
    let task = dir.path().join("candy-dual.yaml");
    std::fs::write(&task, text).unwrap();
    let r = run(task.to_str().unwrap(), right_arm_slips());
    assert_eq!(r.result.outcome, RunOutcome::Success, "{:?}", r.result);
    assert_eq!(r.truth.dropped, ["snickers#1"]);
    assert_eq!(faults(&r), [(Some("right"), "snickers#1", "dropped")]);
    let left: Vec<(String, u32)> = r
        .events
        .iter()
        .filter_map(|e| match e {
            Event::StageStarted {
                stage,
                attempt,
                branch: Some(b),
                ..
            } if b == "left" => Some((stage.clone(), *attempt)),
            _ => None,
        })
        .collect();
    assert_eq!(
        left,
        [
            ("gummies".to_owned(), 1),
            ("kinder#1".to_owned(), 1),
            ("kinder#2".to_owned(), 1)
        ]
    );
    assert_eq!(
        done_in(&r, &["gummies", "kinder#1", "kinder#2"]),
        ["gummies", "kinder#1", "kinder#2"]
    );
    assert!(events_of(&r, "halted").is_empty());
    let Event::Join {
        completed, failed, ..
    } = events_of(&r, "join")[0]
    else {
        unreachable!()
    };
    assert_eq!(
        (completed.as_slice(), failed.as_slice()),
        (&["left".to_owned()][..], &["right".to_owned()][..])
    );
}
