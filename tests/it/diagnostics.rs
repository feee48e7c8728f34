//! The invalid-task-file corpus: every file under `tests/invalid/` must be rejected with located
//! diagnostics, never a panic; the rendered diagnostics are snapshot-tested.

use seqrun::cli::render_diagnostics;
use seqrun::spec::load_bytes;

#[test]
fn corpus_is_large_enough() {
    let n = std::fs::read_dir("tests/invalid").unwrap().count();
    assert!(n >= 25, "the invalid corpus has only {n} files");
}

#[test]
fn every_invalid_file_gets_located_diagnostics() {
    insta::glob!("..", "invalid/*.yaml", |path| {
        let bytes = std::fs::read(path).unwrap();
        let name = format!(
            "tests/invalid/{}",
            path.file_name().unwrap().to_string_lossy()
        );
        let errs = match load_bytes(&name, &bytes) {
            Ok(_) => panic!("{name} was accepted"),
            Err(e) => e,
        };
        assert!(!errs.diagnostics.is_empty(), "{name}: no diagnostic");
        for d in &errs.diagnostics {
            assert!(
                d.span.start <= d.span.end && d.span.end <= errs.text.len(),
                "{name}: {d:?}"
            );
        }
        let short = errs.short();
        // Every line is `path:line:column: error: message`.
        for line in short.lines() {
            let rest = line.strip_prefix(&format!("{name}:")).unwrap();
            let mut parts = rest.splitn(3, ':');
            let l: usize = parts.next().unwrap().parse().unwrap();
            let c: usize = parts.next().unwrap().parse().unwrap();
            assert!(l >= 1 && c >= 1, "{line}");
        }
        insta::assert_snapshot!(format!("{short}\n{}", render_diagnostics(&errs, false)));
    });
}

#[test]
fn all_errors_of_a_file_are_reported_not_just_the_first() {
    let bytes = std::fs::read("tests/invalid/many-errors-at-once.yaml").unwrap();
    let errs = load_bytes("many.yaml", &bytes).unwrap_err();
    let codes: Vec<&str> = errs.diagnostics.iter().map(|d| d.code).collect();
    assert_eq!(
        codes,
        [
            "out-of-range",
            "unknown-field",
            "out-of-range",
            "unknown-arm",
            "out-of-range"
        ]
    );
}

/// Mutations of a valid file (flipped bytes, truncations, spliced lines) never panic and always
/// give a task or located errors.
#[test]
fn mutated_task_files_never_panic() {
    use rand::{Rng, SeedableRng};
    let base = std::fs::read("tasks/candy.yaml").unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    for _ in 0..3000 {
        let mut bytes = base.clone();
        match rng.random_range(0..4) {
            0 => {
                for _ in 0..rng.random_range(1..8) {
                    let i = rng.random_range(0..bytes.len());
                    bytes[i] = rng.random();
                }
            }
            1 => bytes.truncate(rng.random_range(0..base.len())),
            2 => {
                let i = rng.random_range(0..bytes.len());
                let j = rng.random_range(0..bytes.len());
                let chunk: Vec<u8> = bytes[i.min(j)..i.max(j)].to_vec();
                let at = rng.random_range(0..bytes.len());
                bytes.splice(at..at, chunk);
            }
            _ => {
                let i = rng.random_range(0..bytes.len());
                bytes.insert(i, b"\n\t :-[]{}&*!|>'\"%@`#,?"[rng.random_range(0..21)]);
            }
        }
        if let Err(errs) = load_bytes("mutant.yaml", &bytes) {
            assert!(!errs.diagnostics.is_empty());
            for d in &errs.diagnostics {
                assert!(d.span.end <= errs.text.len(), "{d:?}");
            }
        }
    }
}
