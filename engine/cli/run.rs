//! `seqrun run` and `seqrun sim serve`: choosing the VLA and the robot (simulator or zenoh
//! peers), wiring the trace sinks, signals and e-stop, and mapping the outcome to an exit code.

use std::path::PathBuf;
use std::time::Duration;

use clap::ValueEnum;
use tokio::sync::watch;

use super::{
    EXIT_INTERRUPTED, EXIT_INVALID, EXIT_NOT_SUCCESS, EXIT_OK, EXIT_TERMINATED, EXIT_UNREACHABLE,
    Format, display, load_and_compile, progress,
};
use crate::analysis::Summary;
use crate::compile::TaskGraph;
use crate::console::Console;
use crate::exec::{Clock, Executor, Robot, RunInfo, RunResult, StopRequest, Vla, WallClock};
use crate::sim::{ImageLayout, Pace, Sim, SimClock, SimConfig, Stall, Steps};
use crate::spec::LoadedTask;
use crate::trace::{JsonlFile, Memory, Resumed, RunOutcome, Tracer};
use crate::transport::openpi::{OpenpiOptions, OpenpiVla};
use crate::transport::peer::{self, EventPublisher, PeerError, PeerOptions, ZenohRobot, ZenohVla};

#[derive(Debug, clap::Args)]
pub struct SimArgs {
    /// Simulator seed: the same seed gives the same trace, byte for byte.
    #[arg(long, default_value_t = 0, value_name = "N")]
    pub(super) seed: u64,
    /// A simulator model of `p` calibrated to a real head: `seqvla-j`, the paper's Table I
    /// (per-stage entropy and KS of SeqVLA-J's `p`).
    #[arg(long, value_name = "NAME")]
    pub(super) sim_preset: Option<String>,
    /// Standard deviation of the noise on the simulated p.
    #[arg(long, value_name = "SIGMA", default_value_t = SimConfig::default().noise)]
    pub(super) sim_noise: f64,
    /// Probability per inference of a spurious dip of the simulated p.
    #[arg(long, value_name = "RATE", default_value_t = 0.0)]
    pub(super) sim_dip_rate: f64,
    /// Probability per inference that the simulated VLA does not answer.
    #[arg(long, value_name = "RATE", default_value_t = 0.0)]
    pub(super) sim_fault_rate: f64,
    /// Make a stage stall: STAGE (every attempt) or STAGE:N (its first N attempts). Repeatable.
    #[arg(long, value_name = "STAGE[:N]")]
    pub(super) sim_stall: Vec<Stall>,
    /// Probability per attempt that the item slips from the gripper (the robot reports a
    /// failure; only a recovery stage puts the item back).
    #[arg(long, value_name = "RATE", default_value_t = 0.0)]
    pub(super) sim_fail_rate: f64,
    /// Only items under this subtask or group id slip. Repeatable; none: every item.
    #[arg(long, value_name = "ID")]
    pub(super) sim_fail_on: Vec<String>,
    /// Probability that an item of an any-order group is blocked at the start, for up to
    /// --sim-block-s seconds (prompting it stalls meanwhile).
    #[arg(long, value_name = "RATE", default_value_t = 0.0)]
    pub(super) sim_block_rate: f64,
    #[arg(long, value_name = "SECONDS", default_value_t = SimConfig::default().block_s)]
    pub(super) sim_block_s: f64,
    /// Standard deviation of the noise on named outputs.
    #[arg(long, value_name = "SIGMA", default_value_t = SimConfig::default().output_noise)]
    pub(super) sim_output_noise: f64,
    /// Simulated camera image size.
    #[arg(long, value_name = "HxW", default_value = "224x224", value_parser = crate::sim::parse_image_size)]
    pub(super) sim_image: (usize, usize),
    /// Simulated camera image layout.
    #[arg(long, value_enum, default_value_t = Layout::Chw)]
    pub(super) sim_layout: Layout,
    /// The simulated VLA also sends `features` (for a completion head in the engine).
    #[arg(long)]
    pub(super) sim_features: bool,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub(super) enum Layout {
    Chw,
    Hwc,
}

#[derive(Debug, clap::Args)]
pub struct PeerArgs {
    /// A zenoh endpoint to connect to, such as tcp/10.0.0.5:7447. Repeatable.
    #[arg(long, value_name = "ENDPOINT")]
    pub(super) connect: Vec<String>,
    /// A zenoh endpoint to listen on, such as tcp/127.0.0.1:7447. Repeatable.
    #[arg(long, value_name = "ENDPOINT")]
    pub(super) listen: Vec<String>,
    /// A zenoh JSON5 config file, used as given (TLS, access control, routers).
    #[arg(long, value_name = "FILE")]
    pub(super) zenoh_config: Option<PathBuf>,
    /// Key-expression prefix of this robot's peers.
    #[arg(long, default_value = "seqrun")]
    pub(super) prefix: String,
    /// The session's zenoh mode [default: the config's, else peer]; `client` behind a fleet's
    /// router.
    #[arg(long, value_enum, value_name = "MODE")]
    pub(super) zenoh_mode: Option<crate::transport::peer::Mode>,
    /// Seconds to wait for the peers before giving up (exit 3).
    #[arg(long, value_name = "SECS", default_value_t = 10.0)]
    pub(super) connect_timeout: f64,
    /// Seconds to wait for each reply of a peer.
    #[arg(long, value_name = "SECS", default_value_t = 10.0)]
    pub(super) request_timeout: f64,
    /// With `--vla openpi`: the openpi policy server, such as ws://gpu-box:8000.
    #[arg(long, value_name = "URL")]
    pub(super) vla_url: Option<String>,
    /// With `--vla openpi`: sent as `Authorization: Api-Key KEY`.
    #[arg(long, value_name = "KEY")]
    pub(super) vla_api_key: Option<String>,
}

impl PeerArgs {
    pub(super) fn any(&self) -> bool {
        !self.connect.is_empty()
            || !self.listen.is_empty()
            || self.zenoh_config.is_some()
            || self.zenoh_mode.is_some()
    }

