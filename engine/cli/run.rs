//! `seqrun run` and `seqrun sim serve`: choosing the VLA and the robot (simulator or zenoh
//! peers), wiring the trace sinks, signals and e-stop, and mapping the outcome to an exit code.

use std::path::PathBuf;
use std::time::Duration;

use clap::ValueEnum;
use tokio::sync::watch;

use super::{
    EXIT_INTERRUPTED, EXIT_INVALID, EXIT_NOT_SUCCESS, EXIT_OK, EXIT_TERMINATED, EXIT_UNREACHABLE,
    Format, load_and_compile, progress, report,
};
use crate::compile::TaskGraph;
use crate::console::Console;
use crate::exec::{Clock, Executor, Robot, RunInfo, RunResult, StopRequest, Vla, WallClock};
use crate::sim::{ImageLayout, Pace, Sim, SimClock, SimConfig, Stall};
use crate::spec::LoadedTask;
use crate::trace::{JsonlFile, Memory, Resumed, RunOutcome, Summary, Tracer};
use crate::transport::openpi::{OpenpiOptions, OpenpiVla};
use crate::transport::peer::{self, EventPublisher, PeerError, PeerOptions, ZenohRobot, ZenohVla};
use crate::transport::serve as sim_serve;

#[derive(Debug, clap::Args)]
pub struct SimArgs {
    /// Simulator seed: the same seed gives the same trace, byte for byte.
    #[arg(long, default_value_t = 0, value_name = "N")]
    seed: u64,
    /// A simulator model of `p` calibrated to a real head: `seqvla-j`, the paper's Table I
    /// (per-stage entropy and KS of SeqVLA-J's `p`).
    #[arg(long, value_name = "NAME")]
    sim_preset: Option<String>,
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
    /// Probability per attempt that the item slips from the gripper (the robot reports a
    /// failure; only a recovery stage puts the item back).
    #[arg(long, value_name = "RATE", default_value_t = 0.0)]
    sim_fail_rate: f64,
    /// Only items under this subtask or group id slip. Repeatable; none: every item.
    #[arg(long, value_name = "ID")]
    sim_fail_on: Vec<String>,
    /// Probability that an item of an any-order group is blocked at the start, for up to
    /// --sim-block-s seconds (prompting it stalls meanwhile).
    #[arg(long, value_name = "RATE", default_value_t = 0.0)]
    sim_block_rate: f64,
    #[arg(long, value_name = "SECONDS", default_value_t = SimConfig::default().block_s)]
    sim_block_s: f64,
    /// Standard deviation of the noise on named outputs.
    #[arg(long, value_name = "SIGMA", default_value_t = SimConfig::default().output_noise)]
    sim_output_noise: f64,
    /// Simulated camera image size.
    #[arg(long, value_name = "HxW", default_value = "224x224", value_parser = crate::sim::parse_image_size)]
    sim_image: (usize, usize),
    /// Simulated camera image layout.
    #[arg(long, value_enum, default_value_t = Layout::Chw)]
    sim_layout: Layout,
    /// The simulated VLA also sends `features` (for a completion head in the engine).
    #[arg(long)]
    sim_features: bool,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum Layout {
    Chw,
    Hwc,
}

#[derive(Debug, clap::Args)]
pub struct PeerArgs {
    /// A zenoh endpoint to connect to, such as tcp/10.0.0.5:7447. Repeatable.
    #[arg(long, value_name = "ENDPOINT")]
    connect: Vec<String>,
    /// A zenoh endpoint to listen on, such as tcp/127.0.0.1:7447. Repeatable.
    #[arg(long, value_name = "ENDPOINT")]
    listen: Vec<String>,
    /// A zenoh JSON5 config file, used as given (TLS, access control, routers).
    #[arg(long, value_name = "FILE")]
    zenoh_config: Option<PathBuf>,
    /// Key-expression prefix of this robot's peers.
    #[arg(long, default_value = "seqrun")]
    prefix: String,
    /// Seconds to wait for the peers before giving up (exit 3).
    #[arg(long, value_name = "SECS", default_value_t = 10.0)]
    connect_timeout: f64,
    /// Seconds to wait for each reply of a peer.
    #[arg(long, value_name = "SECS", default_value_t = 10.0)]
    request_timeout: f64,
    /// With `--vla openpi`: the openpi policy server, such as ws://gpu-box:8000.
    #[arg(long, value_name = "URL")]
    vla_url: Option<String>,
    /// With `--vla openpi`: sent as `Authorization: Api-Key KEY`.
    #[arg(long, value_name = "KEY")]
    vla_api_key: Option<String>,
}

impl PeerArgs {
    fn any(&self) -> bool {
        !self.connect.is_empty() || !self.listen.is_empty() || self.zenoh_config.is_some()
    }

