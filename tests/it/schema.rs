//! The task-file JSON Schema: generated from the Rust types, checked in, accepted by a standard
//! validator for the shipped tasks, and in agreement with the converter.

use std::collections::BTreeSet;

use seqrun::spec::{self, TaskFile, fields, yaml};

fn task_json(path: &str) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap();
    yaml::parse(&text).unwrap().unwrap().to_json()
}

/// Every task file the project ships: `tasks/*.yaml` (not the scenarios) and the examples'.
fn shipped() -> Vec<String> {
    let mut out = Vec::new();
    for dir in ["tasks", "examples/aloha_sim"] {
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            let name = path.to_string_lossy().into_owned();
            if name.ends_with(".yaml") && !name.ends_with(".scenario.yaml") {
                out.push(name);
            }
        }
    }
    out.sort();
    assert!(out.len() >= 8, "{out:?}");
    out
}

#[test]
fn checked_in_schema_is_current() {
    let on_disk = std::fs::read_to_string("schema/task.schema.json").unwrap();
    assert!(
        on_disk == spec::json_schema_text(),
        "schema/task.schema.json is stale: run `cargo run -- schema > schema/task.schema.json`"
    );
}

#[test]
fn shipped_tasks_validate_against_the_schema() {
    let schema = spec::json_schema();
    let validator = jsonschema::validator_for(&schema).unwrap();
    for path in &shipped() {
        let errors: Vec<String> = validator
            .iter_errors(&task_json(path))
            .map(|e| format!("{} at {}", e, e.instance_path))
            .collect();
        assert!(errors.is_empty(), "{path}: {errors:?}");
    }
}

#[test]
fn schema_rejects_what_the_converter_rejects() {
    let validator = jsonschema::validator_for(&spec::json_schema()).unwrap();
    for file in [
        "threshold-out-of-range",
        "repeat-zero",
        "unknown-field-subtask",
        "empty-subtasks",
        "missing-prompt",
        "unknown-policy",
        "invalid-id-with-hash",
    ] {
        let json = task_json(&format!("tests/invalid/{file}.yaml"));
        assert!(!validator.is_valid(&json), "the schema accepts {file}");
    }
}

#[test]
fn shipped_tasks_carry_the_schema_modeline() {
    for path in shipped() {
        let text = std::fs::read_to_string(&path).unwrap();
        // The schema's path relative to the file's folder.
        let up = "../".repeat(path.matches('/').count());
        let modeline = format!("# yaml-language-server: $schema={up}schema/task.schema.json\n");
        assert!(text.starts_with(&modeline), "{path}: expected {modeline:?}");
    }
}

#[test]
fn serde_and_the_converter_read_the_same_task() {
    for path in &shipped() {
        let loaded = spec::load_path(path.as_ref()).unwrap();
        let via_serde: TaskFile = serde_json::from_value(task_json(path)).unwrap();
        assert_eq!(via_serde, loaded.task, "{path}");
    }
}

fn props(schema: &serde_json::Value) -> BTreeSet<String> {
    schema["properties"]
        .as_object()
        .unwrap()
        .keys()
        .cloned()
        .collect()
}

#[test]
fn converter_field_lists_match_the_schema() {
    let s = spec::json_schema();
    let defs = &s["$defs"];
    let set = |f: &[&str]| f.iter().map(|s| s.to_string()).collect::<BTreeSet<_>>();
    assert_eq!(props(&s), set(fields::TASK));
    assert_eq!(props(&defs["Defaults"]), set(fields::DEFAULTS));
    assert_eq!(props(&defs["RobotSpec"]), set(fields::ROBOT));
    assert_eq!(props(&defs["ArmSpec"]), set(fields::ARM));
    assert_eq!(props(&defs["Subtask"]), set(fields::SUBTASK));
    assert_eq!(props(&defs["RetryPolicy"]), set(fields::RETRY));
    assert_eq!(props(&defs["Parallel"]), set(fields::PARALLEL));
    assert_eq!(props(&defs["Region"]), set(fields::REGION));
}

