//! The `seqrun` command line: argument parsing, rendering and exit codes.
//!
//! `seqrun TASK` is `seqrun run TASK`. Every verb maps its result to the exit codes of the
//! README: 0 success, 1 the task ran but did not succeed, 2 invalid input, 3 a peer could not
//! be reached, 130 interrupted by SIGINT, 143 by SIGTERM. Library errors are rendered here and nowhere else.

mod args;
mod bench;
mod bench_fleet;
mod ctl;
mod display;
mod fleet;
mod head;
mod launch;
mod progress;
mod resume;
mod run;
mod sim;
mod test;

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};

use crate::compile::{self, TaskGraph, render};
use crate::spec::{self, LoadError, LoadedTask, TaskFileErrors};

pub use display::render_diagnostics;

pub const EXIT_OK: u8 = 0;
pub const EXIT_NOT_SUCCESS: u8 = 1;
pub const EXIT_INVALID: u8 = 2;
pub const EXIT_UNREACHABLE: u8 = 3;
pub const EXIT_INTERRUPTED: u8 = 130;
pub const EXIT_TERMINATED: u8 = 143;

#[derive(Debug, Parser)]
#[command(
    name = "seqrun",
    version,
    about = "Run long-horizon robot manipulation tasks declared in YAML",
    after_help = "`seqrun TASK` is short for `seqrun run TASK`."
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Run a task (on the built-in simulator unless peers are configured).
    Run(run::RunArgs),
    /// Check task files and report every error found.
    Check(CheckArgs),
    /// Print the compiled stage graph.
    Graph(GraphArgs),
    /// Print the JSON Schema of task files (or of scenarios, or of the operator protocol's
    /// messages).
    Schema(SchemaArgs),
    /// Per-stage statistics of p from traces: entropy, KS between the phases.
    Analyze(AnalyzeArgs),
    /// Replay recorded p under other thresholds and debounce settings.
    Sweep(SweepArgs),
    /// Plot p over time, with the thresholds, stage boundaries and transitions (SVG).
    Plot(PlotArgs),
    /// A finished run as one self-contained HTML file: timeline, p per stage, transitions,
    /// faults, operator actions.
    Report(ReportArgs),
    /// Continue a run from the first stage its trace did not complete.
    Resume(resume::ResumeArgs),
    /// The simulator as a separate process, and recording its episodes.
    #[command(subcommand)]
    Sim(SimCmd),
    /// The completion head.
    #[command(subcommand)]
    Head(HeadCmd),
    /// Studies on the simulator: stop latency, transition accuracy.
    #[command(subcommand)]
    Bench(bench::BenchCmd),
    /// Run scenarios (`*.scenario.yaml`) on the simulator and compare each trace with its
    /// snapshot.
    Test(test::TestArgs),
    /// An operator's action for a running engine: pause, resume, skip, redo, goto, done,
    /// abort, confirm, reject (or estop).
    Ctl(ctl::CtlArgs),
    /// Every engine on a zenoh network.
    #[command(subcommand)]
    Fleet(fleet::FleetCmd),
    /// A zenoh router for a fleet's engines, drivers and VLA servers.
    Router(fleet::RouterArgs),
}

#[derive(Debug, Subcommand)]
enum SimCmd {
    /// Serve the simulated VLA and robot as zenoh peers.
    Serve(sim::ServeArgs),
    /// Record features and ground-truth labels of simulated episodes.
    Record(sim::RecordArgs),
}

#[derive(Debug, Subcommand)]
enum HeadCmd {
    /// Fit a completion head by binary cross-entropy on recorded features.
    Fit(head::FitArgs),
}

#[derive(Debug, clap::Args)]
struct SchemaArgs {
    /// The operator protocol's messages (`<prefix>/operator`, the console's `/api/operator`)
    /// instead of task files.
    #[arg(long, conflicts_with = "scenario")]
    operator: bool,
    /// Scenario files (`seqrun test`) instead of task files.
    #[arg(long)]
    scenario: bool,
}

