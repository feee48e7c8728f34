//! `seqrun test`: runs scenarios on the simulator, checks their expectations and compares
//! each trace with its snapshot, insta's workflow for task files.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use clap::ValueEnum;

use super::{EXIT_INVALID, EXIT_NOT_SUCCESS, EXIT_OK, Format, print_errors};
use crate::scenario::{self, Scenario, ScenarioError, snapshot};

#[derive(Debug, clap::Args)]
pub struct TestArgs {
    /// Scenario files (`*.scenario.yaml`), or directories to search for them [default: .].
    paths: Vec<PathBuf>,
    /// Write the new snapshots instead of pending ones: accept every change.
    #[arg(long)]
    accept: bool,
    /// `human`: one line per scenario, then what differs; `junit`: JUnit XML on stdout, for
    /// CI systems.
    #[arg(long, value_enum, default_value_t = Report::Human)]
    format: Report,
    /// Write a starter scenario for this task file (`TASK.scenario.yaml` beside it) and its
    /// snapshot, with the expectations its run meets.
    #[arg(long, value_name = "TASK", conflicts_with_all = ["paths", "accept"])]
    init: Option<PathBuf>,
}

#[derive(Debug, Clone, Copy, PartialEq, ValueEnum)]
enum Report {
    Human,
    Junit,
}

/// How one seed's run went.
struct CaseResult {
    seed: u32,
    secs: f64,
    /// What failed: broken expectations, then the snapshot's differences.
    failures: Vec<String>,
    /// The snapshot was written (accepted, or new with `--accept`).
    accepted: bool,
    /// The pending file written for review.
    pending: Option<PathBuf>,
}

struct ScenarioResult {
    path: PathBuf,
    /// The scenario could not run: what is wrong with it (already printed in human form).
    invalid: Option<String>,
    cases: Vec<CaseResult>,
}

pub fn test(a: TestArgs) -> u8 {
    if let Some(task) = &a.init {
        return init(task);
    }
    let paths = if a.paths.is_empty() {
        vec![PathBuf::from(".")]
    } else {
        a.paths.clone()
    };
    let mut files = Vec::new();
    for p in &paths {
        match scenario::discover(p) {
            Ok(found) if found.is_empty() => {
                eprintln!(
                    "error: no scenario files (*{}) under {}; `seqrun test --init TASK` writes one",
                    scenario::SUFFIX,
                    p.display()
                );
                return EXIT_INVALID;
            }
            Ok(found) => files.extend(found),
            Err(e) => {
                eprintln!("error: cannot read {}: {e}", p.display());
                return EXIT_INVALID;
            }
        }
    }
    // Overlapping paths name a scenario once.
    files.sort();
    files.dedup();
    for f in &files {
        if !f.to_string_lossy().ends_with(scenario::SUFFIX) {
            eprintln!(
                "error: {} is not a scenario file (their names end in {}); \
                 `seqrun test --init {}` writes one for a task file",
                f.display(),
                scenario::SUFFIX,
                f.display()
            );
            return EXIT_INVALID;
        }
    }
    let human = a.format == Report::Human;
    let mut results = Vec::new();
    for f in &files {
        let r = run_scenario(f, a.accept, human);
        if human {
            print!("{}", human_report(&r));
        }
        results.push(r);
    }
    let invalid = results.iter().filter(|r| r.invalid.is_some()).count();
    let cases: Vec<&CaseResult> = results.iter().flat_map(|r| &r.cases).collect();
    let failed = cases.iter().filter(|c| !c.failures.is_empty()).count();
    let accepted = cases.iter().filter(|c| c.accepted).count();
    if human {
        let mut line = format!(
            "\n{} scenario{}, {} run{}: {} passed, {failed} failed",
            results.len(),
            plural(results.len()),
            cases.len(),
            plural(cases.len()),
            cases.len() - failed
        );
        if accepted > 0 {
            let _ = write!(line, ", {accepted} snapshots written");
        }
        if invalid > 0 {
            let _ = write!(line, ", {invalid} could not run");
        }
        println!("{line}");
        if cases.iter().any(|c| c.pending.is_some()) {
            println!(
                "review the pending snapshots (*.snap.new) and accept them with `seqrun test \
                 --accept` (or `cargo insta review`)"
            );
        }
    } else {
        print!("{}", junit(&results));
    }
    if invalid > 0 {
        EXIT_INVALID
    } else if failed > 0 {
        EXIT_NOT_SUCCESS
    } else {
        EXIT_OK
    }
}

fn plural(n: usize) -> &'static str {
    if n == 1 { "" } else { "s" }
}

fn run_scenario(path: &Path, accept: bool, human: bool) -> ScenarioResult {
    let mut out = ScenarioResult {
        path: path.to_path_buf(),
        invalid: None,
        cases: Vec::new(),
    };
    let s = match scenario::load(path) {
        Ok(s) => s,
        Err(e) => {
            let message = match &e {
                ScenarioError::Invalid(errs) => {
                    if human {
                        print_errors(errs, Format::Full);
                    }
                    errs.short().trim_end().to_owned()
                }
                other => {
                    if human {
                        eprintln!("error: {other}");
                    }
                    other.to_string()
                }
            };
            out.invalid = Some(message);
            return out;
        }
    };
    for &seed in &s.file.seeds {
        out.cases.push(run_case(&s, seed, accept));
    }
    out
}

