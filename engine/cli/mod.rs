//! The `seqrun` command line: argument parsing, rendering and exit codes.
//!
//! `seqrun TASK` is `seqrun run TASK`. Every verb maps its result to the exit codes of the
//! README: 0 success, 1 the task ran but did not succeed, 2 invalid input, 3 a peer could not
//! be reached, 130 interrupted. Library errors are rendered here and nowhere else.

mod progress;
mod report;

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};

use crate::compile::{self, TaskGraph, render};
use crate::exec::{RunInfo, StopRequest};
use crate::sim::{ImageLayout, SimConfig, Stall};
use crate::spec::{self, LoadError, LoadedTask, TaskFileErrors};
use crate::trace::{JsonlFile, Memory, RunOutcome, Summary, Tracer};

pub use report::render_diagnostics;

pub const EXIT_OK: u8 = 0;
pub const EXIT_NOT_SUCCESS: u8 = 1;
pub const EXIT_INVALID: u8 = 2;
pub const EXIT_UNREACHABLE: u8 = 3;
pub const EXIT_INTERRUPTED: u8 = 130;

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
    Run(RunArgs),
    /// Check task files and report every error found.
    Check(CheckArgs),
    /// Print the compiled stage graph.
    Graph(GraphArgs),
    /// Print the JSON Schema of task files.
    Schema,
}

#[derive(Debug, clap::Args)]
struct RunArgs {
    /// The task file.
    task: PathBuf,
    /// Where to write the trace [default: runs/TASK-TIME.jsonl].
    #[arg(long, value_name = "PATH")]
    trace: Option<PathBuf>,
    /// Simulator seed: the same seed gives the same trace, byte for byte.
    #[arg(long, default_value_t = 0, value_name = "N")]
    seed: u64,
    /// Standard deviation of the noise on the simulated p.
    #[arg(long, value_name = "SIGMA", default_value_t = SimConfig::default().noise)]
    sim_noise: f64,
    /// Probability per inference of a spurious dip of the simulated p.
    #[arg(long, value_name = "RATE", default_value_t = 0.0)]
    sim_dip_rate: f64,
    /// Probability per inference that the simulated VLA does not answer.
    #[arg(long, value_name = "RATE", default_value_t = 0.0)]
    sim_fault_rate: f64,
    /// Make a stage stall: STAGE (every attempt) or STAGE:N (its first N attempts). Repeatable.
    #[arg(long, value_name = "STAGE[:N]")]
    sim_stall: Vec<Stall>,
    /// Simulated camera image size.
    #[arg(long, value_name = "HxW", default_value = "224x224", value_parser = parse_size)]
    sim_image: (usize, usize),
    /// Simulated camera image layout.
    #[arg(long, value_enum, default_value_t = Layout::Chw)]
    sim_layout: Layout,
    /// No progress display.
    #[arg(long, short)]
    quiet: bool,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum Layout {
    Chw,
    Hwc,
}

fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (h, w) = s
        .split_once('x')
        .ok_or_else(|| format!("`{s}`: expected HEIGHTxWIDTH, such as 224x224"))?;
    let h = h.parse().map_err(|_| format!("`{h}` is not a height"))?;
    let w = w.parse().map_err(|_| format!("`{w}` is not a width"))?;
    Ok((h, w))
}

#[derive(Debug, clap::Args)]
struct CheckArgs {
    /// Task files to check.
    #[arg(required = true)]
    tasks: Vec<PathBuf>,
    /// `full`: snippets and help; `short`: one `path:line:column: message` line per error.
    #[arg(long, value_enum, default_value_t = Format::Full)]
    format: Format,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum Format {
    Full,
    Short,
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

const VERBS: &[&str] = &["run", "check", "graph", "schema", "help"];

/// `seqrun TASK ...` means `seqrun run TASK ...`.
fn with_default_verb(mut args: Vec<String>) -> Vec<String> {
    if let Some(first) = args.get(1) {
        if !first.starts_with('-') && !VERBS.contains(&first.as_str()) {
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
        Cmd::Run(a) => run(a),
        Cmd::Check(a) => check(a),
        Cmd::Graph(a) => graph(a),
        Cmd::Schema => {
            print!("{}", spec::json_schema_text());
            EXIT_OK
        }
    })
}

fn color() -> bool {
    std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none()
}

fn print_errors(errs: &TaskFileErrors, format: Format) {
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
            eprintln!("error: {}: {e}", path.display());
            Err(())
        }
    }
}