#[derive(Debug, clap::Args)]
struct CheckArgs {
    /// Task files to check (and scenario files, `*.scenario.yaml`, with the task each names).
    #[arg(required = true)]
    tasks: Vec<PathBuf>,
    /// `full`: snippets and help; `short`: one `path:line:column: message` line per error.
    #[arg(long, value_enum, default_value_t = Format::Full)]
    format: Format,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub(crate) enum Format {
    Full,
    Short,
}

#[derive(Debug, clap::Args)]
struct AnalyzeArgs {
    /// Trace files; stages with the same id are pooled.
    #[arg(required = true)]
    traces: Vec<PathBuf>,
    /// JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// Bins of [0, 1] for the entropy of p.
    #[arg(long, default_value_t = 10)]
    bins: usize,
    /// Logarithm base of the entropy (2: bits, 2.718281828459045: nats).
    #[arg(long, default_value_t = 2.0)]
    base: f64,
}

/// Reads trace files, printing what is wrong with the first bad one.
fn read_traces(paths: &[PathBuf]) -> Option<Vec<Vec<crate::trace::Event>>> {
    let mut traces = Vec::new();
    for path in paths {
        let text = match std::fs::read_to_string(path) {
            Ok(t) => t,
            Err(e) => {
                eprintln!("error: cannot read {}: {e}", path.display());
                return None;
            }
        };
        match crate::trace::read_jsonl(&text) {
            Ok(ev) => traces.push(ev),
            Err(e) => {
                eprintln!("error: {}: not a seqrun trace: {e}", path.display());
                return None;
            }
        }
    }
    Some(traces)
}

#[derive(Debug, clap::Args)]
struct SweepArgs {
    /// Trace files.
    #[arg(required = true)]
    traces: Vec<PathBuf>,
    /// Thresholds: START..END:STEP or one value.
    #[arg(long, default_value = "0.05..0.5:0.05", value_parser = |s: &str| crate::analysis::sweep::parse_thresholds(s).map(Thresholds))]
    threshold: Thresholds,
    /// Debounce settings: START..END or one value.
    #[arg(long, default_value = "1", value_parser = |s: &str| crate::analysis::sweep::parse_debounce(s).map(Debounces))]
    debounce: Debounces,
    /// JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// Also draw early, late and missed transitions against the threshold (SVG).
    #[arg(long, value_name = "FILE.svg")]
    plot: Option<PathBuf>,
    /// Also fit the evidence gate's model from the traces, replay it at each `--early`, and
    /// print the task file's `gate:` block for the recommended one.
    #[arg(long)]
    fit_gate: bool,
    /// With --fit-gate: also fit when the work gets done (the onset model), so that the gate
    /// is a change-point detector that weighs the time into the stage and how `p` falls
    /// before done (see the book).
    #[arg(long, requires = "fit_gate")]
    onset: bool,
    /// Bins of the evidence gate's histograms.
    #[arg(long, default_value_t = 20)]
    gate_bins: usize,
    /// The evidence gate's error rates to replay.
    #[arg(long, value_delimiter = ',', default_value = "0.01,0.001,0.0001")]
    early: Vec<f64>,
}

#[derive(Debug, clap::Args)]
struct PlotArgs {
    /// The trace.
    trace: PathBuf,
    /// The SVG file to write.
    #[arg(short, long, value_name = "FILE.svg")]
    output: PathBuf,
}

fn plot(a: PlotArgs) -> u8 {
    let Some(traces) = read_traces(std::slice::from_ref(&a.trace)) else {
        return EXIT_INVALID;
    };
    match crate::analysis::plot::plot(&traces[0], &a.output) {
        Ok(()) => {
            println!("wrote {}", a.output.display());
            EXIT_OK
        }
        Err(e) => {
            eprintln!("error: {}: {e}", a.trace.display());
            EXIT_INVALID
        }
    }
}

#[derive(Debug, clap::Args)]
struct ReportArgs {
    /// The trace.
    trace: PathBuf,
    /// The HTML file to write.
    #[arg(short, long, value_name = "FILE.html")]
    output: PathBuf,
}

fn html_report(a: ReportArgs) -> u8 {
    let Some(traces) = read_traces(std::slice::from_ref(&a.trace)) else {
        return EXIT_INVALID;
    };
    // A run that never asked the VLA has no p to draw; the rest of the report stands.
    let plot = crate::analysis::plot::plot_svg(&traces[0]).ok();
    let html = crate::analysis::html::report(&traces[0], plot.as_deref());
    match std::fs::write(&a.output, html) {
        Ok(()) => {
            println!("wrote {}", a.output.display());
            EXIT_OK
        }
        Err(e) => {
            eprintln!("error: cannot write {}: {e}", a.output.display());
            EXIT_INVALID
        }
    }
}

// One argument, many values: clap needs them wrapped.
#[derive(Debug, Clone)]
struct Thresholds(Vec<f64>);
#[derive(Debug, Clone)]
struct Debounces(Vec<u32>);

fn sweep(a: SweepArgs) -> u8 {
    let Some(traces) = read_traces(&a.traces) else {
        return EXIT_INVALID;
    };
    let result = crate::analysis::sweep::sweep(&traces, &a.threshold.0, &a.debounce.0);
    let fitted = if a.fit_gate {
        if a.early.iter().any(|e| !(*e > 0.0 && *e <= 0.5)) {
            eprintln!("error: --early values must be in (0, 0.5]");
            return EXIT_INVALID;
        }
        match crate::analysis::evidence::fit(&traces, a.gate_bins) {
            Ok(f) => {
                let rows = crate::analysis::evidence::replay(&traces, &f, &a.early, a.onset);
                Some((f, rows))
            }
            Err(e) => {
                eprintln!("error: cannot fit the evidence gate: {e}");
                return EXIT_INVALID;
            }
        }
    } else {
        None
    };
    if let Some(path) = &a.plot {
        if let Err(e) = crate::analysis::plot::plot_sweep(&result, path) {
            eprintln!("error: {e}");
            return EXIT_INVALID;
        }
    }
    if a.json {
        let mut v = serde_json::to_value(&result).expect("a sweep is JSON");
        if let Some((f, rows)) = &fitted {
            v["evidence"] = serde_json::json!({"fit": f, "settings": rows});
        }
        println!("{}", serde_json::to_string_pretty(&v).expect("JSON"));
    } else {
        print!("{}", display::sweep_table(&result));
        if let Some((f, rows)) = &fitted {
            print!("{}", display::evidence_table(rows));
            let pick = rows
                .iter()
                .find(|r| r.recommended)
                .map_or(0.001, |r| r.early_setting);
            println!("\n{}", f.yaml(pick, a.onset));
        }
    }
    EXIT_OK
}

fn analyze(a: AnalyzeArgs) -> u8 {
    if a.bins == 0 || !(a.base > 0.0 && a.base != 1.0) {
        eprintln!("error: --bins must be at least 1 and --base positive and not 1");
        return EXIT_INVALID;
    }
    let Some(traces) = read_traces(&a.traces) else {
        return EXIT_INVALID;
    };
    let opts = crate::analysis::analyze::Options {
        bins: a.bins,
        base: a.base,
    };
    let result = crate::analysis::analyze::analyze(&traces, opts);
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&result).expect("an analysis is JSON")
        );
    } else {
        print!("{}", display::analysis_table(&result));
    }
    EXIT_OK
}