fn run_case(s: &Scenario, seed: u32, accept: bool) -> CaseResult {
    let t = Instant::now();
    let mut r = CaseResult {
        seed,
        secs: 0.0,
        failures: Vec::new(),
        accepted: false,
        pending: None,
    };
    let case = match s.run(seed) {
        Ok(c) => c,
        Err(e) => {
            r.failures.push(format!("the run failed: {e}"));
            return r;
        }
    };
    r.failures
        .extend(scenario::expect::check(&s.file.expect, &case, &s.graph));
    let snap = s.snapshot_path(seed);
    let pending = snapshot::pending_path(&snap);
    let source = s
        .path
        .file_name()
        .map_or(String::new(), |n| n.to_string_lossy().into_owned());
    let expression = format!("seed {seed}");
    let header = snapshot::Header {
        source: &source,
        expression: &expression,
        input_file: &s.task_path,
    };
    let stored = match snapshot::read(&snap) {
        Ok(x) => x,
        Err(e) => {
            r.failures
                .push(format!("cannot read the snapshot {}: {e}", snap.display()));
            return r;
        }
    };
    let differences = match &stored {
        Some(old) => scenario::diff::diff(old, &case.snapshot),
        None => Vec::new(),
    };
    let matches = stored.is_some() && differences.is_empty();
    let written = if matches {
        // A pending file left by an earlier run is stale now.
        snapshot::remove(&pending)
    } else if accept {
        r.accepted = true;
        snapshot::write(&snap, &header, &case.snapshot).and_then(|()| snapshot::remove(&pending))
    } else {
        match &stored {
            None => r.failures.push(format!(
                "no snapshot yet: the trace is in {} for review",
                pending.display()
            )),
            Some(_) => {
                r.failures.push(format!(
                    "the trace differs from {} (new trace: {}):",
                    snap.display(),
                    pending.display()
                ));
                r.failures
                    .extend(differences.iter().map(|d| format!("    {d}")));
            }
        }
        r.pending = Some(pending.clone());
        snapshot::write(&pending, &header, &case.snapshot)
    };
    if let Err(e) = written {
        r.failures.push(format!("cannot write the snapshot: {e}"));
    }
    r.secs = t.elapsed().as_secs_f64();
    r
}

fn human_report(r: &ScenarioResult) -> String {
    let mut s = String::new();
    let path = r.path.display();
    if r.invalid.is_some() {
        let _ = writeln!(s, "INVALID {path}");
        return s;
    }
    let failed: Vec<&CaseResult> = r.cases.iter().filter(|c| !c.failures.is_empty()).collect();
    let seeds = r
        .cases
        .iter()
        .map(|c| c.seed.to_string())
        .collect::<Vec<_>>()
        .join(", ");
    let seeds = format!("seed{} {seeds}", plural(r.cases.len()));
    if failed.is_empty() {
        let written = r.cases.iter().filter(|c| c.accepted).count();
        let note = if written > 0 {
            format!(", {written} snapshot{} written", plural(written))
        } else {
            String::new()
        };
        let _ = writeln!(s, "ok      {path} ({seeds}{note})");
        return s;
    }
    let _ = writeln!(
        s,
        "FAILED  {path} ({seeds}: {} of {} failed)",
        failed.len(),
        r.cases.len()
    );
    for c in failed {
        let _ = writeln!(s, "  seed {}:", c.seed);
        for f in &c.failures {
            let _ = writeln!(s, "    {f}");
        }
    }
    s
}

fn xml(s: &str) -> String {
    // XML 1.0 has no way to write control characters other than these three.
    let printable: String = s
        .chars()
        .map(|c| {
            if c.is_control() && !matches!(c, '\n' | '\t' | '\r') {
                '?'
            } else {
                c
            }
        })
        .collect();
    crate::analysis::html::esc(&printable)
}

/// JUnit XML: a test suite per scenario file, a test case per seed.
fn junit(results: &[ScenarioResult]) -> String {
    let mut s = String::from("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n");
    let tests: usize = results.iter().map(|r| r.cases.len().max(1)).sum();
    let failures: usize = results
        .iter()
        .flat_map(|r| &r.cases)
        .filter(|c| !c.failures.is_empty())
        .count();
    let errors = results.iter().filter(|r| r.invalid.is_some()).count();
    let _ = writeln!(
        s,
        "<testsuites name=\"seqrun test\" tests=\"{tests}\" failures=\"{failures}\" errors=\"{errors}\">"
    );
    for r in results {
        let name = xml(&r.path.display().to_string());
        let f = r.cases.iter().filter(|c| !c.failures.is_empty()).count();
        let time: f64 = r.cases.iter().map(|c| c.secs).sum();
        let _ = writeln!(
            s,
            "  <testsuite name=\"{name}\" tests=\"{}\" failures=\"{f}\" errors=\"{}\" time=\"{time:.3}\">",
            r.cases.len().max(1),
            u8::from(r.invalid.is_some())
        );
        if let Some(why) = &r.invalid {
            let _ = writeln!(
                s,
                "    <testcase name=\"load\" classname=\"{name}\">\n      <error message=\"the scenario cannot run\">{}</error>\n    </testcase>",
                xml(why)
            );
        }
        for c in &r.cases {
            let _ = write!(
                s,
                "    <testcase name=\"seed {}\" classname=\"{name}\" time=\"{:.3}\"",
                c.seed, c.secs
            );
            if c.failures.is_empty() {
                s.push_str("/>\n");
            } else {
                let first = c.failures[0].trim_end_matches(':');
                let _ = writeln!(
                    s,
                    ">\n      <failure message=\"{}\">{}</failure>\n    </testcase>",
                    xml(first),
                    xml(&c.failures.join("\n"))
                );
            }
        }
        s.push_str("  </testsuite>\n");
    }
    s.push_str("</testsuites>\n");
    s
}

