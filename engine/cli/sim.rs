//! `seqrun sim serve` (the simulator as a zenoh peer) and `seqrun sim record` (simulated
//! episodes as a LeRobot dataset).

use std::path::PathBuf;

use tokio::sync::watch;

use super::{EXIT_INVALID, EXIT_NOT_SUCCESS, EXIT_OK, EXIT_UNREACHABLE, Format, load_and_compile};
use crate::compile::TaskGraph;
use crate::exec::{Executor, RunInfo};
use crate::sim::{Pace, Sim, SimConfig};
use crate::trace::Tracer;
use crate::transport::sim_peer as sim_serve;

use super::args::*;
use super::launch::*;

#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// The task file (the simulator's items are its stages).
    task: PathBuf,
    #[command(flatten)]
    sim: SimArgs,
    /// How fast the served simulator runs: `realtime` (actions at the control rate, inferences
    /// and homing as long as configured, on the wall clock), a speed-up such as `10x`, or
    /// `virtual` (every query answered at once).
    #[arg(long, value_name = "realtime|Nx|virtual", default_value = "realtime")]
    sim_pace: Pace,
    /// Serve both halves, or only the robot (beside a real VLA server on the same prefix) or
    /// only the VLA (beside a real robot driver).
    #[arg(long, value_enum, default_value_t = sim_serve::Serving::Both)]
    only: sim_serve::Serving,
    #[command(flatten)]
    peers: PeerArgs,
}

pub fn serve(a: ServeArgs) -> u8 {
    let Ok((loaded, graph)) = load_and_compile(&a.task, Format::Full) else {
        return EXIT_INVALID;
    };
    let cfg = match sim_config(&a.sim, &graph) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: {e}");
            return EXIT_INVALID;
        }
    };
    let mut opts = match a.peers.options() {
        Ok(o) => o,
        Err(e) => {
            eprintln!("error: {e}");
            return EXIT_INVALID;
        }
    };
    if opts.listen.is_empty() && opts.config_file.is_none() {
        opts.listen.push("tcp/127.0.0.1:7447".into());
    }
    let rt = match runtime(true) {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("error: cannot start the async runtime: {e}");
            return EXIT_NOT_SUCCESS;
        }
    };
    let seed = cfg.seed;
    let endpoints = if opts.listen.is_empty() {
        "the configured endpoints".to_owned()
    } else {
        opts.listen.join(", ")
    };
    let result = rt.block_on(async {
        let (tx, mut rx) = watch::channel(None);
        watch_signals(tx);
        let shutdown = async move {
            let _ = rx.wait_for(Option::is_some).await;
        };
        let ready = || {
            let what = match a.only {
                sim_serve::Serving::Both => "VLA and robot",
                sim_serve::Serving::Robot => "robot",
                sim_serve::Serving::Vla => "VLA",
            };
            println!(
                "seqrun {}: serving the simulated {what} for `{}` under `{}/` on {endpoints}, seed {seed}",
                env!("CARGO_PKG_VERSION"),
                loaded.task.task,
                opts.prefix,
            );
            use std::io::Write;
            let _ = std::io::stdout().flush();
        };
        sim_serve::serve(&graph, cfg, a.sim_pace, &opts, a.only, ready, shutdown).await
    });
    match result {
        Ok(()) => EXIT_OK,
        Err(e) => {
            eprintln!("error: {e}");
            match Failure::from(e) {
                Failure::Unreachable(_) => EXIT_UNREACHABLE,
                Failure::Invalid(_) => EXIT_INVALID,
                Failure::Other(_) => EXIT_NOT_SUCCESS,
            }
        }
    }
}

#[derive(Debug, clap::Args)]
pub struct RecordArgs {
    /// The task file.
    task: PathBuf,
    /// Episodes to simulate (seeds SEED, SEED+1, ...).
    #[arg(long, default_value_t = 20)]
    episodes: u32,
    /// Where to write the data (safetensors: `features`, `labels`, `episode`).
    #[arg(short, long, value_name = "PATH", required_unless_present = "lerobot")]
    output: Option<PathBuf>,
    /// Write a LeRobot dataset (v3.0) of every executed step instead, with the features.
    #[arg(long, value_name = "DIR", conflicts_with = "output")]
    lerobot: Option<PathBuf>,
    #[command(flatten)]
    sim: SimArgs,
}

/// `seqrun sim record`: features and ground-truth labels of simulated episodes.
pub fn record(a: RecordArgs) -> u8 {
    let Ok((_, graph)) = load_and_compile(&a.task, Format::Full) else {
        return EXIT_INVALID;
    };
    let cfg = match sim_config(&a.sim, &graph) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: {e}");
            return EXIT_INVALID;
        }
    };
    if let Some(dir) = &a.lerobot {
        return record_lerobot(&graph, cfg, a.episodes, dir);
    }
    let output = a.output.expect("clap requires --output without --lerobot");
    let data =
        match runtime(false).map(|rt| rt.block_on(crate::study::record(&graph, cfg, a.episodes))) {
            Ok(Ok(d)) => d,
            Ok(Err(e)) => {
                eprintln!("error: {e}");
                return EXIT_NOT_SUCCESS;
            }
            Err(e) => {
                eprintln!("error: cannot start the async runtime: {e}");
                return EXIT_NOT_SUCCESS;
            }
        };
    if let Err(e) = data.save(&output) {
        eprintln!("error: cannot write {}: {e}", output.display());
        return EXIT_INVALID;
    }
    let done = data.labels.iter().filter(|&&l| l == 0.0).count();
    println!(
        "recorded {} inferences ({} in progress, {done} complete) of {} episodes, {} features each, to {}",
        data.len(),
        data.len() - done,
        a.episodes,
        data.dim,
        output.display()
    );
    EXIT_OK
}

/// `seqrun sim record --lerobot DIR`: simulated episodes (seeds SEED, SEED+1, ...) with
/// features, every executed step recorded.
fn record_lerobot(graph: &TaskGraph, cfg: SimConfig, episodes: u32, dir: &std::path::Path) -> u8 {
    let rec = match crate::dataset::Recorder::create(
        dir,
        cfg.control_hz,
        1,
        graph.robot.dof,
        graph.robot.name.clone(),
        true,
    )
    .map(|r| r.with_state_names(&graph.robot.state_names))
    {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: cannot record into {}: {e}", dir.display());
            return EXIT_INVALID;
        }
    };
    let rt = match runtime(false) {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("error: cannot start the async runtime: {e}");
            return EXIT_NOT_SUCCESS;
        }
    };
    for e in 0..episodes {
        let cfg = SimConfig {
            seed: cfg.seed + u64::from(e),
            features: true,
            ..cfg.clone()
        };
        let tracer = Tracer::new().with(rec.clone());
        let sim = Sim::new(graph, cfg, Some(tracer.clone()));
        let mut ex = Executor::new(
            graph,
            rec.vla(sim.vla),
            rec.robot(sim.robot),
            sim.clock,
            tracer,
        );
        if let Err(err) = rt.block_on(ex.run(RunInfo::default())) {
            eprintln!("error: {err}");
            return EXIT_NOT_SUCCESS;
        }
    }
    println!(
        "recorded {} episodes (stage attempts) of {episodes} simulated runs to {} (LeRobot v3.0)",
        rec.episodes(),
        dir.display()
    );
    EXIT_OK
}
