//! The completion head in the engine, end to end with no robot: record simulated episodes with
//! features → fit a head → run candy with the head gating every transition.

use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_seqrun");

fn seqrun(args: &[&str]) -> std::process::Output {
    let o = Command::new(BIN).args(args).output().unwrap();
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

#[test]
fn record_fit_and_run_with_the_fitted_head() {
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name).to_string_lossy().into_owned();
    seqrun(&[
        "sim",
        "record",
        "tasks/candy.yaml",
        "--episodes",
        "12",
        "--seed",
        "100",
        "-o",
        &path("data.safetensors"),
    ]);
    let fit = seqrun(&[
        "head",
        "fit",
        &path("data.safetensors"),
        "-o",
        &path("head.safetensors"),
    ]);
    let report = String::from_utf8_lossy(&fit.stdout).into_owned();
    let held = report
        .lines()
        .find(|l| l.starts_with("held-out"))
        .expect("a held-out line");
    assert!(held.contains("accuracy 1.0000"), "{report}");

    // Candy, with the head named in its defaults (relative to the task file).
    let task = std::fs::read_to_string("tasks/candy.yaml")
        .unwrap()
        .replace("defaults:\n", "defaults:\n  head: head.safetensors\n");
    std::fs::write(path("candy.yaml"), task).unwrap();
    // `check` loads the head too (and fails on a missing one: see below).
    seqrun(&["check", &path("candy.yaml")]);
    for seed in 0..10 {
        let trace = path(&format!("t{seed}.jsonl"));
        let out = seqrun(&[
            "run",
            &path("candy.yaml"),
            "--sim-features",
            "--seed",
            &seed.to_string(),
            "-q",
            "--trace",
            &trace,
        ]);
        let out = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.contains("outcome: success — 6/6 stages completed"),
            "{out}"
        );
        assert!(
            out.contains("sequence errors (left by completion before done): none"),
            "{out}"
        );
        let text = std::fs::read_to_string(&trace).unwrap();
        let inferences: Vec<serde_json::Value> = text
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
            .filter(|e| e["event"] == "inference")
            .collect();
        assert!(!inferences.is_empty());
        for e in &inferences {
            // The head gated; the reply's own p is kept beside it.
            assert_eq!(e["p_source"], "head", "{e}");
            assert!(e["p_reply"].is_number(), "{e}");
        }
    }
}

#[test]
fn a_missing_or_broken_head_is_invalid_input() {
    let dir = tempfile::tempdir().unwrap();
    let task = std::fs::read_to_string("tasks/candy.yaml")
        .unwrap()
        .replace("defaults:\n", "defaults:\n  head: nowhere.safetensors\n");
    let path = dir.path().join("candy.yaml");
    std::fs::write(&path, task).unwrap();
    let o = Command::new(BIN)
        .args([
            path.to_str().unwrap(),
            "-q",
            "--trace",
            dir.path().join("t.jsonl").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    // Located at the `head:` value (line 10 once inserted after `defaults:`).
    assert!(err.contains("seqrun::head-unreadable"), "{err}");
    assert!(err.contains("candy.yaml:10:9"), "{err}");
    assert!(err.contains("nowhere.safetensors` does not exist"), "{err}");
}

#[test]
fn a_multi_output_head_gives_the_outputs_that_rules_read() {
    use seqrun::signal::head::Head;
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name).to_string_lossy().into_owned();
    seqrun(&[
        "sim",
        "record",
        "tasks/salad.yaml",
        "--episodes",
        "12",
        "--seed",
        "7",
        "-o",
        &path("data.safetensors"),
    ]);
    seqrun(&[
        "head",
        "fit",
        &path("data.safetensors"),
        "-o",
        &path("p.safetensors"),
    ]);
    // The fitted `p`, and beside it an output `missing` that always says yes.
    let p = Head::load(path("p.safetensors").as_ref()).unwrap();
    let mut weight = p.weight().unwrap();
    weight.extend(std::iter::repeat_n(0.0, p.dim()));
    let multi = Head::multi(
        &weight,
        &[p.bias(), 5.0],
        vec!["p".into(), "missing".into()],
    )
    .unwrap();
    multi.save(path("multi.safetensors").as_ref()).unwrap();
    let task = std::fs::read_to_string("tasks/salad-recovery.yaml")
        .unwrap()
        .replace(
            "    outputs: [missing]",
            "    outputs: [missing]\n    head: multi.safetensors",
        );
    std::fs::write(path("salad.yaml"), task).unwrap();
    let trace = path("t.jsonl");
    seqrun(&[
        "run",
        &path("salad.yaml"),
        "--sim-features",
        "--seed",
        "1",
        "--trace",
        &trace,
    ]);
    let events: Vec<serde_json::Value> = std::fs::read_to_string(&trace)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let check: Vec<&serde_json::Value> = events
        .iter()
        .filter(|e| e["event"] == "inference" && e["stage"] == "check")
        .collect();
    assert!(!check.is_empty());
    for e in &check {
        assert_eq!(e["p_source"], "head");
        // The head's `missing` (sigmoid(5)) takes the place of the simulated VLA's.
        let m = e["outputs"]["missing"].as_f64().unwrap();
        assert!((m - 1.0 / (1.0 + (-5.0f64).exp())).abs() < 1e-6, "{e}");
    }
    let decisions: Vec<&serde_json::Value> = events
        .iter()
        .filter(|e| e["event"] == "decision" && e["rule"] == "check.next[0]")
        .collect();
    // Held both times: taken once (back over the right-arm items), then its `max` was used up.
    assert_eq!(decisions.len(), 2);
    assert!(decisions.iter().all(|d| d["held"] == true));
    assert_eq!(decisions[0]["to"], "right_items/meatball");
    assert_eq!(decisions[1]["exhausted"], true);
    let last = events.last().unwrap();
    assert_eq!(last["outcome"], "success", "{last}");
}

#[test]
fn head_fit_reads_several_label_columns_and_writes_a_multi_output_head() {
    use seqrun::signal::head::Head;
    use seqrun::signal::head::fit::Data;
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name).to_string_lossy().into_owned();
    let mut data = Data {
        features: Vec::new(),
        dim: 2,
        labels: Vec::new(),
        episodes: Vec::new(),
        outputs: vec![("bowl_full".into(), Vec::new())],
    };
    for e in 0..10u32 {
        for k in 0..16u32 {
            let going = k < 10;
            let full = k % 2 == 0;
            data.features.extend_from_slice(&[
                if going { 1.0 } else { -1.0 },
                if full { 1.0 } else { -1.0 },
            ]);
            data.labels.push(f32::from(u8::from(going)));
            data.outputs[0].1.push(f32::from(u8::from(full)));
            data.episodes.push(e);
        }
    }
    data.save(path("data.safetensors").as_ref()).unwrap();
    let fit = seqrun(&[
        "head",
        "fit",
        &path("data.safetensors"),
        "-o",
        &path("head.safetensors"),
    ]);
    let report = String::from_utf8_lossy(&fit.stdout).into_owned();
    assert!(
        report.contains("output `bowl_full`: accuracy 1.0000 train, 1.0000 held-out"),
        "{report}"
    );
    let head = Head::load(path("head.safetensors").as_ref()).unwrap();
    assert_eq!(head.names(), ["p", "bowl_full"]);
}
