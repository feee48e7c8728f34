//! Embedding seqrun: load a task, add a branch of your own, run it on the simulator, read the
//! summary. Run with `cargo run --example embed -- tasks/candy.yaml`.
//!
//! The branch is a guard that ends the run early once a given stage completes: the kind of
//! conditional edge a lab adds without touching the executor.

use std::sync::Arc;

use seqrun::analysis::Summary;
use seqrun::compile::{Guard, GuardContext, Outcome, compile};
use seqrun::exec::RunInfo;
use seqrun::sim::{self, SimConfig};
use seqrun::spec::load_path;
use seqrun::trace::{Memory, Tracer};

/// Fires when `stage` completes: the edge it sits on goes straight to the end.
#[derive(Debug)]
struct StopAfter(String);

impl Guard for StopAfter {
    fn fires(&self, ctx: &GuardContext<'_>) -> bool {
        ctx.outcome == Outcome::Completed && ctx.stage.id == self.0
    }
    fn reason(&self) -> &str {
        "stop_after"
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let path = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "tasks/candy.yaml".into());
    let loaded = load_path(path.as_ref())?;
    let mut graph = compile(&loaded.task)?;
    let first = graph
        .stage_list()
        .next()
        .map(|s| s.id.clone())
        .unwrap_or_default();
    // Priority -1: tried before the usual completion edge.
    graph.add_edge(&first, "end", Arc::new(StopAfter(first.clone())), -1)?;

    let memory = Memory::default();
    let tracer = Tracer::new().with(memory.clone());
    let info = RunInfo {
        file: loaded.path.clone(),
        file_hash: loaded.hash.clone(),
        ..RunInfo::default()
    };
    let rt = tokio::runtime::Builder::new_current_thread().build()?;
    let (result, truth) =
        rt.block_on(sim::run(&graph, SimConfig::default(), tracer, info, None))?;

    let summary = Summary::from_events(&memory.events());
    println!(
        "outcome: {:?} after {} inferences",
        result.outcome, result.inferences
    );
    for row in &summary.stages {
        println!(
            "  {:<12} {:>3} inferences  {:?}",
            row.stage, row.inferences, row.reason
        );
    }
    println!("done in order: {:?}", truth.packed);
    Ok(())
}