#[test]
fn an_evidence_gate_reads_the_same_through_serde_and_validates() {
    let dir = tempfile::tempdir().unwrap();
    let task = crate::common::candy_with(
        dir.path(),
        "  gate:\n    kind: evidence\n    early: 0.001\n    progress: [0.1, 0.9]\n    done: [0.9, 0.1]",
    );
    let loaded = spec::load_path(task.as_ref()).unwrap();
    assert!(matches!(
        loaded.task.defaults.gate,
        Some(spec::GateSpec::Evidence(ref g)) if g.horizon == 500 && g.early == 0.001
    ));
    let json = task_json(&task);
    let via_serde: TaskFile = serde_json::from_value(json.clone()).unwrap();
    assert_eq!(via_serde, loaded.task);
    let validator = jsonschema::validator_for(&spec::json_schema()).unwrap();
    assert!(validator.is_valid(&json));
    // The schema knows the gate's fields too.
    let mut bad = json;
    bad["defaults"]["gate"]["earyl"] = serde_json::json!(0.1);
    assert!(!validator.is_valid(&bad));
}

#[test]
fn the_operator_schema_is_current_and_agrees_with_the_engines_reading() {
    use seqrun::exec::operator::{Action, Request, RequestMessage, json_schema_text};
    let on_disk = std::fs::read_to_string("schema/operator.schema.json").unwrap();
    assert!(
        on_disk == json_schema_text(),
        "schema/operator.schema.json is stale: run `cargo run -- schema --operator > schema/operator.schema.json`"
    );
    let schema: serde_json::Value = serde_json::from_str(&on_disk).unwrap();
    let validator = jsonschema::validator_for(&schema).unwrap();
    // What `seqrun ctl` and the console send, what the engine answers, and what it refuses.
    let good = [
        r#"{"action": "pause"}"#,
        r#"{"action": "goto", "target": "kinder#2", "branch": "left", "stage": "gummies", "who": "ana"}"#,
        r#"{"ok": true, "action": "pause", "state": "paused", "stage": "gummies"}"#,
        r#"{"ok": false, "action": "resume", "state": "running", "stage": "gummies", "error": "`gummies` is not paused"}"#,
    ];
    let bad_requests = [
        r#"{"action": "pase"}"#,
        r#"{"action": 7}"#,
        r#"{"action": "pause", "bogus": 1}"#,
        r#"{"target": "kinder#2"}"#,
        r#"{"action": "pause", "branch": 3}"#,
    ];
    for m in good {
        let v: serde_json::Value = serde_json::from_str(m).unwrap();
        assert!(validator.is_valid(&v), "{m}");
    }
    for m in good.iter().take(2) {
        let serde_ok = serde_json::from_str::<RequestMessage>(m).is_ok();
        let (req, _) = Request::from_json(m.as_bytes(), "test");
        assert!(
            serde_ok && !matches!(req.action, Action::Invalid { .. }),
            "{m}"
        );
    }
    for m in bad_requests {
        let v: serde_json::Value = serde_json::from_str(m).unwrap();
        assert!(!validator.is_valid(&v), "the schema took {m}");
        assert!(
            serde_json::from_str::<RequestMessage>(m).is_err(),
            "serde took {m}"
        );
        let (req, _) = Request::from_json(m.as_bytes(), "test");
        assert!(
            matches!(&req.action, Action::Invalid { error, .. } if error.starts_with('`')),
            "{m}: {:?}",
            req.action
        );
    }
}

/// The scenarios shipped beside the tasks.
fn shipped_scenarios() -> Vec<std::path::PathBuf> {
    seqrun::scenario::discover("tasks".as_ref()).unwrap()
}

#[test]
fn the_scenario_schema_is_current_and_agrees_with_the_reader() {
    use seqrun::scenario::{self, ScenarioFile};
    let on_disk = std::fs::read_to_string("schema/scenario.schema.json").unwrap();
    assert!(
        on_disk == scenario::json_schema_text(),
        "schema/scenario.schema.json is stale: run `cargo run -- schema --scenario > schema/scenario.schema.json`"
    );
    let schema: serde_json::Value = serde_json::from_str(&on_disk).unwrap();
    let validator = jsonschema::validator_for(&schema).unwrap();
    let files = shipped_scenarios();
    assert!(files.len() >= 6, "{files:?}");
    for path in &files {
        let text = std::fs::read_to_string(path).unwrap();
        assert!(
            text.starts_with("# yaml-language-server: $schema=../schema/scenario.schema.json\n"),
            "{}",
            path.display()
        );
        let json = yaml::parse(&text).unwrap().unwrap().to_json();
        let errors: Vec<String> = validator
            .iter_errors(&json)
            .map(|e| format!("{} at {}", e, e.instance_path))
            .collect();
        assert!(errors.is_empty(), "{}: {errors:?}", path.display());
        let via_serde: ScenarioFile = serde_json::from_value(json).unwrap();
        assert_eq!(
            via_serde,
            scenario::load(path).unwrap().file,
            "{}",
            path.display()
        );
    }
    for bad in ["unknown-field", "bad-values", "missing-task"] {
        let text = std::fs::read_to_string(format!("tests/invalid-scenarios/{bad}.yaml")).unwrap();
        let json = yaml::parse(&text).unwrap().unwrap().to_json();
        assert!(!validator.is_valid(&json), "the schema accepts {bad}");
    }
    let defs = &schema["$defs"];
    let set = |f: &[&str]| f.iter().map(|s| s.to_string()).collect::<BTreeSet<_>>();
    let [(_, top), (_, sim), (_, expect)] = scenario::fields();
    assert_eq!(props(&schema), set(top));
    assert_eq!(props(&defs["SimSettings"]), set(sim));
    assert_eq!(props(&defs["Expect"]), set(expect));
}

