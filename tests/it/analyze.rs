//! `seqrun analyze`: the statistics match scipy on fixtures made by
//! `examples/make_analyze_fixtures.py`, and the output on simulator traces is snapshot-tested.

use seqrun::stats::{entropy, ks_pvalue, ks_statistic};
use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_seqrun");

fn floats(v: &serde_json::Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

#[test]
fn entropy_and_ks_match_scipy_to_1e_9() {
    let text = std::fs::read_to_string("tests/analyze/fixtures.json").unwrap();
    let fixtures: serde_json::Value = serde_json::from_str(&text).unwrap();
    let cases = fixtures["cases"].as_array().unwrap();
    assert!(cases.len() >= 5);
    for (k, c) in cases.iter().enumerate() {
        let (exec, comp) = (floats(&c["execution"]), floats(&c["completion"]));
        let d = ks_statistic(&exec, &comp);
        assert!(
            (d - c["ks"].as_f64().unwrap()).abs() < 1e-9,
            "case {k}: D = {d}"
        );
        let p = ks_pvalue(exec.len(), comp.len(), d);
        let expected = c["pvalue"].as_f64().unwrap();
        assert!(
            (p - expected).abs() < 1e-9,
            "case {k}: p = {p}, scipy {expected}"
        );
        let all: Vec<f64> = exec.iter().chain(&comp).copied().collect();
        for (key, want) in c["entropy"].as_object().unwrap() {
            let (bins, base) = key.split_once(':').unwrap();
            let h = entropy(&all, bins.parse().unwrap(), base.parse().unwrap());
            assert!(
                (h - want.as_f64().unwrap()).abs() < 1e-9,
                "case {k} {key}: {h} vs {want}"
            );
        }
    }
}

fn trace(dir: &std::path::Path, seed: u64, noise: &str) -> String {
    let path = dir.join(format!("candy-{seed}.jsonl"));
    let o = Command::new(BIN)
        .args([
            "tasks/candy.yaml",
            "-q",
            "--seed",
            &seed.to_string(),
            "--sim-noise",
            noise,
        ])
        .args(["--trace", path.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success());
    path.to_string_lossy().into_owned()
}

#[test]
fn analyze_candy_traces() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (trace(dir.path(), 1, "0.03"), trace(dir.path(), 2, "0.1"));
    let table = Command::new(BIN)
        .args(["analyze", &a, &b])
        .output()
        .unwrap();
    assert!(table.status.success());
    let json = Command::new(BIN)
        .args(["analyze", "--json", &a, &b])
        .output()
        .unwrap();
    assert!(json.status.success());
    let v: serde_json::Value = serde_json::from_slice(&json.stdout).unwrap();
    // Ground truth separates the phases perfectly on these runs.
    assert_eq!(v["overall"]["phases_from"], "truth");
    assert_eq!(v["overall"]["ks"], 1.0);
    insta::assert_snapshot!(
        "analyze_candy_table",
        String::from_utf8_lossy(&table.stdout)
    );
    insta::assert_json_snapshot!("analyze_candy_json", v);
    let bad = Command::new(BIN)
        .args(["analyze", "tasks/candy.yaml"])
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(2));
}