    pub(super) fn options(&self) -> Result<PeerOptions, String> {
        let secs = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 && v < 1e6 {
                Ok(Duration::from_secs_f64(v))
            } else {
                Err(format!("--{name} must be a positive number of seconds"))
            }
        };
        if self.prefix.is_empty() || self.prefix.contains(['*', '$', '#', '?']) {
            return Err(format!(
                "--prefix `{}` is not a valid key-expression prefix",
                self.prefix
            ));
        }
        Ok(PeerOptions {
            connect: self.connect.clone(),
            listen: self.listen.clone(),
            config_file: self.zenoh_config.clone(),
            prefix: self.prefix.trim_end_matches('/').to_owned(),
            connect_timeout: secs("connect-timeout", self.connect_timeout)?,
            request_timeout: secs("request-timeout", self.request_timeout)?,
            mode: self.zenoh_mode,
        })
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub(super) enum Backend {
    Sim,
    Zenoh,
    /// An openpi policy server over its websocket protocol (`--vla-url`; VLA only).
    Openpi,
}

/// The VLA of a run with peers: over zenoh, or an openpi server.
pub(super) enum PeerVla {
    Zenoh(ZenohVla),
    Openpi(Box<OpenpiVla>),
}

impl Vla for PeerVla {
    async fn infer(
        &mut self,
        obs: &crate::exec::Observation,
        prompt: &str,
    ) -> Result<crate::exec::Reply, crate::exec::VlaError> {
        match self {
            PeerVla::Zenoh(v) => v.infer(obs, prompt).await,
            PeerVla::Openpi(v) => v.infer(obs, prompt).await,
        }
    }

