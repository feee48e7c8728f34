//! The compiler's unit tests: graphs of small task files.

use std::sync::Arc;
use std::time::Duration;

use super::*;
use crate::spec::load_bytes;

const HEAD: &str = "task: t\nrobot:\n  dof: 2\n  arms:\n    left: {joints: [0], limits: [[-1, 1]]}\n    right: {joints: [1], limits: [[-1, 1]]}\n  home: [0, 0]\n";

fn graph(body: &str) -> TaskGraph {
    let text = format!("{HEAD}{body}");
    let t = load_bytes("t.yaml", text.as_bytes()).unwrap_or_else(|e| panic!("{}", e.short()));
    compile(&t.task).unwrap()
}

fn ids(g: &TaskGraph) -> Vec<String> {
    g.stage_list().map(|s| s.id.clone()).collect()
}

#[test]
fn repeats_expand_and_bare_ids_stay_bare() {
    let g = graph(
        "subtasks:\n  - {id: a, prompt: A, arm: left}\n  - {id: b, prompt: B, arm: right, repeat: 3}\n",
    );
    assert_eq!(ids(&g), ["a", "b#1", "b#2", "b#3"]);
    assert_eq!(g.graph.node_count(), 6);
    assert_eq!(g.stage(g.entry()).unwrap().id, "a");
}

#[test]
fn overrides_beat_defaults_and_both_means_all_arms() {
    let g = graph(
        "defaults: {threshold: 0.3, actions_per_chunk: 10}\nsubtasks:\n  - {id: a, prompt: A, arm: both, threshold: 0.1}\n  - {id: b, prompt: B, arm: right}\n",
    );
    let s: Vec<&Stage> = g.stage_list().collect();
    assert_eq!((s[0].threshold, s[0].actions_per_chunk), (0.1, 10));
    assert_eq!(s[1].threshold, 0.3);
    assert_eq!(s[0].dims, [0, 1]);
    assert_eq!(s[1].dims, [1]);
}

fn follow(g: &TaskGraph, from: &str, outcome: Outcome, attempt: u32) -> Option<String> {
    let n = g.node_by_id(from).unwrap();
    let stage = g.stage(n).unwrap();
    let ctx = GuardContext {
        stage,
        outcome,
        attempt,
        inferences: 3,
        last_p: Some(0.5),
        elapsed: Duration::from_secs(1),
        outputs: &Default::default(),
        left: &never_left,
    };
    g.next(n, &ctx, &|_| 0).map(|(_, to, _)| g.name(to))
}

#[test]
fn policies_become_guarded_edges() {
    let g = graph(
        "defaults: {on_timeout: {retry: 2, then: skip}, on_failure: skip}\nsubtasks:\n  - {id: a, prompt: A, arm: left}\n  - {id: b, prompt: B, arm: left, on_timeout: abort}\n",
    );
    assert_eq!(follow(&g, "a", Outcome::Completed, 1).as_deref(), Some("b"));
    assert_eq!(follow(&g, "a", Outcome::TimedOut, 1).as_deref(), Some("a"));
    assert_eq!(follow(&g, "a", Outcome::TimedOut, 2).as_deref(), Some("a"));
    assert_eq!(follow(&g, "a", Outcome::TimedOut, 3).as_deref(), Some("b"));
    assert_eq!(follow(&g, "a", Outcome::Failed, 1).as_deref(), Some("b"));
    assert_eq!(follow(&g, "b", Outcome::TimedOut, 1), None);
    assert_eq!(
        follow(&g, "b", Outcome::Completed, 1).as_deref(),
        Some("end")
    );
}

#[test]
fn unbounded_cycles_and_dead_ends_are_rejected() {
    let mut g =
        graph("subtasks:\n  - {id: a, prompt: A, arm: left}\n  - {id: b, prompt: B, arm: left}\n");
    let back = g.add_edge("b", "a", Arc::new(OnOutcome(Outcome::TimedOut)), 5);
    assert!(
        matches!(back, Err(CompileError::UnboundedCycle(..))),
        "{back:?}"
    );
    // The rejected edge was rolled back.
    assert!(g.validate().is_ok());
    let bounded = g.add_edge(
        "b",
        "a",
        Arc::new(Retry {
            on: Outcome::TimedOut,
            max: 1,
        }),
        5,
    );
    assert_eq!(bounded, Ok(()));
    // A bounded edge stops firing once its bound is used up.
    let b = g.node_by_id("b").unwrap();
    let ctx = GuardContext {
        stage: g.stage(b).unwrap(),
        outcome: Outcome::TimedOut,
        attempt: 1,
        inferences: 1,
        last_p: None,
        elapsed: Duration::ZERO,
        outputs: &Default::default(),
        left: &never_left,
    };
    assert!(g.next(b, &ctx, &|_| 0).is_some());
    assert!(g.next(b, &ctx, &|_| 1).is_none());
    assert_eq!(
        g.add_edge("a", "zzz", Arc::new(guard::Always), 0),
        Err(CompileError::UnknownStage("zzz".into()))
    );
}

#[test]
fn unreachable_stages_are_rejected() {
    let mut g = graph("subtasks:\n  - {id: a, prompt: A, arm: left}\n");
    let orphan = g.graph.add_node(Node::Stage(Box::new(Stage {
        id: "orphan".into(),
        ..g.stage(g.entry()).unwrap().clone()
    })));
    g.stages.push(orphan);
    assert_eq!(
        g.validate(),
        Err(CompileError::Unreachable("orphan".into()))
    );
}

#[test]
fn a_compile_error_is_located_at_what_the_task_file_must_change() {
    let head = "version: 1\ntask: t\nrobot:\n  dof: 2\n  arms:\n    left: {joints: [0, 1], gripper: 1, limits: [[-1, 1], [0, 1]]}\n  home: [0, 0.5]\n";
    let text = format!(
        "{head}subtasks:\n  - {{id: a, prompt: A, arm: left}}\n  - id: b\n    prompt: B\n    arm: left\n    next:\n      - goto: a\n"
    );
    let e = load_bytes("t.yaml", text.as_bytes()).expect_err("an unbounded jump back");
    assert!(e.short().contains("has no `max`"), "{}", e.short());
    // The same file with the bound: valid; its errors, had the compiler found them, are
    // located at the stage, or at the rule without a bound.
    let text = text.replace("goto: a\n", "goto: a\n        max: 2\n");
    let t = load_bytes("t.yaml", text.as_bytes()).unwrap().task;
    let at = |e: CompileError| {
        let d = e.diagnostic(&t);
        let (line, _) = crate::spec::diag::line_col(&text, d.span.start);
        (line, d.code)
    };
    assert_eq!(at(CompileError::Unreachable("b".into())), (10, "graph"));
    assert_eq!(at(CompileError::NoWayOut("a".into())), (9, "graph"));
    // The rule has a bound: the cycle is located at its first stage.
    assert_eq!(
        at(CompileError::UnboundedCycle(
            vec!["a".into(), "b".into()],
            "always".into()
        )),
        (9, "graph")
    );
    // Without it (as a file changed after its checks would be), at the rule's target.
    let mut t = t;
    if let crate::spec::Item::Subtask(b) = &mut t.subtasks[1] {
        b.next[0].max = None;
    }
    let d =
        CompileError::UnboundedCycle(vec!["a".into(), "b".into()], "always".into()).diagnostic(&t);
    assert_eq!(crate::spec::diag::line_col(&text, d.span.start), (14, 15));
    assert_eq!(d.label, "loops without a bound");
}