/// `--init TASK`: a starter scenario beside the task, and its first snapshot.
fn init(task: &Path) -> u8 {
    let name = task
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let stem = name
        .strip_suffix(".yaml")
        .or_else(|| name.strip_suffix(".yml"))
        .unwrap_or(&name);
    if name.ends_with(scenario::SUFFIX) {
        eprintln!("error: {} is a scenario already", task.display());
        return EXIT_INVALID;
    }
    let path = task.with_file_name(format!("{stem}{}", scenario::SUFFIX));
    if path.exists() {
        eprintln!(
            "error: {} exists; edit it, or remove it to start again",
            path.display()
        );
        return EXIT_INVALID;
    }
    if super::load_and_compile(task, Format::Full).is_err() {
        // What is wrong with the task was printed.
        return EXIT_INVALID;
    }
    // A first draft without expectations, run once to learn what the task does.
    let draft = starter(&name, None);
    if let Err(e) = std::fs::write(&path, &draft) {
        eprintln!("error: cannot write {}: {e}", path.display());
        return EXIT_INVALID;
    }
    let case = scenario::load(&path)
        .map_err(|e| e.to_string())
        .and_then(|s| s.run(0).map(|c| (s, c)).map_err(|e| e.to_string()));
    let (s, case) = match case {
        Ok(x) => x,
        Err(e) => {
            let _ = std::fs::remove_file(&path);
            eprintln!("error: {e}");
            return EXIT_INVALID;
        }
    };
    let text = starter(&name, Some(&case));
    let snap = s.snapshot_path(0);
    let expression = "seed 0";
    let header = snapshot::Header {
        source: &format!("{stem}{}", scenario::SUFFIX),
        expression,
        input_file: &name,
    };
    let written =
        std::fs::write(&path, text).and_then(|()| snapshot::write(&snap, &header, &case.snapshot));
    if let Err(e) = written {
        eprintln!("error: cannot write the scenario: {e}");
        return EXIT_INVALID;
    }
    println!("wrote {}", path.display());
    println!(
        "wrote {} (the trace of seed 0: `{}`, {} stages completed)",
        snap.display(),
        case.result.outcome.as_str(),
        case.summary.completed().len()
    );
    println!("run it with `seqrun test {}`", path.display());
    EXIT_OK
}

/// A starter scenario's text: every simulator setting at its default, commented out, and the
/// expectations the run met.
fn starter(task: &str, case: Option<&scenario::Case>) -> String {
    let d = crate::sim::SimConfig::default();
    let mut s = format!(
        "# A scenario of {task}: `seqrun test` runs it on the simulator for each seed, checks\n\
         # `expect` and compares the trace with its snapshot in snapshots/. Its JSON Schema, for\n\
         # an editor: `seqrun schema --scenario`.\n\
         task: {task}\n\
         seeds: [0]\n\
         sim:                        # the simulator's settings (unset: the defaults)\n\
         \x20 noise: {}                # σ of the noise on p\n\
         \x20 # dip_rate: 0.05         # spurious dips of p, per inference\n\
         \x20 # fault_rate: 0.01       # replies the VLA does not send\n\
         \x20 # stalls: [STAGE:1]      # stages whose first attempt stalls\n\
         \x20 # fail_rate: 0.1         # items that slip from the gripper, per attempt\n\
         \x20 # preset: seqvla-j       # p as the paper's measured head gives it\n\
         \x20 # image: 224x224\n",
        d.noise
    );
    let Some(case) = case else { return s };
    s.push_str("expect:                     # checked on every seed, whatever the snapshot\n");
    s.push_str(&format!("  outcome: {}\n", case.result.outcome.as_str()));
    let done = case.summary.completed();
    s.push_str(&format!("  stages: [{}]\n", done.join(", ")));
    if case.summary.sequence_errors.is_empty() {
        s.push_str("  no_sequence_error: true\n");
    }
    s.push_str("  # visits: [STAGE]           # stages that must start: a branch, a recovery\n");
    s.push_str("  # transitions: [\"A -> B\"]   # transitions that must be taken\n");
    s.push_str("  # max_inferences: {\"*\": 40} # inferences per attempt, at most\n");
    s
}