    fn another(&self) -> Option<Self> {
        match self {
            PeerVla::Zenoh(v) => v.another().map(PeerVla::Zenoh),
            PeerVla::Openpi(v) => v.another().map(|v| PeerVla::Openpi(Box::new(v))),
        }
    }
}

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

/// The operator's console of a run.
#[derive(Debug, Clone, clap::Args)]
pub struct ConsoleArgs {
    /// Serve the operator's console (a web page: stages, live p, cameras, the operator's
    /// buttons and the e-stop) at this address, such as 127.0.0.1:8080. A run on the
    /// simulator alone then runs at `--sim-pace`, so that there is time to watch it.
    #[arg(long, value_name = "ADDR")]
    pub(super) console: Option<std::net::SocketAddr>,
    /// The token the console asks of every request (required off loopback).
    #[arg(long, value_name = "TOKEN", requires = "console")]
    pub(super) console_token: Option<String>,
}

impl ConsoleArgs {
    pub(super) fn get(self) -> Option<(std::net::SocketAddr, Option<String>)> {
        self.console.map(|addr| (addr, self.console_token))
    }
}

/// `--clock`: what a run's time is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum RunClock {
    /// The wall clock.
    #[default]
    Wall,
    /// The robot's executed rows, each one control period.
    Steps,
}

/// `--completion budget[=S]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CompletionArg(pub(super) Option<f64>);

impl std::str::FromStr for CompletionArg {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.split_once('=') {
            None if s == "budget" => Ok(CompletionArg(None)),
            Some(("budget", v)) => match v.parse::<f64>() {
                Ok(x) if x.is_finite() && x >= 0.001 => Ok(CompletionArg(Some(x))),
                _ => Err(format!(
                    "`{v}`: the budget is a number of seconds, at least 0.001"
                )),
            },
            _ => Err(format!("`{s}`: expected budget or budget=SECONDS")),
        }
    }
}

impl std::fmt::Display for CompletionArg {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.0 {
            None => f.write_str("budget"),
            Some(s) => write!(f, "budget={s}"),
        }
    }
}

pub(super) fn sim_config(a: &SimArgs, graph: &TaskGraph) -> Result<SimConfig, String> {
    for stall in &a.sim_stall {
        if graph.node_by_id(&stall.stage).is_none() {
            let ids: Vec<&str> = graph.stage_list().map(|s| s.id.as_str()).collect();
            return Err(format!(
                "--sim-stall: no stage `{}` (stages: {})",
                stall.stage,
                ids.join(", ")
            ));
        }
    }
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
        features: a.sim_features,
        fail_rate: a.sim_fail_rate,
        fail_on: a.sim_fail_on.clone(),
        block_rate: a.sim_block_rate,
        block_s: a.sim_block_s,
        output_noise: a.sim_output_noise,
        ..SimConfig::default()
    };
    let mut cfg = cfg;
    if let Some(name) = &a.sim_preset {
        cfg.p_models = crate::sim::preset(name)
            .ok_or_else(|| format!("--sim-preset: no preset `{name}` (there is: seqvla-j)"))?;
        cfg.preset = Some(name.clone());
    }
    let rates = [cfg.dip_rate, cfg.fault_rate, cfg.fail_rate, cfg.block_rate];
    if rates.iter().any(|r| !(0.0..=1.0).contains(r))
        || !(cfg.noise >= 0.0 && cfg.output_noise >= 0.0 && cfg.block_s >= 0.0)
    {
        return Err(
            "--sim-noise, --sim-output-noise and --sim-block-s must be ≥ 0; --sim-dip-rate, \
             --sim-fault-rate, --sim-fail-rate and --sim-block-rate in [0, 1]"
                .into(),
        );
    }
    Ok(cfg)
}

pub(super) type Heads = crate::signal::Signals;

