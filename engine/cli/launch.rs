//! Wiring a run once its task is loaded ([`launch`]): the VLA and the robot (simulator, zenoh
//! peers, an openpi server), the trace sinks, signals and the e-stop, the console, recording,
//! and the outcome's exit code. `run`, `resume` and `sim serve` all start here.

use std::path::PathBuf;
use std::time::Duration;

use tokio::sync::watch;

use super::args::*;
use super::{
    EXIT_INTERRUPTED, EXIT_INVALID, EXIT_NOT_SUCCESS, EXIT_OK, EXIT_TERMINATED, EXIT_UNREACHABLE,
    display, progress,
};
use crate::analysis::Summary;
use crate::compile::TaskGraph;
use crate::console::Console;
use crate::exec::{Clock, Executor, Robot, RunInfo, RunResult, StopRequest, Vla, WallClock};
use crate::sim::{Pace, Sim, SimClock, SimConfig, Steps};
use crate::spec::LoadedTask;
use crate::trace::{JsonlFile, Memory, Resumed, RunOutcome, Tracer};
use crate::transport::openpi::{OpenpiOptions, OpenpiVla};
use crate::transport::peer::{self, EventPublisher, PeerError, PeerOptions, ZenohRobot, ZenohVla};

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