#[test]
fn serde_refuses_a_field_a_subtask_does_not_have() {
    // A subtask's settings are flattened into it: an unknown field must still be refused.
    let ok = serde_json::json!({"id": "a", "prompt": "Pick", "arm": "left", "threshold": 0.3});
    let read: spec::Subtask = serde_json::from_value(ok).unwrap();
    assert_eq!(read.settings.threshold, Some(0.3));
    let bad = serde_json::json!({"id": "a", "prompt": "Pick", "arm": "left", "treshold": 0.3});
    let err = serde_json::from_value::<spec::Subtask>(bad).unwrap_err();
    assert!(err.to_string().contains("treshold"), "{err}");
}

/// A small valid task with `defaults`, the first subtask's extra fields, and the robot given.
fn bounded_task(defaults: &str, subtask: &str, robot: &str) -> String {
    let robot = if robot.is_empty() {
        "  dof: 2\n  arms:\n    left: {joints: [0, 1], gripper: 1, limits: [[-3, 3], [0, 1]]}\n  home: [0, 0.5]\n"
    } else {
        robot
    };
    format!(
        "version: 1\ntask: t\nrobot:\n{robot}{defaults}subtasks:\n  - id: a\n    prompt: A\n    arm: left\n{subtask}  - {{id: b, prompt: B, arm: left}}\n"
    )
}

/// Where each bounded field of the schema goes in a task file, as text with the value `V`.
fn place(def: &str, prop: &str, v: &str) -> String {
    let sub = |s: String| bounded_task("", &s, "");
    let defaults = |s: String| bounded_task(&format!("defaults:\n{s}"), "", "");
    match (def, prop) {
        ("<root>", "version") => {
            bounded_task("", "", "").replace("version: 1", &format!("version: {v}"))
        }
        ("RobotSpec", "dof") => {
            let n: i64 = v.parse().unwrap();
            let home = vec!["0"; n.max(1) as usize].join(", ");
            bounded_task(
                "",
                "",
                &format!(
                    "  dof: {v}\n  arms:\n    left: {{joints: [0], limits: [[-3, 3]]}}\n  home: [{home}]\n"
                ),
            )
        }
        // One position, so that any count of state values the schema allows is at least it.
        ("RobotSpec", "state_dim") => bounded_task(
            "",
            "",
            &format!(
                "  dof: 1\n  state_dim: {v}\n  arms:\n    left: {{joints: [0], limits: [[-3, 3]]}}\n  home: [0]\n"
            ),
        ),
        ("RobotSpec", "max_step") => bounded_task(
            "",
            "",
            &format!(
                "  dof: 2\n  max_step: {v}\n  arms:\n    left: {{joints: [0, 1], gripper: 1, limits: [[-3, 3], [0, 1]]}}\n  home: [0, 0.5]\n"
            ),
        ),
        ("ArmSpec", "max_step") => bounded_task(
            "",
            "",
            &format!(
                "  dof: 2\n  arms:\n    left: {{joints: [0, 1], gripper: 1, max_step: {v}, limits: [[-3, 3], [0, 1]]}}\n  home: [0, 0.5]\n"
            ),
        ),
        ("ArmSpec", "gripper") => bounded_task(
            "",
            "",
            &format!(
                "  dof: 2\n  arms:\n    left: {{joints: [0, 1], gripper: {v}, limits: [[-3, 3], [0, 1]]}}\n  home: [0, 0.5]\n"
            ),
        ),
        ("Compare", k) => sub(format!(
            "    next:\n      - {{when: {{attempt: {{{k}: {v}}}}}, goto: end}}\n"
        )),
        ("Rule", "max") => sub(format!(
            "    next:\n      - {{when: {{outcome: timeout}}, goto: a, max: {v}}}\n"
        )),
        ("Rule", "confirm_timeout_s") => sub(format!(
            "    next:\n      - {{goto: b, confirm: operator, confirm_timeout_s: {v}}}\n"
        )),
        ("Completion", "budget_s") => sub(format!("    completion: {{budget_s: {v}}}\n")),
        ("RetryPolicy", "retry") => sub(format!("    on_timeout: {{retry: {v}}}\n")),
        ("Recover", "retries") => sub(format!(
            "    recover: {{on: [failure], retries: {v}, with: [{{id: r, prompt: R, arm: left}}]}}\n"
        )),
        ("Faults", k) => defaults(format!("  faults: {{{k}: {v}}}\n")),
        ("Defaults", "confirm_timeout_s") => {
            defaults(format!("  confirm: operator\n  confirm_timeout_s: {v}\n"))
        }
        ("Defaults", k) => defaults(format!("  {k}: {v}\n")),
        ("Settings", k) => {
            let confirm = if k == "confirm_timeout_s" {
                "confirm: operator, "
            } else {
                ""
            };
            format!(
                "version: 1\ntask: t\nrobot:\n  dof: 2\n  arms:\n    left: {{joints: [0, 1], gripper: 1, limits: [[-3, 3], [0, 1]]}}\n  home: [0, 0.5]\nsubtasks:\n  - group: g\n    defaults: {{{confirm}{k}: {v}}}\n    subtasks:\n      - {{id: a, prompt: A, arm: left}}\n"
            )
        }
        ("Group", "repeat") => format!(
            "version: 1\ntask: t\nrobot:\n  dof: 2\n  arms:\n    left: {{joints: [0, 1], gripper: 1, limits: [[-3, 3], [0, 1]]}}\n  home: [0, 0.5]\nsubtasks:\n  - group: g\n    repeat: {v}\n    subtasks:\n      - {{id: a, prompt: A, arm: left}}\n"
        ),
        ("Subtask", "confirm_timeout_s") => sub(format!(
            "    confirm: operator\n    confirm_timeout_s: {v}\n"
        )),
        ("Subtask", k) => sub(format!("    {k}: {v}\n")),
        _ => panic!("no place for the schema's bounded `{def}.{prop}`: add one here"),
    }
}

