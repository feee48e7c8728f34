//! Full execution traces on the simulator: snapshot-tested for the shipped tasks and for
//! stressed runs, byte-identical for a seed, and correct over many seeds.

use crate::common::{run, seed};
use seqrun::sim::{SimConfig, Stall};
use seqrun::trace::{Event, GateDecision, RunOutcome};

const CANDY: [&str; 6] = [
    "gummies",
    "kinder#1",
    "kinder#2",
    "snickers#1",
    "snickers#2",
    "lollipop",
];
const SALAD: [&str; 7] = [
    "spinach",
    "coleslaw",
    "meatball",
    "chicken",
    "tomato",
    "sauce",
    "container",
];

#[test]
fn candy_trace() {
    let r = run("tasks/candy.yaml", seed(1));
    assert_eq!(r.result.outcome, RunOutcome::Success);
    assert_eq!(r.summary.completed(), CANDY);
    insta::assert_snapshot!(r.jsonl);
}

#[test]
fn salad_trace() {
    let r = run("tasks/salad.yaml", seed(1));
    assert_eq!(r.result.outcome, RunOutcome::Success);
    assert_eq!(r.summary.completed(), SALAD);
    assert_eq!(r.truth.packed, SALAD);
    insta::assert_snapshot!(r.jsonl);
}

#[test]
fn same_seed_same_bytes_other_seed_other_bytes() {
    let a = run("tasks/candy.yaml", seed(42));
    let b = run("tasks/candy.yaml", seed(42));
    let c = run("tasks/candy.yaml", seed(43));
    assert_eq!(a.jsonl, b.jsonl);
    assert_ne!(a.jsonl, c.jsonl);
}

#[test]
fn two_hundred_seeds_of_candy_pack_in_order_without_sequence_errors() {
    for s in 0..200 {
        let r = run("tasks/candy.yaml", seed(s));
        assert_eq!(r.result.outcome, RunOutcome::Success, "seed {s}");
        assert_eq!(r.summary.completed(), CANDY, "seed {s}");
        assert_eq!(r.truth.packed, CANDY, "seed {s}");
        assert!(
            r.summary.sequence_errors.is_empty(),
            "seed {s}: {:?}",
            r.summary.sequence_errors
        );
        assert!(
            r.truth.left_undone.is_empty(),
            "seed {s}: {:?}",
            r.truth.left_undone
        );
    }
}

#[test]
fn every_line_is_an_event_and_run_finished_is_last() {
    let r = run("tasks/candy.yaml", seed(5));
    let parsed = seqrun::trace::read_jsonl(&r.jsonl).unwrap();
    assert_eq!(parsed, r.events);
    assert!(matches!(parsed.first(), Some(Event::RunStarted { .. })));
    assert!(matches!(parsed.last(), Some(Event::RunFinished { .. })));
}

#[test]
fn the_chunk_that_came_with_a_low_p_is_never_executed() {
    let r = run("tasks/candy.yaml", seed(9));
    // Ground truth is the simulator's, not a step of the executor.
    let steps: Vec<&Event> = r
        .events
        .iter()
        .filter(|e| !matches!(e, Event::Truth { .. }))
        .collect();
    for w in steps.windows(2) {
        if let Event::Inference {
            gate: GateDecision::Complete,
            ..
        } = &w[0]
        {
            assert!(matches!(w[1], Event::Stop { .. }), "{:?}", w[1]);
        }
        if let Event::Actions { .. } = w[1] {
            assert!(
                matches!(
                    w[0],
                    Event::Inference {
                        gate: GateDecision::Continue,
                        ..
                    }
                ),
                "actions after {:?}",
                w[0]
            );
        }
    }
}

#[test]
fn stressed_noisy_p_leaves_stages_early() {
    // At high noise, a single low p (no debounce) ends stages before their work is done.
    let r = run(
        "tests/tasks/stress.yaml",
        SimConfig {
            noise: 0.3,
            ..seed(1)
        },
    );
    assert!(!r.summary.sequence_errors.is_empty());
    insta::assert_snapshot!(r.jsonl);
}

