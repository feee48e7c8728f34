//! Control flow on the simulator: groups, `next` rules, recovery and any-order groups. The
//! shipped tasks that use them are snapshot-tested on fixed seeds and run in the expected order
//! without sequence errors over 500 seeds; each construct's behaviour is checked on its own.

use std::collections::BTreeSet;

use crate::common::{BIN, Run, run, seed};
use seqrun::sim::{SimConfig, Stall};
use seqrun::trace::{Event, RunOutcome};

const SALAD_RECOVERY: [&str; 8] = [
    "spinach",
    "coleslaw",
    "right_items/meatball",
    "right_items/chicken",
    "right_items/tomato",
    "right_items/sauce",
    "check",
    "container",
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

fn three_salads() -> Vec<String> {
    (1..=3)
        .flat_map(|k| SALAD.iter().map(move |s| format!("dish#{k}/{s}")))
        .collect()
}

const SWEETS: [&str; 6] = [
    "sweets/gummies",
    "sweets/kinder#1",
    "sweets/kinder#2",
    "sweets/snickers#1",
    "sweets/snickers#2",
    "sweets/lollipop",
];

/// Stages in the order they started (each attempt once).
fn started(r: &Run) -> Vec<String> {
    r.events
        .iter()
        .filter_map(|e| match e {
            Event::StageStarted { stage, .. } => Some(stage.clone()),
            _ => None,
        })
        .collect()
}

fn decisions(r: &Run) -> Vec<(String, bool, serde_json::Value, Option<String>)> {
    r.events
        .iter()
        .filter_map(|e| match e {
            Event::Decision {
                rule,
                held,
                values,
                to,
                ..
            } => Some((rule.clone(), *held, values.clone(), to.clone())),
            _ => None,
        })
        .collect()
}

/// Right-arm items slip 30 % of the time.
fn slippery(s: u64) -> SimConfig {
    SimConfig {
        fail_rate: 0.3,
        fail_on: vec!["right_items".into()],
        ..seed(s)
    }
}

#[test]
fn salad_recovery_trace() {
    let r = run("tasks/salad-recovery.yaml", slippery(5));
    assert_eq!(r.result.outcome, RunOutcome::Success);
    // Items slipped; each was put back by its recovery, then packed on the next attempt.
    assert!(!r.truth.dropped.is_empty());
    assert_eq!(r.truth.dropped, r.truth.recovered);
    let order = started(&r);
    for item in &r.truth.dropped {
        let at = order.iter().position(|s| s == item).unwrap();
        assert_eq!(order[at + 1], format!("{item}/regrasp"));
        assert_eq!(&order[at + 2], item);
    }
    let packed: Vec<&str> = r
        .truth
        .packed
        .iter()
        .map(String::as_str)
        .filter(|s| !s.ends_with("/regrasp"))
        .collect();
    assert_eq!(packed, SALAD_RECOVERY);
    assert!(r.summary.sequence_errors.is_empty());
    insta::assert_snapshot!(r.jsonl);
}

#[test]
fn three_salads_trace() {
    let r = run("tasks/three-salads.yaml", seed(1));
    assert_eq!(r.result.outcome, RunOutcome::Success);
    assert_eq!(started(&r), three_salads());
    assert_eq!(r.truth.packed, three_salads());
    insta::assert_snapshot!(r.jsonl);
}

#[test]
fn candy_any_order_trace() {
    // Half the sweets are blocked for a while at the start; the scores steer around them.
    let r = run(
        "tasks/candy-any-order.yaml",
        SimConfig {
            block_rate: 0.5,
            ..seed(1)
        },
    );
    assert_eq!(r.result.outcome, RunOutcome::Success);
    let order = started(&r);
    assert_eq!(
        order.iter().collect::<BTreeSet<_>>(),
        SWEETS
            .iter()
            .map(|s| s.to_string())
            .collect::<BTreeSet<_>>()
            .iter()
            .collect()
    );
    assert_eq!(order.len(), 6);
    assert_ne!(order, SWEETS, "the scene's order, not the listed one");
    assert!(
        r.truth.prompted_blocked.is_empty(),
        "{:?}",
        r.truth.prompted_blocked
    );
    let d = decisions(&r);
    assert_eq!(d.len(), 6);
    // The first pick has no reply to read; every later one goes by the scores.
    assert_eq!(d[0].2["by"], "missing");
    assert!(d[1..].iter().all(|x| x.2["by"] == "state"), "{d:?}");
    assert_eq!(r.summary.wrong_decisions, Vec::<String>::new());
    assert_eq!(r.summary.judged_decisions, 5);
    insta::assert_snapshot!(r.jsonl);
}

#[test]
fn five_hundred_seeds_of_each_new_task_run_in_order_without_sequence_errors() {
    let three = three_salads();
    let mut false_alarms = 0;
    for s in 0..500 {
        let r = run("tasks/salad-recovery.yaml", seed(s));
        assert_eq!(r.result.outcome, RunOutcome::Success, "seed {s}");
        assert!(r.summary.sequence_errors.is_empty(), "seed {s}");
        let order = started(&r);
        if order != SALAD_RECOVERY {
            // The check's `missing` output is noisy: once in a while it reads high with
            // nothing missing, and the run goes over the right-arm items once more (each
            // completes at once, being done). Ground truth calls that decision wrong.
            let again: Vec<&str> = SALAD_RECOVERY[..7]
                .iter()
                .chain(&SALAD_RECOVERY[2..])
                .copied()
                .collect();
            assert_eq!(order, again, "seed {s}");
            assert_eq!(
                r.summary.wrong_decisions,
                ["check.next[0]@check"],
                "seed {s}"
            );
            false_alarms += 1;
        } else {
            assert!(r.summary.wrong_decisions.is_empty(), "seed {s}");
        }
        let r = run("tasks/three-salads.yaml", seed(s));
        assert_eq!(r.result.outcome, RunOutcome::Success, "seed {s}");
        assert_eq!(started(&r), three, "seed {s}");
        assert!(r.summary.sequence_errors.is_empty(), "seed {s}");
        let r = run("tasks/candy-any-order.yaml", seed(s));
        assert_eq!(r.result.outcome, RunOutcome::Success, "seed {s}");
        let mut order = started(&r);
        order.sort();
        let mut sweets = SWEETS.to_vec();
        sweets.sort_unstable();
        assert_eq!(order, sweets, "seed {s}: each sweet exactly once");
        assert!(r.summary.sequence_errors.is_empty(), "seed {s}");
    }
    assert!(false_alarms <= 5, "{false_alarms} false alarms in 500 runs");
}

#[test]
fn recovery_is_bounded_and_a_failed_recovery_leaves_the_item_to_the_check() {
    // The meatball slips on every attempt: two recoveries, then the item is skipped; the check
    // sees it missing and goes back over the right-arm items once, where the meatball, still
    // on the table with no recovery left, stalls until its timeout and is skipped again.
    let r = run(
        "tasks/salad-recovery.yaml",
        SimConfig {
            fail_rate: 1.0,
            fail_on: vec!["meatball".into()],
            ..seed(2)
        },
    );
    let order = started(&r);
    let count = |id: &str| order.iter().filter(|s| *s == id).count();
    assert_eq!(count("right_items/meatball/regrasp"), 2, "{order:?}");
    assert_eq!(count("right_items/meatball"), 4, "{order:?}");
    assert_eq!(count("check"), 2);
    assert_eq!(r.result.outcome, RunOutcome::Failed);
    assert_eq!(
        r.result.reason.as_deref(),
        Some("stages skipped: right_items/meatball (timeout)")
    );
    let d = decisions(&r);
    let recover: Vec<_> = d
        .iter()
        .filter(|x| x.0 == "right_items/meatball.recover")
        .collect();
    // Taken twice, then held with its retries used up (on the first pass and after the loop).
    assert_eq!(recover.iter().filter(|x| x.3.is_some()).count(), 2);
    assert!(r.events.iter().any(|e| matches!(e, Event::Decision { rule, exhausted: true, .. } if rule == "right_items/meatball.recover")));
    let checks: Vec<_> = d.iter().filter(|x| x.0 == "check.next[0]").collect();
    assert_eq!(checks.len(), 2);
    assert!(checks[0].1 && checks[0].3.as_deref() == Some("right_items/meatball"));
    // The second time the rule holds but its `max: 1` is used up: on to the container.
    assert!(checks[1].1 && checks[1].3.is_none());
    assert_eq!(order.last().map(String::as_str), Some("container"));
    assert_eq!(r.summary.wrong_decisions, Vec::<String>::new());
}

#[test]
fn recovery_turns_failed_runs_into_completed_ones() {
    let fail_on: Vec<String> = ["meatball", "chicken", "tomato", "sauce"]
        .map(String::from)
        .to_vec();
    let (mut plain, mut recovered) = (0, 0);
    for s in 0..40 {
        let cfg = SimConfig {
            fail_rate: 0.3,
            fail_on: fail_on.clone(),
            ..seed(s)
        };
        plain +=
            usize::from(run("tasks/salad.yaml", cfg.clone()).result.outcome == RunOutcome::Success);
        recovered += usize::from(
            run("tasks/salad-recovery.yaml", cfg).result.outcome == RunOutcome::Success,
        );
    }
    assert!(
        recovered > plain + 10,
        "plain {plain}/40, with recovery {recovered}/40"
    );
}

#[test]
fn select_state_beats_listed_order_when_items_are_blocked() {
    let listed_text = std::fs::read_to_string("tasks/candy-any-order.yaml")
        .unwrap()
        .replace("select: state", "select: listed");
    let dir = tempfile::tempdir().unwrap();
    let listed = dir.path().join("listed.yaml");
    std::fs::write(&listed, listed_text).unwrap();
    let (mut t_state, mut t_listed, mut blocked_state, mut blocked_listed) = (0.0, 0.0, 0, 0);
    for s in 0..40 {
        let cfg = SimConfig {
            block_rate: 0.5,
            ..seed(s)
        };
        let a = run("tasks/candy-any-order.yaml", cfg.clone());
        let b = run(listed.to_str().unwrap(), cfg);
        assert_eq!(b.summary.decisions, 6);
        assert!(decisions(&b).iter().all(|d| d.2["by"] == "listed"));
        let mut order = started(&b);
        order.sort();
        let mut sweets = SWEETS.to_vec();
        sweets.sort_unstable();
        assert_eq!(order, sweets);
        t_state += a.summary.t_ms;
        t_listed += b.summary.t_ms;
        blocked_state += a.truth.prompted_blocked.len();
        blocked_listed += b.truth.prompted_blocked.len();
    }
    assert!(
        t_state < t_listed,
        "state {t_state} ms, listed {t_listed} ms"
    );
    assert!(
        blocked_state < blocked_listed,
        "{blocked_state} vs {blocked_listed}"
    );
}

/// A task file written for one test, with a two-arm robot.
fn task(dir: &std::path::Path, subtasks: &str) -> String {
    let text = format!(
        "task: t\ndefaults: {{timeout_s: 30}}\nrobot:\n  dof: 2\n  arms:\n    left: {{joints: [0], limits: [[-1, 1]]}}\n    right: {{joints: [1], limits: [[-1, 1]]}}\n  home: [0, 0]\nsubtasks:\n{subtasks}"
    );
    let path = dir.join("t.yaml");
    std::fs::write(&path, text).unwrap();
    path.to_str().unwrap().to_owned()
}

#[test]
fn a_rule_on_the_outcome_replaces_the_policy_and_records_what_it_read() {
    let dir = tempfile::tempdir().unwrap();
    let path = task(
        dir.path(),
        "  - {id: a, prompt: A, arm: left}\n  - id: b\n    prompt: B\n    arm: right\n    next:\n      - {when: {outcome: timeout}, goto: c}\n  - {id: c, prompt: C, arm: left}\n",
    );
    let r = run(
        &path,
        SimConfig {
            stalls: vec!["b".parse::<Stall>().unwrap()],
            ..seed(3)
        },
    );
    // Without the rule, `on_timeout: abort` would end the run in `b`.
    assert_eq!(started(&r), ["a", "b", "c"]);
    assert_eq!(r.result.outcome, RunOutcome::Failed);
    assert_eq!(
        r.result.reason.as_deref(),
        Some("stages skipped: b (timeout)")
    );
    let d = decisions(&r);
    assert_eq!(d.len(), 1);
    assert_eq!(d[0].0, "b.next[0]");
    assert!(d[0].1);
    assert_eq!(d[0].2, serde_json::json!({"outcome": "timeout"}));
    assert_eq!(d[0].3.as_deref(), Some("c"));
    let t = r
        .events
        .iter()
        .find_map(|e| match e {
            Event::Transition {
                from, reason, rule, ..
            } if from == "b" => Some((reason.clone(), rule.clone())),
            _ => None,
        })
        .unwrap();
    assert_eq!(t, ("timeout".to_owned(), Some("b.next[0]".to_owned())));
}

#[test]
fn goto_abort_ends_the_run_and_goto_end_skips_the_rest() {
    let dir = tempfile::tempdir().unwrap();
    let path = task(
        dir.path(),
        "  - id: a\n    prompt: A\n    arm: left\n    next:\n      - {when: {attempt: {at_least: 1}}, goto: abort}\n  - {id: b, prompt: B, arm: right}\n",
    );
    let r = run(&path, seed(1));
    assert_eq!(r.result.outcome, RunOutcome::Aborted);
    assert_eq!(r.result.reason.as_deref(), Some("abort by a.next[0]"));
    assert_eq!(started(&r), ["a"]);
    assert!(matches!(r.events.last(), Some(Event::RunFinished { .. })));
    // `goto: end` after a group: the group's rules run once its last item ends.
    let path = task(
        dir.path(),
        "  - group: g\n    next:\n      - {when: {outcome: completion}, goto: end}\n    subtasks:\n      - {id: a, prompt: A, arm: left}\n      - {id: b, prompt: B, arm: right}\n  - {id: c, prompt: C, arm: left}\n",
    );
    let r = run(&path, seed(1));
    assert_eq!(started(&r), ["g/a", "g/b"]);
    // `c` never ran but no stage was skipped by a failure: the rule chose to end.
    assert_eq!(r.result.outcome, RunOutcome::Success);
    assert_eq!(decisions(&r)[0].0, "g.next[0]");
}

#[test]
fn group_defaults_are_inherited_inwards_and_a_subtask_overrides_them() {
    let dir = tempfile::tempdir().unwrap();
    let path = task(
        dir.path(),
        "  - group: outer\n    defaults: {threshold: 0.3}\n    subtasks:\n      - group: inner\n        defaults: {threshold: 0.25}\n        subtasks:\n          - {id: a, prompt: A, arm: left}\n          - {id: b, prompt: B, arm: left, threshold: 0.1}\n      - {id: c, prompt: C, arm: right}\n  - {id: d, prompt: D, arm: right}\n",
    );
    let loaded = seqrun::spec::load_path(path.as_ref()).unwrap();
    let g = seqrun::compile::compile(&loaded.task).unwrap();
    let t: Vec<(String, f64)> = g
        .stage_list()
        .map(|s| (s.id.clone(), s.threshold))
        .collect();
    assert_eq!(
        t,
        [
            ("outer/inner/a".to_owned(), 0.25),
            ("outer/inner/b".to_owned(), 0.1),
            ("outer/c".to_owned(), 0.3),
            ("d".to_owned(), 0.2),
        ]
    );
}

#[test]
fn same_seed_same_bytes_with_failures_and_blocked_items() {
    let a = run("tasks/salad-recovery.yaml", slippery(11));
    let b = run("tasks/salad-recovery.yaml", slippery(11));
    assert_eq!(a.jsonl, b.jsonl);
    let cfg = SimConfig {
        block_rate: 0.5,
        ..seed(11)
    };
    let a = run("tasks/candy-any-order.yaml", cfg.clone());
    let b = run("tasks/candy-any-order.yaml", cfg);
    assert_eq!(a.jsonl, b.jsonl);
}

#[test]
fn check_locates_every_error_of_a_file_with_several_flow_errors() {
    let o = std::process::Command::new(BIN)
        .args(["check", "tests/invalid/flow-many-errors-at-once.yaml"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    for at in [":14:24]", ":15:15]", ":17:15]", ":25:19]"] {
        assert!(
            err.contains(&format!("[tests/invalid/flow-many-errors-at-once.yaml{at}")),
            "{at} missing from:\n{err}"
        );
    }
}

#[test]
fn graph_draws_groups_as_clusters_with_conditions_and_recoveries() {
    let o = std::process::Command::new(BIN)
        .args(["graph", "tasks/salad-recovery.yaml", "--format", "dot"])
        .output()
        .unwrap();
    assert!(o.status.success());
    let dot = String::from_utf8(o.stdout).unwrap();
    assert!(dot.contains("subgraph \"cluster_right_items\""));
    assert!(dot.contains("subgraph \"cluster_right_items/meatball/recover\""));
    assert!(dot.contains("label=\"missing > 0.5 (≤1)\""));
    assert!(dot.contains("label=\"recover ≤2\""));
    insta::assert_snapshot!("salad_recovery_dot", dot);
    assert!(crate::cli::render_dot(&dot).contains("<svg"));
    let o = std::process::Command::new(BIN)
        .args(["graph", "tasks/candy-any-order.yaml", "--format", "mermaid"])
        .output()
        .unwrap();
    assert!(o.status.success());
    let mermaid = String::from_utf8(o.stdout).unwrap();
    assert!(mermaid.contains("subgraph c0[\"sweets (any order, by state)\"]"));
    insta::assert_snapshot!("candy_any_order_mermaid", mermaid);
}
