//! `seqrun resume`: a run continued where its trace stopped, with the decisions it had made
//! (see `exec::replay`).

use std::path::PathBuf;
use std::time::Duration;

use super::{EXIT_INVALID, EXIT_OK};
use crate::analysis::Summary;
use crate::exec::Replay;
use crate::sim::{Pace, SimConfig};
use crate::trace::{Resumed, RunOutcome};

use super::args::*;
use super::launch::*;

#[derive(Debug, clap::Args)]
pub struct ResumeArgs {
    /// The trace of the run to continue.
    from: PathBuf,
    /// Where to write the new trace [default: next to the old one, `-resumed-TIME`].
    #[arg(long, value_name = "PATH")]
    trace: Option<PathBuf>,
    /// The VLA [default: as in the earlier run when no zenoh option is given, else zenoh].
    #[arg(long, value_enum)]
    vla: Option<Backend>,
    /// The robot [default: as in the earlier run when no zenoh option is given, else zenoh].
    #[arg(long, value_enum)]
    robot: Option<Backend>,
    /// How fast the simulated half runs beside a real peer (as for `run`).
    #[arg(long, value_name = "realtime|Nx|virtual", default_value = "realtime")]
    sim_pace: Pace,
    #[command(flatten)]
    peers: PeerArgs,
    #[command(flatten)]
    console: ConsoleArgs,
    #[arg(long, short)]
    quiet: bool,
}

/// `seqrun resume`: continues a run where its trace stopped.
pub fn resume(a: ResumeArgs) -> u8 {
    let invalid = |m: String| {
        eprintln!("error: {}: {m}", a.from.display());
        EXIT_INVALID
    };
    let bytes = match std::fs::read(&a.from) {
        Ok(b) => b,
        Err(e) => return invalid(format!("cannot read the trace: {e}")),
    };
    let text = String::from_utf8_lossy(&bytes);
    let events = match crate::trace::read_jsonl(&text) {
        Ok(e) => e,
        Err(e) => return invalid(format!("not a seqrun trace: {e}")),
    };
    let Some(crate::trace::Event::RunStarted {
        file,
        file_hash,
        vla,
        robot,
        sim,
        completion,
        clock,
        ..
    }) = events.first().cloned()
    else {
        return invalid("the trace does not start with `run_started`".into());
    };
    let loaded = match crate::spec::load_path(file.as_ref()) {
        Ok(l) => l,
        Err(e) => return invalid(format!("cannot load its task file: {e}")),
    };
    if loaded.hash != file_hash {
        return invalid(format!(
            "refusing to resume: the task file {file} changed since the trace was written (hash {} then, {} now)",
            &file_hash[..12.min(file_hash.len())],
            &loaded.hash[..12]
        ));
    }
    let mut graph = match crate::compile::compile(&loaded.task) {
        Ok(g) => g,
        Err(e) => return invalid(e.to_string()),
    };
    // A run on time budgets goes on on the same budgets.
    if let Some(c) = &completion {
        match c.parse::<CompletionArg>() {
            Ok(c) => graph.complete_on_budget(c.0.map(Duration::from_secs_f64)),
            Err(e) => return invalid(format!("its `completion`: {e}")),
        }
    }
    let summary = Summary::from_events(&events);
    if summary.outcome == Some(RunOutcome::Success) {
        println!("{}: the run succeeded; nothing to resume", a.from.display());
        return EXIT_OK;
    }
    // The resumed run replays the earlier run's decisions up to where it stopped.
    let replay = Replay::from_events(&events);
    let Some(stage) = replay.resumes_at().map(str::to_owned) else {
        println!(
            "{}: the run did not start a stage; run it again instead",
            a.from.display()
        );
        return EXIT_OK;
    };
    let mut done = summary.completed();
    done.sort_unstable();
    done.dedup();
    // The earlier run's simulator, so a resumed simulated run is as reproducible as the first.
    let cfg = sim
        .and_then(|v| serde_json::from_value::<SimConfig>(v).ok())
        .unwrap_or_default();
    let parse = |s: &str| {
        if s == "zenoh" {
            Backend::Zenoh
        } else {
            Backend::Sim
        }
    };
    let network = a.peers.any();
    let trace = a.trace.clone().or_else(|| {
        let stem = a.from.file_stem()?.to_string_lossy().into_owned();
        let stamp = default_trace_path("x");
        let stamp = stamp
            .file_name()?
            .to_string_lossy()
            .trim_start_matches("x-")
            .to_owned();
        Some(a.from.with_file_name(format!("{stem}-resumed-{stamp}")))
    });
    println!(
        "resuming {} at stage `{stage}` ({} of {} done before)",
        a.from.display(),
        done.len(),
        graph.stages.len()
    );
    launch(Launch {
        cfg,
        pace: a.sim_pace,
        vla: a.vla.or((!network).then(|| parse(&vla))),
        robot: a.robot.or((!network).then(|| parse(&robot))),
        peers: a.peers,
        trace,
        quiet: a.quiet,
        resume: Some(Resumed {
            trace: a.from.display().to_string(),
            trace_hash: crate::spec::sha256_hex(&bytes),
            stage,
        }),
        replay: Some(replay),
        loaded,
        graph,
        completion,
        // The default control rate: a resumed run records nothing.
        control_hz: 50.0,
        // On the earlier run's clock.
        clock: match clock.as_deref() {
            Some("steps") => super::args::RunClock::Steps,
            _ => super::args::RunClock::Wall,
        },
        record: None,
        console: a.console.get(),
    })
}