#[test]
fn every_bound_the_schema_states_is_the_checkers() {
    // For each number the schema bounds: at the bound both the schema and `check` accept the
    // task, just past it both refuse it. (List lengths are the `empty-list` fixtures'.)
    let schema = spec::json_schema();
    let validator = jsonschema::validator_for(&schema).unwrap();
    let mut bounded = Vec::new();
    let mut collect = |def: &str, node: &serde_json::Value| {
        for (prop, v) in node["properties"].as_object().into_iter().flatten() {
            for (kind, low) in [("minimum", true), ("maximum", false)] {
                if let Some(b) = v[kind].as_f64() {
                    let integer = v["type"] == "integer" || v["type"][0] == "integer";
                    bounded.push((def.to_owned(), prop.clone(), b, low, integer));
                }
            }
        }
    };
    collect("<root>", &schema);
    for (def, node) in schema["$defs"].as_object().unwrap() {
        collect(def, node);
    }
    assert!(bounded.len() >= 40, "{}", bounded.len());
    let mut disagree = Vec::new();
    for (def, prop, b, low, integer) in &bounded {
        let show = |x: f64| {
            if *integer {
                format!("{}", x as i64)
            } else {
                format!("{x:?}")
            }
        };
        let past = match (integer, low) {
            (true, true) => b - 1.0,
            (true, false) => b + 1.0,
            (false, true) => b - (b.abs() * 0.1).max(1e-4),
            (false, false) => b + (b.abs() * 0.1).max(1e-4),
        };
        for (value, valid) in [(show(*b), true), (show(past), false)] {
            let text = place(def, prop, &value);
            let json = yaml::parse(&text).unwrap().unwrap().to_json();
            let by_schema = validator.is_valid(&json);
            let checked = spec::load_bytes("t.yaml", text.as_bytes());
            let by_check = checked.is_ok();
            if by_schema != valid || by_check != valid {
                let why = checked.err().map(|e| e.short()).unwrap_or_default();
                disagree.push(format!(
                    "{def}.{prop} = {value}: schema {by_schema}, check {by_check} (want {valid}) {why}"
                ));
            }
        }
    }
    assert!(disagree.is_empty(), "{disagree:#?}");
}