pub(super) fn default_trace_path(task: &str) -> PathBuf {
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

/// Sends SIGINT and SIGTERM as interrupts.
pub(super) fn watch_signals(tx: watch::Sender<Option<StopRequest>>) {
    tokio::spawn(async move {
        #[cfg(unix)]
        {
            use tokio::signal::unix::{SignalKind, signal};
            let (Ok(mut int), Ok(mut term)) = (
                signal(SignalKind::interrupt()),
                signal(SignalKind::terminate()),
            ) else {
                return;
            };
            let name = tokio::select! {
                _ = int.recv() => "SIGINT",
                _ = term.recv() => "SIGTERM",
            };
            let _ = tx.send(Some(StopRequest::Interrupt(name.into())));
        }
        #[cfg(not(unix))]
        if tokio::signal::ctrl_c().await.is_ok() {
            let _ = tx.send(Some(StopRequest::Interrupt("SIGINT".into())));
        }
    });
}

/// What the run failed on before or outside the executor.
pub(super) enum Failure {
    Unreachable(String),
    Invalid(String),
    Other(String),
}

impl From<PeerError> for Failure {
    fn from(e: PeerError) -> Self {
        match e {
            PeerError::Config(m) => Failure::Invalid(m),
            e @ (PeerError::Open { .. } | PeerError::NoPeer { .. }) => {
                Failure::Unreachable(e.to_string())
            }
            e @ PeerError::Zenoh(_) => Failure::Other(e.to_string()),
        }
    }
}

/// What every executor of a run is wired to, whichever VLA and robot it drives.
pub(super) struct Wiring<'a> {
    pub(super) graph: &'a TaskGraph,
    pub(super) tracer: Tracer,
    pub(super) info: RunInfo,
    pub(super) stop: watch::Receiver<Option<StopRequest>>,
    pub(super) heads: &'a Heads,
    pub(super) record: Option<crate::dataset::Recorder>,
    /// The operator's requests, when a console or `<prefix>/operator` can send them.
    pub(super) operator: Option<crate::exec::Requests>,
}

/// The robot as the console sees it, if there is one.
pub(super) fn tap<R: Robot>(console: Option<&Console>, robot: R) -> crate::console::Tap<R> {
    crate::console::Tap::new(robot, console)
}

/// Runs the executor, recording every executed step when a recorder is given.
pub(super) async fn drive<V: Vla + Send, R: Robot + Send, C: Clock>(
    w: Wiring<'_>,
    vla: V,
    robot: R,
    clock: C,
) -> Result<RunResult, Failure> {
    match w.record.clone() {
        Some(rec) => drive_with(w, rec.vla(vla), rec.robot(robot), clock).await,
        None => drive_with(w, vla, robot, clock).await,
    }
}

pub(super) async fn drive_with<V: Vla, R: Robot, C: Clock>(
    w: Wiring<'_>,
    vla: V,
    robot: R,
    clock: C,
) -> Result<RunResult, Failure> {
    let mut ex = Executor::new(w.graph, vla, robot, clock, w.tracer)
        .with_stop(w.stop)
        .with_signals(w.heads.clone());
    if let Some(op) = w.operator {
        ex = ex.with_operator(op);
    }
    ex.run(w.info)
        .await
        .map_err(|e| Failure::Other(format!("{e}; the robot was stopped and sent home")))
}

/// The openpi server of `--vla openpi`.
#[derive(Debug, Clone, Default)]
pub(super) struct OpenpiTarget {
    pub(super) url: String,
    pub(super) api_key: Option<String>,
}

/// What a run is made of, besides its trace.
pub(super) struct Plan<'a> {
    pub(super) backends: (Backend, Backend),
    pub(super) openpi: OpenpiTarget,
    pub(super) cfg: SimConfig,
    pub(super) pace: Pace,
    pub(super) opts: Option<PeerOptions>,
    /// Stages an earlier run completed (a resumed run).
    /// The earlier run (a resumed run).
    pub(super) resumed: Option<&'a crate::exec::Replay>,
    pub(super) heads: &'a Heads,
    pub(super) record: Option<crate::dataset::Recorder>,
    pub(super) console: Option<(std::net::SocketAddr, Option<String>)>,
    /// `--clock steps`: the control period each executed row moves the run's virtual time by.
    pub(super) steps: Option<Duration>,
}