#[test]
fn stressed_spurious_dip_is_held_by_debounce() {
    let cfg = SimConfig {
        dip_rate: 0.15,
        ..seed(4)
    };
    let with = run("tests/tasks/debounce.yaml", cfg.clone());
    let holds = with
        .events
        .iter()
        .filter(|e| {
            matches!(
                e,
                Event::Inference {
                    gate: GateDecision::Hold,
                    ..
                }
            )
        })
        .count();
    assert!(holds > 0, "no dip was held");
    assert!(
        with.summary.sequence_errors.is_empty(),
        "{:?}",
        with.summary.sequence_errors
    );
    assert_eq!(with.result.outcome, RunOutcome::Success);
    // The same dips without debounce end a stage early.
    let without = run("tests/tasks/stress.yaml", cfg);
    assert!(!without.summary.sequence_errors.is_empty());
    insta::assert_snapshot!(with.jsonl);
}

/// For each held reply followed by another reply of its stage attempt: its stage, and whether
/// the robot executed actions between the two. Synchronous, an `actions` event comes between
/// them; pipelined, the rows executed since the hold are counted when the next reply closes
/// the segment, in the `actions` event right after that reply's `inference`.
fn worked_after_holds(events: &[Event], pipelined: bool) -> Vec<(String, bool)> {
    let inference = |e: &Event| match e {
        Event::Inference { stage, gate, .. } => Some((stage.clone(), *gate)),
        _ => None,
    };
    let mut out = Vec::new();
    for (i, e) in events.iter().enumerate() {
        let Some((stage, GateDecision::Hold)) = inference(e) else {
            continue;
        };
        let Some(j) = (i + 1..events.len()).find(|&j| inference(&events[j]).is_some()) else {
            continue;
        };
        if inference(&events[j]).unwrap().0 != stage {
            continue;
        }
        let actions = |e: &Event| matches!(e, Event::Actions { stage: s, steps, .. } if *s == stage && *steps > 0);
        let worked = if pipelined {
            events.get(j + 1).is_some_and(actions)
        } else {
            events[i + 1..j].iter().any(actions)
        };
        out.push((stage, worked));
    }
    out
}

#[test]
fn with_hold_work_a_held_replys_chunk_is_executed_and_with_hold_still_it_is_not() {
    // The dips of the debounce test: with `hold: work` (the defaults') the robot works on
    // through every hold of `reach` and `grasp`, and stands still through those of `place`,
    // which says `hold: still`; without `hold` it stands still through all of them.
    // Synchronous and pipelined; the runs still pack everything in order.
    let cfg = SimConfig {
        dip_rate: 0.15,
        ..seed(4)
    };
    let dir = tempfile::tempdir().unwrap();
    let work_file = std::fs::read_to_string("tests/tasks/debounce-work.yaml").unwrap();
    let still_file = std::fs::read_to_string("tests/tasks/debounce.yaml").unwrap();
    let pipelined = |text: &str, name: &str| {
        let path = dir.path().join(name);
        // Pipelined, `p` is asked about five times as often: a longer debounce for the dips.
        let text = text.replacen(
            "  debounce: 2\n",
            "  debounce: 4\n  inference: pipelined\n",
            1,
        );
        assert!(text.contains("inference: pipelined"));
        std::fs::write(&path, text).unwrap();
        path.to_str().unwrap().to_owned()
    };
    let runs = [
        ("tests/tasks/debounce-work.yaml".to_owned(), true, false),
        ("tests/tasks/debounce.yaml".to_owned(), false, false),
        (pipelined(&work_file, "work.yaml"), true, true),
        (pipelined(&still_file, "still.yaml"), false, true),
    ];
    for (file, work, piped) in runs {
        let r = run(&file, cfg.clone());
        assert_eq!(r.result.outcome, RunOutcome::Success, "{file}");
        assert!(
            r.summary.sequence_errors.is_empty(),
            "{file}: {:?}",
            r.summary.sequence_errors
        );
        let holds = worked_after_holds(&r.events, piped);
        for stage in ["reach", "grasp", "place"] {
            let of: Vec<bool> = holds
                .iter()
                .filter(|(s, _)| s == stage)
                .map(|h| h.1)
                .collect();
            assert!(!of.is_empty(), "{file}: no hold in {stage}");
            let expect = work && stage != "place";
            assert!(of.iter().all(|&w| w == expect), "{file}: {stage}: {of:?}");
        }
        if file.ends_with("debounce-work.yaml") {
            insta::assert_snapshot!(r.jsonl);
        }
    }
}

