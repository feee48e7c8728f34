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