/// Picks the VLA and the robot and runs the executor over them.
pub(super) async fn execute(
    graph: &TaskGraph,
    plan: Plan<'_>,
    tracer: Tracer,
    mut info: RunInfo,
) -> Result<RunResult, Failure> {
    let Plan {
        backends,
        openpi,
        cfg,
        pace,
        opts,
        resumed,
        heads,
        record,
        console,
        steps,
    } = plan;
    let (tx, rx) = watch::channel(None);
    watch_signals(tx.clone());
    // Operator requests come from the console and from `<prefix>/operator`.
    let (op_handle, op_requests) = crate::exec::operator::channel();
    let operator = (console.is_some() || opts.is_some()).then_some(op_requests);
    let console = match console {
        None => None,
        Some((addr, token)) => {
            match Console::start(addr, token, graph, op_handle.clone(), tx.clone()).await {
                Ok(c) => {
                    println!("console: http://{}/", c.addr);
                    Some(c)
                }
                Err(e) => {
                    let m = e.to_string();
                    let _ = crate::exec::record_unstarted(graph, &tracer, info, &m);
                    return Err(Failure::Invalid(m));
                }
            }
        }
    };
    let tracer = match &console {
        Some(c) => tracer.with(c.sink()),
        None => tracer,
    };
    let needs_sim = backends.0 == Backend::Sim || backends.1 == Backend::Sim;
    if needs_sim {
        info.seed = Some(cfg.seed);
        info.sim = Some(serde_json::to_value(&cfg).expect("the config is JSON"));
    }
    let horizon_guess = graph
        .stage_list()
        .map(|s| s.actions_per_chunk)
        .max()
        .unwrap_or(25) as u32;
    let Some(opts) = opts else {
        let w = Wiring {
            graph,
            tracer: tracer.clone(),
            info,
            stop: rx,
            heads,
            record,
            operator,
        };
        if let Some(c) = &console {
            // Watched, the simulator keeps the wall clock's time (at its pace).
            let clock = SimClock::for_pace(pace, WallClock::default().origin());
            let sim = Sim::with_clock(graph, cfg, Some(tracer), clock);
            if let Some(r) = resumed {
                sim.world.resume(r);
            }
            let result = drive(w, sim.vla, tap(Some(c), sim.robot), sim.clock).await;
            c.drain().await;
            return result;
        }
        let sim = match resumed {
            Some(r) => Sim::resumed(graph, cfg, Some(tracer.clone()), r).await,
            None => Sim::new(graph, cfg, Some(tracer.clone())),
        };
        return drive(w, sim.vla, sim.robot, sim.clock).await;
    };
    // A run that cannot reach its peers still leaves a complete trace.
    let unreachable = |e: PeerError, tracer: &Tracer, info: RunInfo| {
        let f = Failure::from(e);
        if let Failure::Unreachable(m) = &f {
            let _ =
                crate::exec::record_unstarted(graph, tracer, info, &format!("unreachable: {m}"));
        }
        f
    };
    if let Some(serde_json::Value::Object(m)) = info.sim.as_mut() {
        // Beside a real peer the simulated half's pace says what its times mean.
        m.insert("pace".into(), pace.to_string().into());
    }
    let session = match peer::open(&opts).await {
        Ok(s) => s,
        Err(e) => return Err(unreachable(e, &tracer, info)),
    };
    let sim_tracer = tracer.clone();
    let console_url = console.as_ref().map(|c| format!("http://{}/", c.addr));
    let (publisher, _publishing) =
        EventPublisher::start(&session, &opts.prefix, console_url).await?;
    if let Some(c) = &console {
        // The fleet this engine is part of: its prefix's parent (`lab` for `lab/r1`).
        let fleet_prefix = opts.fleet_prefix();
        let wait = std::time::Duration::from_millis(500);
        match crate::transport::fleet::Fleet::watch(&session, &fleet_prefix, wait).await {
            Ok(f) => c.watch_fleet(&fleet_prefix, f),
            Err(e) => eprintln!("warning: the console has no fleet page: {e}"),
        }
    }
    let tracer = tracer.with(publisher);
    let _estop = peer::watch_estop(&session, &opts.prefix, tx).await?;
    let serving = peer::serve_operator(&session, &opts.prefix, op_handle.clone()).await?;
    let dof = graph.robot.dof;
    let clock = WallClock::default();
    // Beside a real peer, the simulated half keeps the peer's time: the wall clock.
    let sim_clock = SimClock::for_pace(pace, clock.origin());
    let sim = Sim::with_clock(graph, cfg, Some(sim_tracer), sim_clock);
    if let Some(r) = resumed {
        sim.world.resume(r);
    }
    let vla = match backends.0 {
        Backend::Zenoh => {
            match ZenohVla::connect(&session, &opts, dof, tracer.clone(), clock.clone()).await {
                Ok(v) => Some(PeerVla::Zenoh(v)),
                Err(e) => return Err(unreachable(e, &tracer, info)),
            }
        }
        Backend::Openpi => {
            let o = OpenpiOptions {
                url: openpi.url.clone(),
                api_key: openpi.api_key.clone(),
                connect_timeout: opts.connect_timeout,
                client: opts.prefix.clone(),
            };
            match OpenpiVla::connect(o, dof).await {
                Ok(v) => {
                    info.vla_metadata = Some(v.metadata.clone());
                    Some(PeerVla::Openpi(Box::new(v)))
                }
                Err(e) => {
                    let m = e.to_string();
                    let _ = crate::exec::record_unstarted(
                        graph,
                        &tracer,
                        info,
                        &format!("unreachable: {m}"),
                    );
                    return Err(Failure::Unreachable(m));
                }
            }
        }
        Backend::Sim => None,
    };
    let robot = match backends.1 {
        Backend::Zenoh => match ZenohRobot::connect(&session, &opts, tracer.clone()).await {
            Ok(r) => Some(r),
            Err(e) => return Err(unreachable(e, &tracer, info)),
        },
        // Refused when the arguments were read.
        Backend::Sim | Backend::Openpi => None,
    };
    let w = Wiring {
        graph,
        tracer,
        info,
        stop: rx,
        heads,
        record,
        operator,
    };
    let c = console.as_ref();
    let result = match (vla, robot, steps) {
        // On virtual time: every request holds it, every executed row moves it (sim::Stepped).
        (vla, Some(robot), Some(period)) => {
            let time = SimClock::default();
            let steps = Steps::new(time.clone(), period);
            let robot = tap(c, steps.wrap(robot));
            match vla {
                Some(vla) => drive(w, steps.wrap(vla), robot, time).await,
                None => drive(w, steps.wrap(sim.vla.open_loop(horizon_guess)), robot, time).await,
            }
        }
        (None, None, _) => drive(w, sim.vla, tap(c, sim.robot), sim.clock).await,
        (Some(vla), None, _) => drive(w, vla, tap(c, sim.robot), clock).await,
        (None, Some(robot), None) => {
            drive(w, sim.vla.open_loop(horizon_guess), tap(c, robot), clock).await
        }
        (Some(vla), Some(robot), None) => drive(w, vla, tap(c, robot), clock).await,
    };
    serving.close().await;
    if let Some(c) = &console {
        c.drain().await;
    }
    // Let the last live events go out before the session closes.
    tokio::time::sleep(Duration::from_millis(50)).await;
    let _ = session.close().await;
    result
}