#[test]
fn stressed_stall_times_out_and_is_skipped() {
    let r = run(
        "tests/tasks/stress.yaml",
        SimConfig {
            stalls: vec!["place".parse::<Stall>().unwrap()],
            ..seed(5)
        },
    );
    // The run reaches the end, but a skipped stage means it did not succeed.
    assert_eq!(r.result.outcome, RunOutcome::Failed);
    assert_eq!(
        r.result.reason.as_deref(),
        Some("stages skipped: place (timeout)")
    );
    let last = r.summary.stages.last().unwrap();
    assert_eq!(last.reason.as_deref(), Some("timeout"));
    assert_eq!(r.truth.packed, ["reach", "grasp"]);
    insta::assert_snapshot!(r.jsonl);
}

#[test]
fn stressed_stall_is_retried_until_it_clears() {
    // `grasp` stalls on its first two attempts; the policy allows two retries.
    let r = run(
        "tests/tasks/stress.yaml",
        SimConfig {
            stalls: vec!["grasp:2".parse::<Stall>().unwrap()],
            ..seed(6)
        },
    );
    assert_eq!(r.result.outcome, RunOutcome::Success);
    let grasp = &r.summary.stages[1];
    assert_eq!(
        (grasp.attempts, grasp.reason.as_deref()),
        (3, Some("completion"))
    );
    assert_eq!(r.truth.packed, ["reach", "grasp", "place"]);
    insta::assert_snapshot!(r.jsonl);
}

#[test]
fn stressed_stall_beyond_the_retries_aborts_at_home() {
    let r = run(
        "tests/tasks/stress.yaml",
        SimConfig {
            stalls: vec!["grasp".parse::<Stall>().unwrap()],
            ..seed(7)
        },
    );
    assert_eq!(r.result.outcome, RunOutcome::Aborted);
    assert_eq!(r.result.reason.as_deref(), Some("timeout in grasp"));
    let n = r.events.len();
    assert!(
        matches!(r.events[n - 2], Event::Home { .. }),
        "{:?}",
        r.events[n - 2]
    );
    assert_eq!(r.summary.stages[1].attempts, 3);
    insta::assert_snapshot!(r.jsonl);
}

#[test]
fn stressed_faults_back_off_resume_and_at_the_limit_fail_the_stage() {
    let r = run(
        "tests/tasks/stress.yaml",
        SimConfig {
            fault_rate: 0.45,
            ..seed(11)
        },
    );
    let steps: Vec<&Event> = r
        .events
        .iter()
        .filter(|e| !matches!(e, Event::Truth { .. }))
        .collect();
    let mut resumed = 0;
    for w in steps.windows(2) {
        if let Event::Fault { consecutive, .. } = w[0] {
            // The robot is stopped at the first fault of a streak; a faulty reply never moves it.
            if *consecutive == 1 {
                assert!(matches!(w[1], Event::Stop { .. }), "{:?}", w[1]);
            }
            assert!(!matches!(w[1], Event::Actions { .. }), "{:?}", w[1]);
            resumed += usize::from(matches!(w[1], Event::Inference { .. }));
        }
    }
    assert!(resumed > 0, "no stage resumed after a fault");
    // Three faults in a row fail the stage; `on_failure` then retries it.
    let limit = r
        .events
        .iter()
        .any(|e| matches!(e, Event::Fault { consecutive: 3, .. }));
    let retried = r.summary.stages.iter().any(|s| s.attempts > 1);
    assert!(limit && retried, "the fault limit was never reached");
    insta::assert_snapshot!(r.jsonl);
}

#[test]
fn a_stage_with_a_time_budget_completes_on_it_and_the_others_on_p() {
    let text = std::fs::read_to_string("tasks/candy.yaml").unwrap().replace(
        "  - id: gummies\n    prompt: Pick up the gummies\n    arm: left\n",
        "  - id: gummies\n    prompt: Pick up the gummies\n    arm: left\n    completion: {budget_s: 2.5}\n",
    );
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("candy.yaml");
    std::fs::write(&path, text).unwrap();
    let r = run(path.to_str().unwrap(), seed(2));
    let stops: Vec<(String, String, f64)> = r
        .events
        .iter()
        .filter_map(|e| match e {
            Event::Stop { stage, reason, .. } => Some((stage.clone(), reason.clone(), 0.0)),
            _ => None,
        })
        .collect();
    assert_eq!(stops[0].0, "gummies");
    assert_eq!(stops[0].1, "budget");
    assert!(stops[1..].iter().all(|s| s.1 == "completion"), "{stops:?}");
    // 2.5 s is too short for the gummies: left undone, a sequence error, and the run goes on.
    let gummies = &r.summary.stages[0];
    assert!(gummies.duration_ms >= 2500.0 && gummies.duration_ms < 3200.0);
    assert_eq!(r.summary.sequence_errors, ["gummies"]);
    assert_eq!(r.result.outcome, RunOutcome::Success);
}

