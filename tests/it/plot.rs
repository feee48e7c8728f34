//! `seqrun plot` writes an SVG that a standard renderer draws.

use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_seqrun");

#[test]
fn plot_writes_an_svg_that_renders() {
    let dir = tempfile::tempdir().unwrap();
    let trace = dir.path().join("t.jsonl");
    let svg = dir.path().join("p.svg");
    let run = Command::new(BIN)
        .args([
            "tasks/salad.yaml",
            "-q",
            "--seed",
            "3",
            "--trace",
            trace.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(run.status.success());
    let o = Command::new(BIN)
        .args(["plot", trace.to_str().unwrap(), "-o", svg.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(text.starts_with("<svg") && text.trim_end().ends_with("</svg>"));
    for label in [
        "time (s)",
        "threshold τ",
        "transition",
        "spinach",
        "container",
    ] {
        assert!(text.contains(label), "no `{label}` in the plot");
    }
    let png = dir.path().join("p.png");
    let render = Command::new("rsvg-convert")
        .args([svg.to_str().unwrap(), "-o", png.to_str().unwrap()])
        .status()
        .unwrap_or_else(|e| {
            panic!("rsvg-convert is needed for this test ({e}); `bash tests/run` installs it")
        });
    assert!(render.success());
    assert!(std::fs::metadata(&png).unwrap().len() > 10_000);
    // A trace without inferences has nothing to plot.
    std::fs::write(&trace, "").unwrap();
    let empty = Command::new(BIN)
        .args(["plot", trace.to_str().unwrap(), "-o", svg.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(empty.status.code(), Some(2));
}