pub(super) fn describe(b: Backend, opts: Option<&PeerOptions>, what: &str, url: &str) -> String {
    match (b, opts) {
        (Backend::Openpi, _) => format!("{what} an openpi server ({url})"),
        (Backend::Zenoh, Some(o)) => format!("{what} over zenoh (`{}/{what}/…`)", o.prefix),
        _ => format!("{what} on the built-in simulator"),
    }
}

pub(super) fn runtime(multi: bool) -> std::io::Result<tokio::runtime::Runtime> {
    if multi {
        // zenoh needs a multi-threaded runtime.
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
    } else {
        tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
    }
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

/// What one recorded episode is (`--record-episodes`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RecordEpisodes {
    Attempt,
    Run,
}

/// Everything a run needs once its task is loaded.
pub(super) struct Launch {
    pub(super) loaded: LoadedTask,
    pub(super) graph: TaskGraph,
    pub(super) cfg: SimConfig,
    pub(super) pace: Pace,
    pub(super) vla: Option<Backend>,
    pub(super) robot: Option<Backend>,
    pub(super) peers: PeerArgs,
    pub(super) trace: Option<PathBuf>,
    pub(super) quiet: bool,
    pub(super) resume: Option<Resumed>,
    /// The earlier run's decisions (a resumed run).
    pub(super) replay: Option<crate::exec::Replay>,
    /// `--completion`, as given.
    pub(super) completion: Option<String>,
    /// `--clock`.
    pub(super) clock: RunClock,
    /// The robot's control rate (`--record-fps`): on `--clock steps`, a row's time.
    pub(super) control_hz: f64,
    /// `--record DIR`, its frame rate, which rows, and what an episode is.
    pub(super) record: Option<(PathBuf, f64, u32, RecordEpisodes)>,
    /// `--console ADDR` and its token.
    pub(super) console: Option<(std::net::SocketAddr, Option<String>)>,
}