/// The events of a trace from the first `stage_started` on, as JSON lines.
fn after_start(jsonl: &str) -> Vec<&str> {
    jsonl.lines().skip(1).collect()
}

#[test]
fn a_task_that_ends_with_stay_does_not_go_home_after_its_last_stage() {
    // `end: stay` on candy: the run is candy's event for event until the last stage's stop;
    // then a `finish` (motion `stay`, no time) where candy's last `home` was, and the rest
    // follows at once.
    let plain = run("tasks/candy.yaml", seed(1));
    let stay = run("tests/tasks/candy-stay.yaml", seed(1));
    assert_eq!(stay.result.outcome, RunOutcome::Success);
    assert_eq!(stay.summary.completed(), CANDY);
    let (a, b) = (after_start(&plain.jsonl), after_start(&stay.jsonl));
    assert_eq!(a.len(), b.len());
    let home = a.len() - 3;
    assert_eq!(a[..home], b[..home]);
    assert!(a[home].starts_with(r#"{"event":"home","#), "{}", a[home]);
    assert!(
        b[home].starts_with(r#"{"event":"finish","#)
            && b[home].contains(r#""motion":"stay","duration_ms":0.0"#),
        "{}",
        b[home]
    );
    let homes = |r: &crate::common::Run| {
        r.events
            .iter()
            .filter(|e| matches!(e, Event::Home { .. }))
            .count()
    };
    assert_eq!(homes(&stay), homes(&plain) - 1);
    insta::assert_snapshot!(stay.jsonl);
}

#[test]
fn a_task_that_ends_with_a_pose_goes_there_instead_of_home() {
    let plain = run("tasks/candy.yaml", seed(1));
    let pose = run("tests/tasks/candy-end-pose.yaml", seed(1));
    assert_eq!(pose.result.outcome, RunOutcome::Success);
    let (a, b) = (after_start(&plain.jsonl), after_start(&pose.jsonl));
    let home = a.len() - 3;
    assert_eq!(a[..home], b[..home]);
    // The motion takes the time a homing takes on the simulator.
    let took = |e: &Event| match e {
        Event::Home { duration_ms, .. } | Event::Finish { duration_ms, .. } => Some(*duration_ms),
        _ => None,
    };
    let last_home = plain.events.iter().rev().find_map(took).unwrap();
    let finish = pose
        .events
        .iter()
        .find_map(|e| match e {
            Event::Finish { motion, stage, .. } => Some((motion.clone(), stage.clone(), took(e))),
            _ => None,
        })
        .unwrap();
    assert_eq!(finish, ("pose".into(), "lollipop".into(), Some(last_home)));
    insta::assert_snapshot!(pose.jsonl);
}

#[test]
fn a_last_stage_that_does_not_complete_goes_home_whatever_the_end_says() {
    // The last stage stalls and is skipped (`on_timeout: skip`): the run reaches the end
    // without completing it, so the robot goes home as after any stage left undone.
    let text = std::fs::read_to_string("tests/tasks/stress.yaml")
        .unwrap()
        .replace("subtasks:\n", "end: stay\n\nsubtasks:\n");
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("stress.yaml");
    std::fs::write(&path, text).unwrap();
    let r = run(
        path.to_str().unwrap(),
        SimConfig {
            stalls: vec!["place".parse::<Stall>().unwrap()],
            ..seed(5)
        },
    );
    assert_eq!(r.result.outcome, RunOutcome::Failed);
    assert!(!r.events.iter().any(|e| matches!(e, Event::Finish { .. })));
    assert!(matches!(
        r.events
            .iter()
            .rev()
            .find(|e| matches!(e, Event::Home { .. } | Event::Transition { .. })),
        Some(Event::Transition { .. })
    ));
    let last_home = r.events.iter().rev().find_map(|e| match e {
        Event::Home { stage, .. } => Some(stage.as_str()),
        _ => None,
    });
    assert_eq!(last_home, Some("place"));
}
