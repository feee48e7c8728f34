//! Task files at the size limit check and compile, with no recursion that grows with the file:
//! the test threads have 2 MB stacks, so a recursion per stage (as the cycle search once had)
//! overflows here long before 100,000 stages. How long they take is for the benchmark
//! (`benches/engine.rs`, `compile/100000 stages`), not for this test.

use seqrun::compile::compile;
use seqrun::spec::load_bytes;

/// `tasks/candy.yaml`'s robot and `n` subtasks; with `rule`, each with a `next` rule back to
/// the stage before it (bounded by `max`).
fn generated(n: usize, rule: bool) -> String {
    let candy = std::fs::read_to_string("tasks/candy.yaml").unwrap();
    let mut text = candy[..candy.find("subtasks:").unwrap()].to_owned();
    text.push_str("subtasks:\n");
    for i in 0..n {
        text.push_str(&format!(
            "  - id: s{i}\n    prompt: Pick up item {}\n    arm: left\n",
            i % 7
        ));
        if rule {
            text.push_str(&format!(
                "    outputs: [again]\n    next:\n      - when: {{output: again, above: 0.5}}\n        goto: s{}\n        max: 1\n",
                i.saturating_sub(1)
            ));
        }
    }
    text
}

#[test]
fn a_task_at_the_stage_limit_checks_and_compiles() {
    let n = seqrun::spec::convert::MAX_STAGES as usize;
    let loaded = load_bytes("large.yaml", generated(n, false).as_bytes()).unwrap();
    let graph = compile(&loaded.task).unwrap();
    assert_eq!(graph.stages.len(), n);
    // One more stage is a located error, not a crash.
    let err = load_bytes("large.yaml", generated(n + 1, false).as_bytes()).unwrap_err();
    assert!(err.to_string().contains("100001 stages"), "{err}");
}

#[test]
fn a_rule_on_every_stage_of_a_task_at_the_stage_limit_checks_and_compiles() {
    // 23 YAML nodes a stage: 2,300,000 written nodes, under the 2,500,000-node limit.
    let n = seqrun::spec::convert::MAX_STAGES as usize;
    let loaded = load_bytes("rules.yaml", generated(n, true).as_bytes()).unwrap();
    let graph = compile(&loaded.task).unwrap();
    assert_eq!(graph.stages.len(), n);
}