pub(super) fn launch(a: Launch) -> u8 {
    let Launch {
        loaded, graph, cfg, ..
    } = &a;
    let (loaded, graph, cfg) = (loaded, graph, cfg.clone());
    let heads = match crate::signal::by_stage(loaded, graph) {
        Ok(h) => h,
        Err(errs) => {
            super::print_errors(&errs, super::Format::Full);
            return EXIT_INVALID;
        }
    };
    let network = a.peers.any();
    let default = if network {
        Backend::Zenoh
    } else {
        Backend::Sim
    };
    let backends = (a.vla.unwrap_or(default), a.robot.unwrap_or(default));
    let openpi = OpenpiTarget {
        url: a.peers.vla_url.clone().unwrap_or_default(),
        api_key: a.peers.vla_api_key.clone(),
    };
    if backends.1 == Backend::Openpi {
        eprintln!("error: --robot openpi: openpi serves policies; the robot is sim or zenoh");
        return EXIT_INVALID;
    }
    if (backends.0 == Backend::Openpi) != a.peers.vla_url.is_some() {
        eprintln!("error: --vla openpi and --vla-url URL go together");
        return EXIT_INVALID;
    }
    let opts = if backends == (Backend::Sim, Backend::Sim) && !network {
        None
    } else {
        match a.peers.options() {
            Ok(o) => Some(o),
            Err(e) => {
                eprintln!("error: {e}");
                return EXIT_INVALID;
            }
        }
    };
    if let Some((addr, None)) = &a.console {
        if !addr.ip().is_loopback() {
            eprintln!("error: {}", crate::console::ConsoleError::NeedsToken(*addr));
            return EXIT_INVALID;
        }
    }
    if a.clock == RunClock::Steps && !(a.control_hz.is_finite() && a.control_hz > 0.0) {
        eprintln!("error: --record-fps must be a positive number");
        return EXIT_INVALID;
    }
    if a.clock == RunClock::Steps && backends.1 != Backend::Zenoh {
        eprintln!(
            "error: --clock steps counts the rows a robot driver executed: it needs --robot zenoh"
        );
        return EXIT_INVALID;
    }
    // What `--record` refuses is refused before the trace file exists, so none is left empty.
    if let Some((_, fps, every, _)) = &a.record {
        if !(fps.is_finite() && *fps > 0.0) || *every == 0 {
            eprintln!(
                "error: --record-fps must be a positive number and --record-every at least 1"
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
    let head = format!(
        "seqrun {}: running `{}` ({} stages)",
        env!("CARGO_PKG_VERSION"),
        loaded.task.task,
        graph.stages.len()
    );
    if backends == (Backend::Sim, Backend::Sim) {
        println!(
            "{head} on the built-in simulator (no VLA endpoint configured), seed {}",
            cfg.seed
        );
    } else {
        println!(
            "{head}: {}, {}",
            describe(backends.0, opts.as_ref(), "vla", &openpi.url),
            describe(backends.1, opts.as_ref(), "robot", &openpi.url)
        );
    }
    println!("trace: {}", trace_path.display());
    let record = match &a.record {
        None => None,
        Some((dir, fps, every, episodes)) => {
            // Ground truth labels the frames only when the robot is the simulator's (or the
            // driver's frames carry its own).
            let truth = backends.1 == Backend::Sim;
            match crate::dataset::Recorder::create(
                dir,
                *fps,
                *every as usize,
                graph.robot.dof,
                graph.robot.name.clone(),
                truth,
            )
            .map(|r| r.with_state_names(&graph.robot.state_names))
            {
                Ok(r) if *episodes == RecordEpisodes::Run => {
                    let task = loaded.task.description.clone();
                    Some(r.per_run(task.unwrap_or_else(|| graph.task.clone())))
                }
                Ok(r) => Some(r),
                Err(e) => {
                    let m = format!("cannot record into {}: {e}", dir.display());
                    eprintln!("error: {m}");
                    // The trace says why the run never started.
                    let info = RunInfo {
                        file: loaded.path.clone(),
                        file_hash: loaded.hash.clone(),
                        ..RunInfo::default()
                    };
                    let _ =
                        crate::exec::record_unstarted(graph, &Tracer::new().with(file), info, &m);
                    return EXIT_INVALID;
                }
            }
        }
    };
    let memory = Memory::default();
    let mut tracer = Tracer::new().with(file).with(memory.clone());
    if let Some(r) = &record {
        tracer = tracer.with(r.clone());
        println!(
            "recording: {} (LeRobot v3.0)",
            a.record
                .as_ref()
                .map_or(String::new(), |r| r.0.display().to_string())
        );
    }
    let progress = (!a.quiet).then(|| progress::Progress::new(graph.stages.len()));
    if let Some(p) = &progress {
        tracer = tracer.with(p.clone());
    }
    let info = RunInfo {
        file: loaded.path.clone(),
        file_hash: loaded.hash.clone(),
        vla: match backends.0 {
            Backend::Openpi => format!("openpi {}", openpi.url),
            b => format!("{b:?}").to_lowercase(),
        },
        robot: format!("{:?}", backends.1).to_lowercase(),
        resume: a.resume.clone(),
        replay: a.replay.clone(),
        completion: a.completion.clone(),
        clock: (a.clock == RunClock::Steps).then(|| "steps".to_string()),
        ..RunInfo::default()
    };
    let rt = match runtime(opts.is_some()) {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("error: cannot start the async runtime: {e}");
            return EXIT_NOT_SUCCESS;
        }
    };
    let plan = Plan {
        backends,
        openpi,
        cfg,
        pace: a.pace,
        opts,
        resumed: a.replay.as_ref(),
        heads: &heads,
        record,
        console: a.console.clone(),
        // Checked above: a positive number.
        steps: (a.clock == RunClock::Steps).then(|| Duration::from_secs_f64(1.0 / a.control_hz)),
    };
    let result = rt.block_on(execute(graph, plan, tracer, info));
    if let Some(p) = &progress {
        p.finish();
    }
    match result {
        Ok(res) => {
            let summary = Summary::from_events(&memory.events());
            print!("{}", display::summary_table(&summary, graph));
            match res.outcome {
                RunOutcome::Success => EXIT_OK,
                RunOutcome::Interrupted if res.reason.as_deref() == Some("SIGTERM") => {
                    EXIT_TERMINATED
                }
                RunOutcome::Interrupted => EXIT_INTERRUPTED,
                RunOutcome::Aborted | RunOutcome::Failed => EXIT_NOT_SUCCESS,
            }
        }
        Err(Failure::Unreachable(m)) => {
            eprintln!("error: {m}");
            EXIT_UNREACHABLE
        }
        Err(Failure::Invalid(m)) => {
            eprintln!("error: {m}");
            EXIT_INVALID
        }
        Err(Failure::Other(m)) => {
            eprintln!("error: {m}");
            EXIT_NOT_SUCCESS
        }
    }
}
