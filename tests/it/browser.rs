//! The console and the report in a real browser: Debian's headless Chromium, driven by
//! Playwright (`tests/browser/check.py`; both installed by `tests/run`). The console of a
//! simulator job at twice real time: the stage runs (its item stalled, so that it waits for the
//! operator whatever the machine's speed), pause stops the robot (in the trace), resume, done
//! hands the stage over, the run completes; then the report of that run.
//! Screenshots go to `target/screenshots/`.

use std::process::Command;

use crate::common::*;

pub(crate) fn check(args: &[&str]) {
    assert!(
        std::path::Path::new("/usr/bin/chromium").exists()
            || std::env::var_os("CHROMIUM").is_some(),
        "Chromium is missing: `bash tests/run` installs it (apt-get install chromium)"
    );
    let out = Command::new(python())
        .arg("tests/browser/check.py")
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "check.py {args:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn the_console_in_a_browser_pauses_resumes_and_hands_over_then_the_report_shows_it() {
    let shots = std::path::Path::new("target/screenshots");
    std::fs::create_dir_all(shots).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let trace = dir.path().join("t.jsonl");
    let port = free_port();
    let addr = format!("127.0.0.1:{port}");
    // Gummies is stalled, so that it is still running whenever the browser gets there (on a
    // loaded machine that can take seconds); the operator's `done` hands it over.
    let mut engine = paced_candy(
        &trace,
        "2x",
        &["--console", &addr, "--sim-stall", "gummies"],
    );
    wait_lines(&trace, 2);
    check(&[
        "console",
        &format!("http://{addr}/"),
        trace.to_str().unwrap(),
        shots.to_str().unwrap(),
    ]);
    let status = wait_exit(&mut engine.child, 90);
    assert_eq!(status.code(), Some(0));
    let ev = events(&trace);
    assert!(ev.iter().any(|e| e["event"] == "transition"
        && e["from"] == "gummies"
        && e["reason"] == "operator"));
    let html = shots.join("run.html");
    let out = Command::new(BIN)
        .args([
            "report",
            trace.to_str().unwrap(),
            "-o",
            html.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(out.status.success());
    check(&["report", html.to_str().unwrap(), shots.to_str().unwrap()]);
}
