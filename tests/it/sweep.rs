//! `seqrun sweep` on noisy simulator traces: high thresholds stop early, low ones late.

use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_seqrun");

fn noisy_traces(dir: &std::path::Path) -> Vec<String> {
    (0..8)
        .map(|seed| {
            let path = dir.join(format!("t{seed}.jsonl"));
            let o = Command::new(BIN)
                .args([
                    "tasks/candy.yaml",
                    "-q",
                    "--sim-noise",
                    "0.15",
                    "--seed",
                    &seed.to_string(),
                ])
                .args(["--trace", path.to_str().unwrap()])
                .output()
                .unwrap();
            assert!(o.status.code().is_some());
            path.to_string_lossy().into_owned()
        })
        .collect()
}

#[test]
fn sweep_shows_early_stops_at_high_thresholds_and_lateness_at_low_ones() {
    let dir = tempfile::tempdir().unwrap();
    let traces = noisy_traces(dir.path());
    let mut args = vec![
        "sweep",
        "--json",
        "--threshold",
        "0.05..0.5:0.05",
        "--debounce",
        "1..2",
    ];
    args.extend(traces.iter().map(String::as_str));
    let o = Command::new(BIN).args(&args).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let rows = v["settings"].as_array().unwrap();
    let row = |tau: f64, k: u64| {
        rows.iter()
            .find(|r| (r["threshold"].as_f64().unwrap() - tau).abs() < 1e-9 && r["debounce"] == k)
            .unwrap()
    };
    let early = |tau, k| row(tau, k)["early"].as_u64().unwrap();
    let late = |tau: f64, k| {
        let r = row(tau, k);
        r["late"].as_u64().unwrap() as f64 * r["mean_late"].as_f64().unwrap()
            + 100.0 * r["never"].as_f64().unwrap()
    };
    assert!(
        early(0.5, 1) > early(0.2, 1),
        "no early-stop rise at τ = 0.5"
    );
    assert!(late(0.05, 1) > late(0.2, 1), "no lateness at τ = 0.05");
    assert!(early(0.5, 2) <= early(0.5, 1), "debounce made it worse");
    let recommended: Vec<_> = rows.iter().filter(|r| r["recommended"] == true).collect();
    assert_eq!(recommended.len(), 1);
    assert_eq!(recommended[0]["early"], 0);
    // The table, for people.
    let svg = dir.path().join("sweep.svg");
    let mut args = vec![
        "sweep",
        "--threshold",
        "0.1..0.5:0.1",
        "--plot",
        svg.to_str().unwrap(),
    ];
    args.extend(traces.iter().map(String::as_str));
    let table = Command::new(BIN).args(&args).output().unwrap();
    let drawn = std::fs::read_to_string(&svg).unwrap();
    assert!(
        drawn.starts_with("<svg")
            && drawn.contains("threshold τ")
            && drawn.contains("early (debounce 1)")
    );
    insta::assert_snapshot!("sweep_noisy_candy", String::from_utf8_lossy(&table.stdout));
}