fn check(a: CheckArgs) -> u8 {
    let mut bad = 0;
    for path in &a.tasks {
        match load_and_compile(path, a.format) {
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

fn default_trace_path(task: &str) -> PathBuf {
    let now = humantime::format_rfc3339_seconds(std::time::SystemTime::now()).to_string();
    let stamp: String = now
        .chars()
        .filter(|c| c.is_ascii_digit() || *c == 'T')
        .collect();
    let safe: String = task
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect();
    PathBuf::from("runs").join(format!("{safe}-{stamp}.jsonl"))
}

fn run(a: RunArgs) -> u8 {
    let Ok((loaded, graph)) = load_and_compile(&a.task, Format::Full) else {
        return EXIT_INVALID;
    };
    for stall in &a.sim_stall {
        if graph.node_by_id(&stall.stage).is_none() {
            let ids: Vec<&str> = graph.stage_list().map(|s| s.id.as_str()).collect();
            eprintln!(
                "error: --sim-stall: no stage `{}` (stages: {})",
                stall.stage,
                ids.join(", ")
            );
            return EXIT_INVALID;
        }
    }
    let trace_path = a
        .trace
        .clone()
        .unwrap_or_else(|| default_trace_path(&loaded.task.task));
    let file = match JsonlFile::create(&trace_path) {
        Ok(f) => f,
        Err(e) => {
            eprintln!("error: cannot create trace {}: {e}", trace_path.display());
            return EXIT_INVALID;
        }
    };
    let cfg = SimConfig {
        seed: a.seed,
        noise: a.sim_noise,
        dip_rate: a.sim_dip_rate,
        fault_rate: a.sim_fault_rate,
        stalls: a.sim_stall.clone(),
        image_height: a.sim_image.0,
        image_width: a.sim_image.1,
        image_layout: match a.sim_layout {
            Layout::Chw => ImageLayout::Chw,
            Layout::Hwc => ImageLayout::Hwc,
        },
        ..SimConfig::default()
    };
    if !(0.0..=1.0).contains(&cfg.dip_rate)
        || !(0.0..=1.0).contains(&cfg.fault_rate)
        || cfg.noise < 0.0
    {
        eprintln!("error: --sim-noise must be ≥ 0, --sim-dip-rate and --sim-fault-rate in [0, 1]");
        return EXIT_INVALID;
    }
    println!(
        "seqrun {}: running `{}` ({} stages) on the built-in simulator (no VLA endpoint configured), seed {}",
        env!("CARGO_PKG_VERSION"),
        loaded.task.task,
        graph.stages.len(),
        a.seed
    );
    println!("trace: {}", trace_path.display());
    let memory = Memory::default();
    let mut tracer = Tracer::new().with(file).with(memory.clone());
    let progress = (!a.quiet).then(|| progress::Progress::new(graph.stages.len()));
    if let Some(p) = &progress {
        tracer = tracer.with(p.clone());
    }
    let info = RunInfo {
        file: loaded.path.clone(),
        file_hash: loaded.hash.clone(),
        vla: "sim".into(),
        robot: "sim".into(),
        ..RunInfo::default()
    };
    let rt = match tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("error: cannot start the async runtime: {e}");
            return EXIT_NOT_SUCCESS;
        }
    };
    let result = rt.block_on(async {
        let (tx, rx) = tokio::sync::watch::channel(None);
        tokio::spawn(async move {
            if tokio::signal::ctrl_c().await.is_ok() {
                let _ = tx.send(Some(StopRequest::Interrupt("SIGINT".into())));
            }
        });
        crate::sim::run(&graph, cfg, tracer, info, Some(rx)).await
    });
    if let Some(p) = &progress {
        p.finish();
    }
    let summary = Summary::from_events(&memory.events());
    match result {
        Ok((res, _truth)) => {
            print!("{}", report::summary_table(&summary, &graph));
            match res.outcome {
                RunOutcome::Success => EXIT_OK,
                RunOutcome::Interrupted => EXIT_INTERRUPTED,
                RunOutcome::Aborted | RunOutcome::Failed => EXIT_NOT_SUCCESS,
            }
        }
        Err(e) => {
            eprintln!("error: {e}; the robot was stopped and sent home");
            EXIT_NOT_SUCCESS
        }
    }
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
