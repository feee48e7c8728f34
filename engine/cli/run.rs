//! `seqrun run`: its arguments, and the run they describe handed to [`super::launch`].

use std::path::PathBuf;
use std::time::Duration;

use super::args::*;
use super::launch::*;
use super::{EXIT_INVALID, Format, load_and_compile};
use crate::sim::Pace;

#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// The task file.
    pub(super) task: PathBuf,
    /// Where to write the trace [default: runs/TASK-TIME.jsonl].
    #[arg(long, value_name = "PATH")]
    pub(super) trace: Option<PathBuf>,
    /// The VLA [default: zenoh when a zenoh option is given, else sim].
    #[arg(long, value_enum)]
    pub(super) vla: Option<Backend>,
    /// The robot [default: zenoh when a zenoh option is given, else sim].
    #[arg(long, value_enum)]
    pub(super) robot: Option<Backend>,
    #[command(flatten)]
    pub(super) sim: SimArgs,
    /// How fast the simulated robot (or VLA) runs beside a real peer: `realtime` (actions at
    /// the control rate on the wall clock, as on a robot), a speed-up such as `10x`, or
    /// `virtual` (at once). A run on the simulator alone always runs on virtual time.
    #[arg(long, value_name = "realtime|Nx|virtual", default_value = "realtime")]
    pub(super) sim_pace: Pace,
    #[command(flatten)]
    pub(super) peers: PeerArgs,
    /// What the run's time is beside a robot driver: `wall`, the wall clock (as on a robot), or
    /// `steps`, the rows the robot executed, one control period (1/--record-fps) each: for a
    /// simulated robot behind a driver that steps its physics when asked (the MuJoCo ALOHA
    /// one), so that the run repeats. The requests to the peers then go one at a
    /// time, in the order they are made, and take no time; timeouts and budgets count simulated
    /// time; an arm of a parallel region going home holds the other still. Needs `--robot
    /// zenoh`. A pipelined stage's reply then comes before its next row, so it asks at every row.
    #[arg(long, value_enum, value_name = "wall|steps", default_value = "wall")]
    pub(super) clock: RunClock,
    /// `budget`: every stage completes on a time budget, whatever `p` says (the naive
    /// chaining of a VLA without a completion head): its `completion.budget_s`, else its
    /// timeout; `budget=S`: S seconds for every stage.
    #[arg(long, value_name = "budget[=S]")]
    pub(super) completion: Option<CompletionArg>,
    /// Record every executed step as a LeRobot dataset (v3.0) in this directory.
    #[arg(long, value_name = "DIR")]
    pub(super) record: Option<PathBuf>,
    /// The robot's control rate: one executed row per 1/HZ seconds.
    #[arg(long, value_name = "HZ", default_value_t = 50.0)]
    pub(super) record_fps: f64,
    /// Record every Nth executed row (the dataset's frame rate is then --record-fps / N): for a
    /// robot whose cameras cannot render at the control rate.
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub(super) record_every: u32,
    /// What one recorded episode is: a stage `attempt`, its prompt the task (for fine-tuning a
    /// subtask policy, or fitting a detector), or the whole `run`, the task's description its
    /// task and the stage attempts its subtask annotations (for a stage-aware reward model).
    #[arg(
        long,
        value_enum,
        value_name = "attempt|run",
        default_value = "attempt"
    )]
    pub(super) record_episodes: RecordEpisodes,
    #[command(flatten)]
    pub(super) console: ConsoleArgs,
    /// No progress display.
    #[arg(long, short)]
    pub(super) quiet: bool,
}

pub fn run(a: RunArgs) -> u8 {
    let Ok((loaded, mut graph)) = load_and_compile(&a.task, Format::Full) else {
        return EXIT_INVALID;
    };
    if let Some(c) = a.completion {
        graph.complete_on_budget(c.0.map(Duration::from_secs_f64));
    }
    let cfg = match sim_config(&a.sim, &graph) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: {e}");
            return EXIT_INVALID;
        }
    };
    launch(Launch {
        loaded,
        graph,
        cfg,
        pace: a.sim_pace,
        vla: a.vla,
        robot: a.robot,
        peers: a.peers,
        trace: a.trace,
        quiet: a.quiet,
        resume: None,
        replay: None,
        completion: a.completion.map(|c| c.to_string()),
        clock: a.clock,
        control_hz: a.record_fps,
        record: a
            .record
            .map(|d| (d, a.record_fps, a.record_every, a.record_episodes)),
        console: a.console.get(),
    })
}