#[derive(Debug, clap::Args)]
struct GraphArgs {
    task: PathBuf,
    #[arg(long, value_enum, default_value_t = GraphFormat::Dot)]
    format: GraphFormat,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum GraphFormat {
    Dot,
    Mermaid,
}

/// The runtime of a command that talks to peers (`ctl`, `fleet`, `router`, `bench fleet`);
/// `None`, with the error printed, when the system gives none.
fn runtime() -> Option<tokio::runtime::Runtime> {
    match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
    {
        Ok(rt) => Some(rt),
        Err(e) => {
            eprintln!("error: {e}");
            None
        }
    }
}

/// `seqrun TASK ...` means `seqrun run TASK ...`: anything first that is not a verb (read from
/// the parser itself, so that a new verb is never taken for a task file).
fn with_default_verb(mut args: Vec<String>) -> Vec<String> {
    use clap::CommandFactory;
    if let Some(first) = args.get(1) {
        let verb = first == "help"
            || Cli::command()
                .get_subcommands()
                .any(|c| c.get_name() == first.as_str());
        if !first.starts_with('-') && !verb {
            args.insert(1, "run".into());
        }
    }
    args
}

pub fn main() -> ExitCode {
    let args = with_default_verb(std::env::args().collect());
    let cli = match Cli::try_parse_from(args) {
        Ok(c) => c,
        Err(e) => {
            let _ = e.print();
            return ExitCode::from(if e.use_stderr() {
                EXIT_INVALID
            } else {
                EXIT_OK
            });
        }
    };
    ExitCode::from(match cli.cmd {
        Cmd::Run(a) => run::run(a),
        Cmd::Sim(SimCmd::Serve(a)) => sim::serve(a),
        Cmd::Resume(a) => resume::resume(a),
        Cmd::Analyze(a) => analyze(a),
        Cmd::Sweep(a) => sweep(a),
        Cmd::Plot(a) => plot(a),
        Cmd::Sim(SimCmd::Record(a)) => sim::record(a),
        Cmd::Head(HeadCmd::Fit(a)) => head::fit(a),
        Cmd::Check(a) => check(a),
        Cmd::Bench(c) => bench::bench(c),
        Cmd::Ctl(a) => ctl::ctl(a),
        Cmd::Fleet(c) => fleet::fleet(c),
        Cmd::Router(a) => fleet::router(a),
        Cmd::Test(a) => test::test(a),
        Cmd::Report(a) => html_report(a),
        Cmd::Graph(a) => graph(a),
        Cmd::Schema(a) => {
            if a.operator {
                print!("{}", crate::exec::operator::json_schema_text());
            } else if a.scenario {
                print!("{}", crate::scenario::json_schema_text());
            } else {
                print!("{}", spec::json_schema_text());
            }
            EXIT_OK
        }
    })
}

fn color() -> bool {
    std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none()
}

pub(crate) fn print_errors(errs: &TaskFileErrors, format: Format) {
    match format {
        Format::Full => eprint!("{}", render_diagnostics(errs, color())),
        Format::Short => eprint!("{}", errs.short()),
    }
}

/// Loads and compiles, printing what is wrong.
fn load_and_compile(path: &Path, format: Format) -> Result<(LoadedTask, TaskGraph), ()> {
    let loaded = match spec::load_path(path) {
        Ok(l) => l,
        Err(LoadError::Invalid(errs)) => {
            print_errors(&errs, format);
            return Err(());
        }
        Err(e @ LoadError::Io { .. }) => {
            eprintln!("error: {e}");
            return Err(());
        }
    };
    match compile::compile(&loaded.task) {
        Ok(g) => Ok((loaded, g)),
        Err(e) => {
            let errs = spec::diag::TaskFileErrors {
                path: loaded.path.clone(),
                text: loaded.text.clone(),
                diagnostics: vec![e.diagnostic(&loaded.task)],
            };
            print_errors(&errs, format);
            Err(())
        }
    }
}

fn check(a: CheckArgs) -> u8 {
    let mut bad = 0;
    for path in &a.tasks {
        if path.to_string_lossy().ends_with(crate::scenario::SUFFIX) {
            // A scenario is checked with the task it names.
            match crate::scenario::load(path) {
                Ok(s) => println!(
                    "ok: {} (scenario of `{}`, {} seed{})",
                    path.display(),
                    s.task.task.task,
                    s.file.seeds.len(),
                    if s.file.seeds.len() == 1 { "" } else { "s" }
                ),
                Err(crate::scenario::ScenarioError::Invalid(errs)) => {
                    print_errors(&errs, a.format);
                    bad += 1;
                }
                Err(e) => {
                    eprintln!("error: {e}");
                    bad += 1;
                }
            }
            continue;
        }
        let loaded = load_and_compile(path, a.format).and_then(|(l, g)| {
            // The files the task names must be there, readable and fit for the stages that use
            // them, as `run` will need them.
            match crate::signal::by_stage(&l, &g) {
                Ok(_) => Ok((l, g)),
                Err(errs) => {
                    print_errors(&errs, a.format);
                    Err(())
                }
            }
        });
        match loaded {
            Ok((l, g)) => println!(
                "ok: {} (task `{}`, {} stages)",
                path.display(),
                l.task.task,
                g.stages.len()
            ),
            Err(()) => bad += 1,
        }
    }
    if bad > 0 {
        eprintln!("{bad} of {} task files have errors", a.tasks.len());
        EXIT_INVALID
    } else {
        EXIT_OK
    }
}

fn graph(a: GraphArgs) -> u8 {
    let Ok((_, g)) = load_and_compile(&a.task, Format::Full) else {
        return EXIT_INVALID;
    };
    match a.format {
        GraphFormat::Dot => print!("{}", render::dot(&g)),
        GraphFormat::Mermaid => print!("{}", render::mermaid(&g)),
    }
    EXIT_OK
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v(args: &[&str]) -> Vec<String> {
        args.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn a_bare_task_means_run() {
        assert_eq!(
            with_default_verb(v(&["seqrun", "tasks/candy.yaml"])),
            v(&["seqrun", "run", "tasks/candy.yaml"])
        );
        assert_eq!(
            with_default_verb(v(&["seqrun", "check", "x"])),
            v(&["seqrun", "check", "x"])
        );
        assert_eq!(
            with_default_verb(v(&["seqrun", "--help"])),
            v(&["seqrun", "--help"])
        );
    }
}