    fn options(&self) -> Result<PeerOptions, String> {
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
        })
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Backend {
    Sim,
    Zenoh,
    /// An openpi policy server over its websocket protocol (`--vla-url`; VLA only).
    Openpi,
}

/// The VLA of a run with peers: over zenoh, or an openpi server.
enum PeerVla {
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
    task: PathBuf,
    /// Where to write the trace [default: runs/TASK-TIME.jsonl].
    #[arg(long, value_name = "PATH")]
    trace: Option<PathBuf>,
    /// The VLA [default: zenoh when a zenoh option is given, else sim].
    #[arg(long, value_enum)]
    vla: Option<Backend>,
    /// The robot [default: zenoh when a zenoh option is given, else sim].
    #[arg(long, value_enum)]
    robot: Option<Backend>,
    #[command(flatten)]
    sim: SimArgs,
    /// How fast the simulated robot (or VLA) runs beside a real peer: `realtime` (actions at
    /// the control rate on the wall clock, as on a robot), a speed-up such as `10x`, or
    /// `virtual` (at once). A run on the simulator alone always runs on virtual time.
    #[arg(long, value_name = "realtime|Nx|virtual", default_value = "realtime")]
    sim_pace: Pace,
    #[command(flatten)]
    peers: PeerArgs,
    /// `budget`: every stage completes on a time budget, whatever `p` says (the naive
    /// chaining of a VLA without a completion head): its `completion.budget_s`, else its
    /// timeout; `budget=S`: S seconds for every stage.
    #[arg(long, value_name = "budget[=S]")]
    completion: Option<CompletionArg>,
    /// Record every executed step as a LeRobot dataset (v3.0) in this directory.
    #[arg(long, value_name = "DIR")]
    record: Option<PathBuf>,
    /// The robot's control rate: one executed row per 1/HZ seconds.
    #[arg(long, value_name = "HZ", default_value_t = 50.0)]
    record_fps: f64,
    /// Record every Nth executed row (the dataset's frame rate is then --record-fps / N): for a
    /// robot whose cameras cannot render at the control rate.
    #[arg(long, value_name = "N", default_value_t = 1)]
    record_every: u32,
    #[command(flatten)]
    console: ConsoleArgs,
    /// No progress display.
    #[arg(long, short)]
    quiet: bool,
}

/// The operator's console of a run.
#[derive(Debug, Clone, clap::Args)]
pub struct ConsoleArgs {
    /// Serve the operator's console (a web page: stages, live p, cameras, the operator's
    /// buttons and the e-stop) at this address, such as 127.0.0.1:8080. A run on the
    /// simulator alone then runs at `--sim-pace`, so that there is time to watch it.
    #[arg(long, value_name = "ADDR")]
    console: Option<std::net::SocketAddr>,
    /// The token the console asks of every request (required off loopback).
    #[arg(long, value_name = "TOKEN", requires = "console")]
    console_token: Option<String>,
}

impl ConsoleArgs {
    fn get(self) -> Option<(std::net::SocketAddr, Option<String>)> {
        self.console.map(|addr| (addr, self.console_token))
    }
}

/// `--completion budget[=S]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CompletionArg(Option<f64>);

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

fn sim_config(a: &SimArgs, graph: &TaskGraph) -> Result<SimConfig, String> {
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

type Heads = crate::signal::Signals;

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

/// Sends SIGINT and SIGTERM as interrupts.
fn watch_signals(tx: watch::Sender<Option<StopRequest>>) {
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
enum Failure {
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
struct Wiring<'a> {
    graph: &'a TaskGraph,
    tracer: Tracer,
    info: RunInfo,
    stop: watch::Receiver<Option<StopRequest>>,
    heads: &'a Heads,
    record: Option<crate::record::Recorder>,
    /// The operator's requests, when a console or `<prefix>/operator` can send them.
    operator: Option<crate::exec::Requests>,
}

/// The robot as the console sees it, if there is one.
fn tap<R: Robot>(console: Option<&Console>, robot: R) -> crate::console::Tap<R> {
    crate::console::Tap::new(robot, console)
}

/// Runs the executor, recording every executed step when a recorder is given.
async fn drive<V: Vla + Send, R: Robot + Send, C: Clock>(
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

async fn drive_with<V: Vla, R: Robot, C: Clock>(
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
struct OpenpiTarget {
    url: String,
    api_key: Option<String>,
}

/// What a run is made of, besides its trace.
struct Plan<'a> {
    backends: (Backend, Backend),
    openpi: OpenpiTarget,
    cfg: SimConfig,
    pace: Pace,
    opts: Option<PeerOptions>,
    /// Stages an earlier run completed (a resumed run).
    done: &'a [String],
    heads: &'a Heads,
    record: Option<crate::record::Recorder>,
    console: Option<(std::net::SocketAddr, Option<String>)>,
}

/// Picks the VLA and the robot and runs the executor over them.
async fn execute(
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
        done,
        heads,
        record,
        console,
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
            sim.world.assume_done(done);
            let result = drive(w, sim.vla, tap(Some(c), sim.robot), sim.clock).await;
            c.drain().await;
            return result;
        }
        let sim = Sim::new(graph, cfg, Some(tracer.clone()));
        sim.world.assume_done(done);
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
    let (publisher, _publishing) = EventPublisher::start(&session, &opts.prefix).await?;
    let tracer = tracer.with(publisher);
    let _estop = peer::watch_estop(&session, &opts.prefix, tx).await?;
    let serving = peer::serve_operator(&session, &opts.prefix, op_handle.clone()).await?;
    let dof = graph.robot.dof;
    let clock = WallClock::default();
    // Beside a real peer, the simulated half keeps the peer's time: the wall clock.
    let sim_clock = SimClock::for_pace(pace, clock.origin());
    let sim = Sim::with_clock(graph, cfg, Some(sim_tracer), sim_clock);
    sim.world.assume_done(done);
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
    let result = match (vla, robot) {
        (None, None) => drive(w, sim.vla, tap(c, sim.robot), sim.clock).await,
        (Some(vla), None) => drive(w, vla, tap(c, sim.robot), clock).await,
        (None, Some(robot)) => {
            drive(w, sim.vla.open_loop(horizon_guess), tap(c, robot), clock).await
        }
        (Some(vla), Some(robot)) => drive(w, vla, tap(c, robot), clock).await,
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

fn describe(b: Backend, opts: Option<&PeerOptions>, what: &str, url: &str) -> String {
    match (b, opts) {
        (Backend::Openpi, _) => format!("{what} an openpi server ({url})"),
        (Backend::Zenoh, Some(o)) => format!("{what} over zenoh (`{}/{what}/…`)", o.prefix),
        _ => format!("{what} on the built-in simulator"),
    }
}

fn runtime(multi: bool) -> std::io::Result<tokio::runtime::Runtime> {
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
        done: Vec::new(),
        completion: a.completion.map(|c| c.to_string()),
        record: a.record.map(|d| (d, a.record_fps, a.record_every)),
        console: a.console.get(),
    })
}

/// Everything a run needs once its task is loaded.
struct Launch {
    loaded: LoadedTask,
    graph: TaskGraph,
    cfg: SimConfig,
    pace: Pace,
    vla: Option<Backend>,
    robot: Option<Backend>,
    peers: PeerArgs,
    trace: Option<PathBuf>,
    quiet: bool,
    resume: Option<Resumed>,
    /// Stages an earlier run completed (a resumed run).
    done: Vec<String>,
    /// `--completion`, as given.
    completion: Option<String>,
    /// `--record DIR` and its frame rate.
    record: Option<(PathBuf, f64, u32)>,
    /// `--console ADDR` and its token.
    console: Option<(std::net::SocketAddr, Option<String>)>,
}

fn launch(a: Launch) -> u8 {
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
    // What `--record` refuses is refused before the trace file exists, so none is left empty.
    if let Some((_, fps, every)) = &a.record {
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
        Some((dir, fps, every)) => {
            // Ground truth labels the frames only when the robot is the simulator's (or the
            // driver's frames carry its own).
            let truth = backends.1 == Backend::Sim;
            match crate::record::Recorder::create(
                dir,
                *fps,
                *every as usize,
                graph.robot.dof,
                graph.robot.name.clone(),
                truth,
            ) {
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
        completion: a.completion.clone(),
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
        done: &a.done,
        heads: &heads,
        record,
        console: a.console.clone(),
    };
    let result = rt.block_on(execute(graph, plan, tracer, info));
    if let Some(p) = &progress {
        p.finish();
    }
    match result {
        Ok(res) => {
            let summary = Summary::from_events(&memory.events());
            print!("{}", report::summary_table(&summary, graph));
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

/// `seqrun resume`: continues a run from the first stage its trace did not complete.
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
    let completed = summary.completed();
    // A recovery's stages are not part of the task's own order: a run may never need them.
    let Some(next) = graph
        .stage_list()
        .find(|s| s.recovers.is_none() && !completed.contains(&s.id.as_str()))
    else {
        println!(
            "{}: every stage completed; nothing to resume",
            a.from.display()
        );
        return EXIT_OK;
    };
    let stage = next.id.clone();
    let done: Vec<String> = graph
        .stage_list()
        .take_while(|s| s.id != stage)
        .filter(|s| s.recovers.is_none())
        .map(|s| s.id.clone())
        .collect();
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
        done,
        loaded,
        graph,
        completion,
        record: None,
        console: a.console.get(),
    })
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
        match runtime(false).map(|rt| rt.block_on(crate::sim::record(&graph, cfg, a.episodes))) {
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
    let rec = match crate::record::Recorder::create(
        dir,
        cfg.control_hz,
        1,
        graph.robot.dof,
        graph.robot.name.clone(),
        true,
    ) {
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

#[derive(Debug, clap::Args)]
pub struct FitArgs {
    /// Training data (safetensors: `features` [N, D], `labels` [N], `episode` [N]; or `labels`
    /// [N, K] with `names`, one of them `p`, for a head with named outputs beside `p`), or a
    /// LeRobot dataset directory (`observation.vla_features`, `subtask.in_progress`; with
    /// `--detector`, the camera images, `observation.state`, `subtask.in_progress` and the tasks;
    /// several datasets may be given, whose episodes are pooled, the last ones held out).
    #[arg(required = true, num_args = 1..)]
    data: Vec<PathBuf>,
    /// Where to write the head (safetensors: `weight` [D], `bias` [1]; with several label
    /// columns `weight` [K, D], `bias` [K] and `names`), or the detector.
    #[arg(short, long, value_name = "PATH")]
    output: PathBuf,
    /// Fit a completion detector over the cameras and the state (DATA is a LeRobot dataset)
    /// instead of a head over the VLA's features.
    #[arg(long)]
    detector: bool,
    /// Passes over the training data [default: 300 for a head, 15 for a detector].
    #[arg(long)]
    epochs: Option<usize>,
    /// [default: 0.5 for a head (gradient descent), 0.002 for a detector (AdamW)]
    #[arg(long)]
    learning_rate: Option<f64>,
    /// Fraction of the episodes held out for evaluation (the last ones).
    #[arg(long, default_value_t = 0.2)]
    holdout: f64,
    /// Detector: the size each camera is downscaled to inside the detector, HEIGHTxWIDTH.
    #[arg(
        long,
        default_value = "24x32",
        value_name = "HxW",
        requires = "detector"
    )]
    image: String,
    /// Detector: a frozen pretrained image encoder instead of the small network, a SigLIP
    /// vision tower as Hugging Face lays a checkpoint out (a directory with `model.safetensors`
    /// and `config.json`, or the safetensors file with `config.json` beside it). Each camera is
    /// resized to the encoder's input; only the layers after it are fitted, and the detector
    /// file keeps its own copy of the encoder.
    #[arg(
        long,
        value_name = "PATH",
        requires = "detector",
        conflicts_with = "image"
    )]
    encoder: Option<PathBuf>,
    /// Detector: a frame counts as done only once its label has said done for this many
    /// seconds of its episode in a row (the first ones are fitted as in progress), so the
    /// detector says done that much later and its errors near the boundary do not make it
    /// early. `PROMPT=SECONDS` sets it for one prompt (repeatable); a bare value for the rest.
    #[arg(long, value_name = "[PROMPT=]SECONDS", requires = "detector", value_parser = parse_settle)]
    settle: Vec<(Option<String>, f64)>,
    /// Detector: only these cameras (repeatable) [default: every camera of the dataset].
    #[arg(long = "camera", value_name = "NAME", requires = "detector")]
    cameras: Vec<String>,
    /// Detector: read the cameras only, not the state (where the state says nothing about the
    /// work, as on the built-in simulator, where the arm only drifts).
    #[arg(long, requires = "detector")]
    no_state: bool,
    /// Detector: frames per minibatch.
    #[arg(long, default_value_t = 64, requires = "detector")]
    batch: usize,
    /// Detector: the seed of the initial weights and of the minibatches' order; the same seed
    /// and data give the same detector.
    #[arg(long, default_value_t = 0, requires = "detector")]
    seed: u64,
}

/// `--settle [PROMPT=]SECONDS`: a prompt may itself hold `=`, so the seconds follow the last.
fn parse_settle(v: &str) -> Result<(Option<String>, f64), String> {
    let (prompt, seconds) = match v.rsplit_once('=') {
        Some((p, s)) => (Some(p.to_owned()), s),
        None => (None, v),
    };
    match seconds.trim().parse::<f64>() {
        Ok(s) if s.is_finite() && s >= 0.0 => Ok((prompt, s)),
        _ => Err(format!(
            "{seconds:?} is not a number of seconds (0 or more); write SECONDS or PROMPT=SECONDS"
        )),
    }
}

/// `seqrun head fit`.
pub fn fit(a: FitArgs) -> u8 {
    use crate::head::fit;
    if !(0.0..1.0).contains(&a.holdout)
        || a.learning_rate.is_some_and(|l| !l.is_finite() || l <= 0.0)
        || a.epochs == Some(0)
        || a.batch == 0
    {
        eprintln!(
            "error: --holdout must be in [0, 1), --learning-rate positive, --epochs and --batch at least 1"
        );
        return EXIT_INVALID;
    }
    if a.detector {
        return fit_detector(&a);
    }
    let [data] = &a.data[..] else {
        eprintln!(
            "error: a head is fitted from one data file or dataset (several datasets: --detector)"
        );
        return EXIT_INVALID;
    };
    // A directory is a LeRobot dataset (`--record`, `sim record --lerobot`).
    let loaded = if data.is_dir() {
        crate::record::read_for_fit(data).map_err(|e| format!("{}: {e}", data.display()))
    } else {
        fit::Data::load(data).map_err(|e| e.to_string())
    };
    let data = match loaded {
        Ok(d) => d,
        Err(e) => {
            eprintln!("error: {e}");
            return EXIT_INVALID;
        }
    };
    let defaults = fit::FitOptions::default();
    let opts = fit::FitOptions {
        epochs: a.epochs.unwrap_or(defaults.epochs),
        learning_rate: a.learning_rate.unwrap_or(defaults.learning_rate),
        holdout: a.holdout,
        ..defaults
    };
    let bar = indicatif::ProgressBar::with_draw_target(
        Some(opts.epochs as u64),
        indicatif::ProgressDrawTarget::stderr(),
    );
    let result = fit::fit(&data, &opts, |epoch, loss| {
        bar.set_position(epoch as u64);
        bar.set_message(format!("loss {loss:.4}"));
    });
    bar.finish_and_clear();
    let (head, report) = match result {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: {e}");
            return EXIT_INVALID;
        }
    };
    if let Err(e) = head.save(&a.output) {
        eprintln!("error: cannot write {}: {e}", a.output.display());
        return EXIT_INVALID;
    }
    let show = |name: &str, rows: usize, eps: usize, m: &fit::Metrics| {
        println!(
            "{name:<9} {rows:>6} rows {eps:>4} episodes  loss {:.4}  accuracy {:.4}  entropy {:.4} bits  KS {:.4}",
            m.loss, m.accuracy, m.entropy_bits, m.ks
        );
    };
    show(
        "train",
        report.train_rows,
        report.train_episodes,
        &report.train,
    );
    match &report.held_out {
        Some(m) => show(
            "held-out",
            report.held_out_rows,
            report.held_out_episodes,
            m,
        ),
        None => println!("held-out  none (too few episodes)"),
    }
    for (name, train, held) in &report.outputs {
        let held = held.map_or("-".to_owned(), |h| format!("{h:.4}"));
        println!("output `{name}`: accuracy {train:.4} train, {held} held-out");
    }
    println!("head written to {}", a.output.display());
    EXIT_OK
}

/// `seqrun head fit DATASET --detector`: reads the dataset's frames, fits, prints the paper's
/// Table I figures per prompt for the training and the held-out episodes, writes the detector.
fn fit_detector(a: &FitArgs) -> u8 {
    use crate::signal::detector::ImageRef;
    use crate::signal::fit::{self, Examples};
    let input = match crate::sim::parse_image_size(&a.image) {
        Ok((h, w)) => [h, w],
        Err(e) => {
            eprintln!("error: --image: {e}");
            return EXIT_INVALID;
        }
    };
    if let Some(d) = a.data.iter().find(|d| !d.is_dir()) {
        eprintln!(
            "error: {}: a detector is fitted from LeRobot dataset directories (`seqrun run ... --record DIR`)",
            d.display()
        );
        return EXIT_INVALID;
    }
    // The first dataset says which cameras and state there are; the others must have them.
    let info = match crate::record::dataset_info(&a.data[0]) {
        Ok(i) => i,
        Err(e) => {
            eprintln!("error: {}: {e}", a.data[0].display());
            return EXIT_INVALID;
        }
    };
    let cameras = if a.cameras.is_empty() {
        info.cameras.clone()
    } else {
        if let Some(c) = a.cameras.iter().find(|c| !info.cameras.contains(c)) {
            eprintln!(
                "error: --camera {c}: the dataset has {}",
                info.cameras.join(", ")
            );
            return EXIT_INVALID;
        }
        a.cameras.clone()
    };
    let state_dim = if a.no_state { 0 } else { info.state_dim };
    let mut ex = match &a.encoder {
        None => Examples::new(input, cameras, state_dim),
        Some(path) => {
            if cameras.is_empty() {
                eprintln!("error: --encoder: the dataset has no camera");
                return EXIT_INVALID;
            }
            match crate::signal::encoder::Encoder::from_checkpoint(path) {
                Ok(enc) => Examples::with_encoder(std::sync::Arc::new(enc), cameras, state_dim),
                Err(e) => {
                    eprintln!("error: --encoder: {e}");
                    return EXIT_INVALID;
                }
            }
        }
    };
    let input = ex.input;
    let reading = indicatif::ProgressBar::new_spinner().with_message("reading frames");
    let mut sources: std::collections::BTreeMap<String, usize> = Default::default();
    for (k, dir) in a.data.iter().enumerate() {
        // Episodes of different datasets stay apart: the later datasets' are held out first.
        let offset = u32::try_from(k)
            .unwrap_or(u32::MAX)
            .saturating_mul(1_000_000);
        let read = crate::record::for_each_frame(dir, |f| {
            let images: Vec<ImageRef<'_>> = f
                .images
                .iter()
                .map(|i| ImageRef {
                    name: &i.camera,
                    shape: &i.shape,
                    data: &i.rgb,
                })
                .collect();
            if ex.len() % 500 == 0 {
                reading.set_message(format!("reading frames: {}", ex.len()));
                reading.tick();
            }
            let state = if a.no_state { &[][..] } else { f.state };
            ex.push(
                offset.saturating_add(f.episode),
                f.task,
                state,
                &images,
                f.in_progress,
            )
            .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidData, e.to_string()))
        });
        match read {
            Ok(info) => {
                for (k, n) in info.label_sources {
                    *sources.entry(k).or_default() += n;
                }
            }
            Err(e) => {
                reading.finish_and_clear();
                eprintln!("error: {}: {e}", dir.display());
                return EXIT_INVALID;
            }
        }
    }
    reading.finish_and_clear();
    let settled = if a.settle.iter().any(|&(_, s)| s > 0.0) {
        if let Some((p, _)) = a
            .settle
            .iter()
            .find(|(p, _)| p.as_ref().is_some_and(|p| !ex.prompts.contains(p)))
        {
            eprintln!(
                "error: --settle names the prompt {:?}, which no frame of the data has (prompts: {:?})",
                p.as_deref().unwrap_or_default(),
                ex.prompts
            );
            return EXIT_INVALID;
        }
        let seconds = |prompt: &str| {
            let named = a.settle.iter().rev().find(|(p, _)| p.as_deref() == Some(prompt));
            let rest = a.settle.iter().rev().find(|(p, _)| p.is_none());
            named.or(rest).map_or(0.0, |&(_, s)| s)
        };
        let frames = |prompt: &str| (seconds(prompt) * info.fps).round() as usize;
        let n = ex.settle(frames);
        let each: Vec<String> = ex
            .prompts
            .iter()
            .map(|p| format!("{:?} {} s ({} frames)", p, seconds(p), frames(p)))
            .collect();
        Some(format!(
            "; settle: the first done frames of each run of them fitted as in progress ({n} frames): {}",
            each.join(", ")
        ))
    } else {
        None
    };
    let sources: Vec<String> = sources.iter().map(|(k, n)| format!("{n} {k}")).collect();
    if let Some(path) = &a.encoder
        && let Some(enc) = ex.encoder()
    {
        let c = enc.config();
        println!(
            "through the frozen SigLIP encoder of {} ({} layers, width {}, {}x{} pixels in patches of {}); only the layers after it are fitted",
            path.display(),
            c.num_hidden_layers,
            c.hidden_size,
            c.image_size,
            c.image_size,
            c.patch_size
        );
    }
    println!(
        "{} frames of {} prompts, cameras {} at {}x{}, {} state values; labels: {}",
        ex.len(),
        ex.prompts.len(),
        if ex.cameras.is_empty() {
            "none".to_owned()
        } else {
            ex.cameras.join(", ")
        },
        input[0],
        input[1],
        ex.state_dim,
        if sources.is_empty() {
            "unknown source".to_owned()
        } else {
            sources.join(", ")
        } + settled.as_deref().unwrap_or("")
    );
    let defaults = fit::FitOptions::default();
    let opts = fit::FitOptions {
        epochs: a.epochs.unwrap_or(defaults.epochs),
        learning_rate: a.learning_rate.unwrap_or(defaults.learning_rate),
        holdout: a.holdout,
        batch: a.batch,
        seed: a.seed,
        ..defaults
    };
    let bar =
        indicatif::ProgressBar::with_draw_target(None, indicatif::ProgressDrawTarget::stderr());
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} epoch {msg} {elapsed}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let started = std::time::Instant::now();
    let result = fit::fit(&ex, &opts, &mut |epoch, batch, batches, loss| {
        let total = (opts.epochs * batches) as u64;
        bar.set_length(total);
        bar.set_position(((epoch - 1) * batches + batch) as u64);
        bar.set_message(format!("{epoch}/{}, loss {loss:.4}", opts.epochs));
    });
    bar.finish_and_clear();
    let (det, report) = match result {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: {e}");
            return EXIT_INVALID;
        }
    };
    if let Err(e) = det.save(&a.output) {
        eprintln!("error: cannot write {}: {e}", a.output.display());
        return EXIT_INVALID;
    }
    let mut table = comfy_table::Table::new();
    table.load_preset(comfy_table::presets::UTF8_FULL_CONDENSED);
    table.set_header([
        "split",
        "prompt",
        "frames",
        "loss",
        "accuracy",
        "entropy (bits)",
        "KS",
    ]);
    let mut rows = |name: &str, split: &fit::Split| {
        let row = |prompt: &str, frames: String, m: &crate::head::fit::Metrics| {
            vec![
                name.to_owned(),
                prompt.to_owned(),
                frames,
                format!("{:.4}", m.loss),
                format!("{:.4}", m.accuracy),
                format!("{:.4}", m.entropy_bits),
                format!("{:.4}", m.ks),
            ]
        };
        for (prompt, m) in report.prompts.iter().zip(&split.per_prompt) {
            if let Some((frames, m)) = m {
                table.add_row(row(prompt, frames.to_string(), m));
            }
        }
        table.add_row(row(
            "overall",
            format!("{} ({} episodes)", split.rows, split.episodes),
            &split.overall,
        ));
    };
    rows("train", &report.train);
    if let Some(h) = &report.held_out {
        rows("held-out", h);
    }
    println!("{table}");
    if report.held_out.is_none() {
        println!("held-out: none (too few episodes)");
    }
    println!(
        "detector written to {} (fitted in {:.1} s, seed {})",
        a.output.display(),
        started.elapsed().as_secs_f64(),
        a.seed
    );
    EXIT_OK
}
