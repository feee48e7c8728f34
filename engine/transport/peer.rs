//! zenoh adapters: the VLA and the robot behind the executor's traits, the live event stream
//! and the e-stop.
//!
//! Key expressions, under a prefix (default `seqrun`):
//!
//! | key | who declares it | request → reply |
//! |---|---|---|
//! | `<prefix>/vla/infer` | VLA server (queryable) | observation with `prompt` → `{actions, p, ...}` |
//! | `<prefix>/robot/observe` | robot driver (queryable) | empty → `{state, images}` |
//! | `<prefix>/robot/execute` | robot driver (queryable) | `{actions: f32[N, dof]}` → `{ok: true}` once executed |
//! | `<prefix>/robot/stop` | robot driver (queryable) | `{}` → `{ok: true}` once stopped |
//! | `<prefix>/robot/home` | robot driver (queryable) | `{pose: f32[dof]}` → `{ok: true}` once home |
//! | `<prefix>/events` | engine (publisher) | every trace line, JSON |
//! | `<prefix>/status` | engine (queryable) | empty → the run at a glance ([`StatusReply`], JSON) |
//! | `<prefix>/estop` | anyone (put) | the engine stops at once, no home |
//! | `<prefix>/operator` | engine (queryable) | `{action, target?, branch?, stage?, who?}` → the [`Ack`](crate::exec::operator::Ack), JSON (`reply_err` when refused) |
//!
//! A peer answers an error with `reply_err({"error": str, "kind": str})`.
//!
//! Invariants: no session is ever opened from `zenoh::Config::default()`: multicast scouting
//! is off and the session listens only on the endpoints it is given; opening and the wait for
//! the peers' queryables are bounded by the connect timeout; every request is bounded by the
//! request timeout, and a late reply to an earlier request is never seen (each request has its
//! own reply channel).

use std::path::PathBuf;
use std::time::Duration;

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use bytes::Bytes;
use tokio::sync::{mpsc, watch};
use zenoh::Session;
use zenoh::handlers::FifoChannelHandler;
use zenoh::query::Querier;

use super::wire;
use crate::exec::{
    Clock, Frame, Observation, Recording, Reply, Robot, RobotError, StopRequest, Vla, VlaError,
    WallClock,
};
use crate::trace::{Event, RunStatus, TraceSink, Tracer, ms};

/// An observation as a zenoh payload: the message's own bytes, with the large camera images
/// appended as the observation's buffers rather than copied into one (zenoh copies each into
/// its batches anyway).
pub fn observation_payload(obs: &Observation, prompt: Option<&str>) -> zenoh::bytes::ZBytes {
    let mut w = zenoh::bytes::ZBytes::writer();
    for piece in wire::observation_pieces(obs, prompt) {
        match piece {
            wire::Piece::Written(v) => w.append(v.into()),
            wire::Piece::Shared(b) => w.append(b.into()),
        }
    }
    w.finish()
}

/// How to reach the peers.
#[derive(Debug, Clone)]
pub struct PeerOptions {
    pub connect: Vec<String>,
    pub listen: Vec<String>,
    /// A zenoh JSON5 config, used as given (TLS, access control, routers); `connect` and
    /// `listen` are added to it when set.
    pub config_file: Option<PathBuf>,
    pub prefix: String,
    pub connect_timeout: Duration,
    pub request_timeout: Duration,
    /// The session's zenoh mode, over what the config says (default: a peer).
    pub mode: Option<Mode>,
}

/// A session's zenoh mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Mode {
    /// Connects to peers and routers, and they to it where it listens; two peers that do not
    /// reach each other directly exchange nothing.
    Peer,
    /// Reaches everything through the one peer or router it connects to: the mode for a
    /// fleet's engines, drivers and tools behind a router.
    Client,
}

impl Mode {
    fn as_str(self) -> &'static str {
        match self {
            Mode::Peer => "peer",
            Mode::Client => "client",
        }
    }
}

impl Default for PeerOptions {
    fn default() -> Self {
        PeerOptions {
            connect: Vec::new(),
            listen: Vec::new(),
            config_file: None,
            prefix: "seqrun".into(),
            connect_timeout: Duration::from_secs(10),
            request_timeout: Duration::from_secs(10),
            mode: None,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PeerError {
    #[error("invalid zenoh configuration: {0}")]
    Config(String),
    #[error("cannot open a zenoh session (connect to {endpoints}): {message}")]
    Open { endpoints: String, message: String },
    #[error("no {what} answers on `{key}` after {secs:.1} s (connected peers: {peers})")]
    NoPeer {
        what: String,
        key: String,
        secs: f64,
        peers: String,
    },
    #[error("zenoh: {0}")]
    Zenoh(String),
}

fn json_list(items: &[String]) -> String {
    serde_json::to_string(items).expect("strings are JSON")
}

/// The session configuration: the file as given, or a peer that listens only where told, with
/// multicast scouting off; connecting fails after the connect timeout.
pub fn config(opts: &PeerOptions) -> Result<zenoh::Config, PeerError> {
    let cfg_err = |e: zenoh::Error| PeerError::Config(e.to_string());
    let mut cfg = match &opts.config_file {
        Some(path) => zenoh::Config::from_file(path)
            .map_err(|e| PeerError::Config(format!("{}: {e}", path.display())))?,
        None => {
            let text = format!(
                r#"{{
                    mode: "peer",
                    listen: {{ endpoints: [] }},
                    connect: {{ endpoints: [], timeout_ms: {}, exit_on_failure: true }},
                    scouting: {{ multicast: {{ enabled: false }} }},
                    transport: {{
                        link: {{
                            tx: {{ queue: {{ size: {{ data: 16 }} }} }},
                            rx: {{ buffer_size: 4194304 }},
                        }},
                    }},
                }}"#,
                opts.connect_timeout.as_millis()
            );
            zenoh::Config::from_json5(&text).map_err(cfg_err)?
        }
    };
    if let Some(mode) = opts.mode {
        cfg.insert_json5("mode", &format!("{:?}", mode.as_str()))
            .map_err(cfg_err)?;
    }
    if !opts.connect.is_empty() {
        cfg.insert_json5("connect/endpoints", &json_list(&opts.connect))
            .map_err(cfg_err)?;
    }
    if !opts.listen.is_empty() {
        cfg.insert_json5("listen/endpoints", &json_list(&opts.listen))
            .map_err(cfg_err)?;
    }
    Ok(cfg)
}

impl PeerOptions {
    /// The prefix of the fleet this engine belongs to: its own prefix's parent (`lab` for
    /// `lab/r1`), or its prefix when it has one part.
    pub fn fleet_prefix(&self) -> String {
        let own = self.prefix.trim_end_matches('/');
        own.rsplit_once('/')
            .map_or(own, |(parent, _)| parent)
            .to_owned()
    }
}

/// A zenoh router's configuration (`seqrun router`): the file as given (access control,
/// TLS) in router mode, or a router that listens only on `listen`, with multicast scouting off.
pub fn router_config(
    listen: &[String],
    config_file: Option<&std::path::Path>,
) -> Result<zenoh::Config, PeerError> {
    let cfg_err = |e: zenoh::Error| PeerError::Config(e.to_string());
    let mut cfg = match config_file {
        Some(path) => zenoh::Config::from_file(path)
            .map_err(|e| PeerError::Config(format!("{}: {e}", path.display())))?,
        None => zenoh::Config::from_json5(
            r#"{ mode: "router", listen: { endpoints: [] }, scouting: { multicast: { enabled: false } } }"#,
        )
        .map_err(cfg_err)?,
    };
    cfg.insert_json5("mode", r#""router""#).map_err(cfg_err)?;
    if !listen.is_empty() {
        cfg.insert_json5("listen/endpoints", &json_list(listen))
            .map_err(cfg_err)?;
    }
    Ok(cfg)
}

pub async fn open(opts: &PeerOptions) -> Result<Session, PeerError> {
    let cfg = config(opts)?;
    let endpoints = if opts.connect.is_empty() {
        "the configured endpoints".to_owned()
    } else {
        opts.connect.join(", ")
    };
    // zenoh bounds the connection by `connect/timeout_ms`; this bounds everything else.
    let limit = opts.connect_timeout + Duration::from_secs(2);
    match tokio::time::timeout(limit, zenoh::open(cfg)).await {
        Ok(Ok(s)) => Ok(s),
        Ok(Err(e)) => Err(PeerError::Open {
            endpoints,
            message: e.to_string(),
        }),
        Err(_) => Err(PeerError::Open {
            endpoints,
            message: format!("timed out after {:.1} s", limit.as_secs_f64()),
        }),
    }
}

/// `<prefix>/<suffix>`.
pub fn key(prefix: &str, suffix: &str) -> String {
    format!("{}/{suffix}", prefix.trim_end_matches('/'))
}

async fn querier(
    session: &Session,
    key: String,
    timeout: Duration,
) -> Result<Querier<'static>, PeerError> {
    session
        .declare_querier(key)
        .timeout(timeout)
        .await
        .map_err(|e| PeerError::Zenoh(e.to_string()))
}

/// The VLA's querier: every server declaring the key is asked, and the first good answer is
/// taken as it comes. With zenoh's defaults a query goes to one of several servers on a key
/// (its choice), so a hung one would time out every request routed to it; and replies would
/// be held until every server asked had answered.
async fn vla_querier(
    session: &Session,
    key: String,
    timeout: Duration,
) -> Result<Querier<'static>, PeerError> {
    session
        .declare_querier(key)
        .timeout(timeout)
        .target(zenoh::query::QueryTarget::All)
        .consolidation(zenoh::query::ConsolidationMode::None)
        .congestion_control(zenoh::qos::CongestionControl::Drop)
        .await
        .map_err(|e| PeerError::Zenoh(e.to_string()))
}

/// Waits until some queryable matches the querier, up to `deadline`.
async fn wait_for(
    session: &Session,
    q: &Querier<'static>,
    what: &str,
    deadline: tokio::time::Instant,
    timeout: Duration,
) -> Result<(), PeerError> {
    loop {
        let matching = q
            .matching_status()
            .await
            .map(|s| s.matching())
            .unwrap_or(false);
        if matching {
            return Ok(());
        }
        if tokio::time::Instant::now() >= deadline {
            let peers: Vec<String> = session
                .info()
                .peers_zid()
                .await
                .map(|z| z.to_string())
                .collect();
            return Err(PeerError::NoPeer {
                what: what.into(),
                key: q.key_expr().to_string(),
                secs: timeout.as_secs_f64(),
                peers: if peers.is_empty() {
                    "none".into()
                } else {
                    peers.join(", ")
                },
            });
        }
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
}

enum Answer {
    Ok(Bytes),
    Err(Bytes),
}

/// One request, one reply: the first reply, or `None` when none came in time.
async fn ask(q: &Querier<'static>, payload: Vec<u8>) -> Result<Option<Answer>, String> {
    let replies = q.get().payload(payload).await.map_err(|e| e.to_string())?;
    match replies.recv_async().await {
        Ok(reply) => Ok(Some(match reply.result() {
            Ok(sample) => Answer::Ok(Bytes::from(sample.payload().to_bytes().into_owned())),
            Err(e) => Answer::Err(Bytes::from(e.payload().to_bytes().into_owned())),
        })),
        // The channel closes when the query times out without a reply.
        Err(_) => Ok(None),
    }
}

/// Adds the events a peer sent along (the simulator's ground truth) to the trace.
fn forward(tracer: &Tracer, events: Vec<serde_json::Value>) {
    for e in events {
        if let Ok(ev) = serde_json::from_value::<Event>(e) {
            // A failing trace is reported by the executor on its next event.
            let _ = tracer.emit(ev);
        }
    }
}

/// A request whose reply has not come yet.
struct Outstanding {
    request: u64,
    replies: FifoChannelHandler<zenoh::query::Reply>,
    sent: Duration,
}

/// The VLA, queried on `<prefix>/vla/infer`.
pub struct ZenohVla {
    /// Shared by [`Vla::another`]'s handles: each request has its own reply channel.
    infer: Arc<Querier<'static>>,
    dof: usize,
    timeout: Duration,
    tracer: Tracer,
    clock: WallClock,
    requests: Arc<AtomicU64>,
    /// Requests given up on by the engine (its reply timeout) that zenoh still waits for: a
    /// reply that comes now is late, ignored and counted.
    outstanding: VecDeque<Outstanding>,
}

impl ZenohVla {
    pub async fn connect(
        session: &Session,
        opts: &PeerOptions,
        dof: usize,
        tracer: Tracer,
        clock: WallClock,
    ) -> Result<Self, PeerError> {
        let q = vla_querier(
            session,
            key(&opts.prefix, "vla/infer"),
            opts.request_timeout,
        )
        .await?;
        let deadline = tokio::time::Instant::now() + opts.connect_timeout;
        wait_for(session, &q, "VLA server", deadline, opts.connect_timeout).await?;
        Ok(ZenohVla {
            infer: Arc::new(q),
            dof,
            timeout: opts.request_timeout,
            tracer,
            clock,
            requests: Arc::new(AtomicU64::new(0)),
            outstanding: VecDeque::new(),
        })
    }

    /// Counts the late replies that came for abandoned requests; forgets the requests zenoh
    /// has closed.
    fn collect_late(&mut self) {
        let now = self.clock.now();
        let tracer = &self.tracer;
        self.outstanding.retain(|o| match o.replies.try_recv() {
            Ok(Some(_)) => {
                let _ = tracer.emit(Event::LateReply {
                    t_ms: ms(now),
                    request: o.request,
                    late_by_ms: ms(now.saturating_sub(o.sent)),
                });
                false
            }
            Ok(None) => true,
            Err(_) => false,
        });
    }
}

impl Vla for ZenohVla {
    async fn infer(&mut self, obs: &Observation, prompt: &str) -> Result<Reply, VlaError> {
        self.collect_late();
        let payload = observation_payload(obs, Some(prompt));
        let replies = self
            .infer
            .get()
            .payload(payload)
            .await
            .map_err(|e| VlaError::new("disconnected", e.to_string()))?;
        let request = self.requests.fetch_add(1, Ordering::Relaxed) + 1;
        self.outstanding.push_back(Outstanding {
            request,
            replies,
            sent: self.clock.now(),
        });
        // If the engine gives up on this request (its reply timeout) the entry stays behind,
        // and a reply that comes later is counted as late.
        // The first good reply; an error reply only when no server answers otherwise (another
        // replica may still answer after one reported an error).
        let mut first = None;
        if let Some(o) = self.outstanding.back() {
            while let Ok(reply) = o.replies.recv_async().await {
                let ok = reply.result().is_ok();
                if ok || first.is_none() {
                    first = Some(reply);
                }
                if ok {
                    break;
                }
            }
        }
        self.outstanding.pop_back();
        let Some(reply) = first else {
            // zenoh closes the channel when its query timeout passes without a reply.
            return Err(VlaError::new(
                "timeout",
                format!("no reply within {:.1} s", self.timeout.as_secs_f64()),
            ));
        };
        match reply.result() {
            Err(e) => {
                let (kind, message) = wire::decode_error(&e.payload().to_bytes());
                Err(VlaError::new("error_reply", format!("{kind}: {message}")))
            }
            Ok(sample) => match wire::decode_reply(&sample.payload().to_bytes(), self.dof) {
                Ok((reply, events)) => {
                    forward(&self.tracer, events);
                    Ok(reply)
                }
                Err(e) => Err(VlaError::malformed(&e.field, e.message)),
            },
        }
    }

    /// A handle on the same querier: its requests are in flight beside this one's, each with
    /// its own reply channel; request numbers stay unique across the handles.
    fn another(&self) -> Option<Self> {
        Some(ZenohVla {
            infer: self.infer.clone(),
            dof: self.dof,
            timeout: self.timeout,
            tracer: self.tracer.clone(),
            clock: self.clock.clone(),
            requests: self.requests.clone(),
            outstanding: VecDeque::new(),
        })
    }
}

/// The robot driver, queried on `<prefix>/robot/{observe,execute,stop,home}`.
#[derive(Clone)]
pub struct ZenohRobot {
    observe: Arc<Querier<'static>>,
    execute: Arc<Querier<'static>>,
    stop: Arc<Querier<'static>>,
    home: Arc<Querier<'static>>,
    timeout: Duration,
    tracer: Tracer,
}

impl ZenohRobot {
    pub async fn connect(
        session: &Session,
        opts: &PeerOptions,
        tracer: Tracer,
    ) -> Result<Self, PeerError> {
        let t = opts.request_timeout;
        let p = &opts.prefix;
        let robot = ZenohRobot {
            observe: Arc::new(querier(session, key(p, "robot/observe"), t).await?),
            execute: Arc::new(querier(session, key(p, "robot/execute"), t).await?),
            stop: Arc::new(querier(session, key(p, "robot/stop"), t).await?),
            home: Arc::new(querier(session, key(p, "robot/home"), t).await?),
            timeout: t,
            tracer,
        };
        let deadline = tokio::time::Instant::now() + opts.connect_timeout;
        for q in [&*robot.observe, &*robot.execute, &*robot.stop, &*robot.home] {
            wait_for(session, q, "robot driver", deadline, opts.connect_timeout).await?;
        }
        Ok(robot)
    }

    async fn command(&self, q: &Querier<'static>, payload: Vec<u8>) -> Result<Bytes, RobotError> {
        match ask(q, payload).await {
            Err(e) => Err(RobotError::new("disconnected", e)),
            Ok(None) => Err(RobotError::new(
                "timeout",
                format!(
                    "no reply on `{}` within {:.1} s",
                    q.key_expr(),
                    self.timeout.as_secs_f64()
                ),
            )),
            Ok(Some(Answer::Err(b))) => Err(wire::decode_robot_error(&b)),
            Ok(Some(Answer::Ok(b))) => Ok(b),
        }
    }

    async fn acked(&self, q: &Querier<'static>, payload: Vec<u8>) -> Result<(), RobotError> {
        let b = self.command(q, payload).await?;
        let events =
            wire::decode_ack(&b).map_err(|e| RobotError::new("malformed", e.to_string()))?;
        forward(&self.tracer, events);
        Ok(())
    }
}

impl Robot for ZenohRobot {
    async fn observe(&mut self) -> Result<Observation, RobotError> {
        let b = self.command(&self.observe, wire::encode_empty()).await?;
        wire::decode_observation(&b)
            .map(|(obs, _)| obs)
            .map_err(|e| RobotError::new("malformed", e.to_string()))
    }

    async fn execute(&mut self, actions: &[f32], dof: usize) -> Result<(), RobotError> {
        self.acked(&self.execute, wire::encode_execute(actions, dof))
            .await
    }

    async fn stop(&mut self) -> Result<(), RobotError> {
        self.acked(&self.stop, wire::encode_empty()).await
    }

    async fn home(&mut self, pose: &[f32]) -> Result<(), RobotError> {
        self.acked(&self.home, wire::encode_home(pose)).await
    }

    async fn home_dims(&mut self, pose: &[f32], dims: &[usize]) -> Result<(), RobotError> {
        self.acked(&self.home, wire::encode_home_dims(pose, dims))
            .await
    }

    /// Every request has its own reply channel, so one arm's home can be in flight beside the
    /// other's actions; a driver that serves one request at a time makes them wait in turn.
    fn split(&self) -> Option<Self> {
        Some(self.clone())
    }

    /// The driver renders as it steps: `execute` with `frames: true` is answered with a frame
    /// per row, in the same round trip.
    fn records_frames(&self) -> bool {
        true
    }

    async fn execute_recorded(
        &mut self,
        actions: &[f32],
        dof: usize,
        recording: Recording<'_>,
    ) -> Result<Vec<Frame>, RobotError> {
        let payload = wire::encode_execute_recorded(actions, dof, recording);
        let b = self.command(&self.execute, payload).await?;
        let (frames, events) = wire::decode_frames(&b, recording.rows.len(), recording.stages)
            .map_err(|e| RobotError::new("malformed", e.to_string()))?;
        forward(&self.tracer, events);
        Ok(frames)
    }
}

/// Publishes every trace line on `<prefix>/events`, off the control loop: the sink only
/// queues the line, a task sends it. It also keeps the run's [`RunStatus`], folded from the
/// same events, and answers `<prefix>/status` with it, so that a fleet view started mid-run
/// finds the engine at once.
pub struct EventPublisher {
    tx: mpsc::UnboundedSender<String>,
    status: Arc<std::sync::Mutex<RunStatus>>,
}

/// What an engine answers on `<prefix>/status`.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct StatusReply {
    pub prefix: String,
    /// The engine's console, when it serves one (`--console`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub console: Option<String>,
    pub status: RunStatus,
}

impl EventPublisher {
    pub async fn start(
        session: &Session,
        prefix: &str,
        console: Option<String>,
    ) -> Result<(Self, tokio::task::JoinHandle<()>), PeerError> {
        let publisher = session
            .declare_publisher(key(prefix, "events"))
            .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
            .await
            .map_err(|e| PeerError::Zenoh(e.to_string()))?;
        let status = Arc::new(std::sync::Mutex::new(RunStatus::default()));
        let queries = session
            .declare_queryable(key(prefix, "status"))
            .await
            .map_err(|e| PeerError::Zenoh(e.to_string()))?;
        let (me, shared) = (prefix.trim_end_matches('/').to_owned(), status.clone());
        let status_key = key(prefix, "status");
        let (tx, mut rx) = mpsc::unbounded_channel::<String>();
        let task = tokio::spawn(async move {
            loop {
                tokio::select! {
                    line = rx.recv() => match line {
                        // Live events are best effort; the trace file is the record.
                        Some(line) => { let _ = publisher.put(line).await; }
                        None => break,
                    },
                    Ok(query) = queries.recv_async() => {
                        let reply = StatusReply {
                            prefix: me.clone(),
                            console: console.clone(),
                            status: shared.lock().expect("status lock").clone(),
                        };
                        let json = serde_json::to_vec(&reply).expect("a status is JSON");
                        // On its own key: the query's may be a wildcard (`lab/**/status`).
                        let _ = query.reply(&status_key, json).await;
                    }
                }
            }
        });
        Ok((EventPublisher { tx, status }, task))
    }
}

impl TraceSink for EventPublisher {
    fn record(&mut self, event: &Event, line: &str) -> std::io::Result<()> {
        self.status.lock().expect("status lock").apply(event);
        let _ = self.tx.send(line.to_owned());
        Ok(())
    }
}

/// Turns any put on `<prefix>/estop` into a [`StopRequest::Estop`].
pub async fn watch_estop(
    session: &Session,
    prefix: &str,
    stop: watch::Sender<Option<StopRequest>>,
) -> Result<zenoh::pubsub::Subscriber<()>, PeerError> {
    session
        .declare_subscriber(key(prefix, "estop"))
        .callback(move |sample| {
            let who = sample
                .payload()
                .try_to_string()
                .map(|s| s.into_owned())
                .unwrap_or_default();
            let _ = stop.send(Some(StopRequest::Estop(who)));
        })
        .await
        .map_err(|e| PeerError::Zenoh(e.to_string()))
}

/// How long an operator request waits for the run's answer.
const OPERATOR_ANSWER: Duration = Duration::from_secs(10);

/// The `<prefix>/operator` queryable of a run.
pub struct OperatorServer {
    task: tokio::task::JoinHandle<()>,
    stop: tokio::sync::oneshot::Sender<()>,
}

impl OperatorServer {
    /// Stops serving once the query being answered (if any) has its reply, so that an
    /// operator whose request ended the run still hears back.
    pub async fn close(self) {
        let _ = self.stop.send(());
        let _ = tokio::time::timeout(Duration::from_secs(2), self.task).await;
    }
}

/// Serves `<prefix>/operator`: each query is an operator request for the run, answered with
/// its acknowledgement (a refusal as `reply_err`, with the reason).
pub async fn serve_operator(
    session: &Session,
    prefix: &str,
    handle: crate::exec::OperatorHandle,
) -> Result<OperatorServer, PeerError> {
    let q = session
        .declare_queryable(key(prefix, "operator"))
        .await
        .map_err(|e| PeerError::Zenoh(e.to_string()))?;
    let (stop, mut stopped) = tokio::sync::oneshot::channel();
    let task = tokio::spawn(async move {
        loop {
            // Queries already here are answered first; only the wait for the next one is cut.
            let query = tokio::select! {
                biased;
                q = q.recv_async() => match q {
                    Ok(q) => q,
                    Err(_) => break,
                },
                _ = &mut stopped => break,
            };
            let bytes = query
                .payload()
                .map(|p| p.to_bytes().into_owned())
                .unwrap_or_default();
            let (req, rx) = crate::exec::Request::from_json(&bytes, "zenoh");
            let ack = ask_run(&handle, req, rx).await;
            let json = serde_json::to_vec(&ack).unwrap_or_default();
            let _ = if ack.ok {
                query.reply(query.key_expr().clone(), json).await
            } else {
                query.reply_err(json).await
            };
        }
    });
    Ok(OperatorServer { task, stop })
}

/// Sends a request to the run and waits for its answer (bounded).
pub async fn ask_run(
    handle: &crate::exec::OperatorHandle,
    req: crate::exec::Request,
    rx: tokio::sync::oneshot::Receiver<crate::exec::Ack>,
) -> crate::exec::Ack {
    let action = req.action.name().to_owned();
    let refused = |error: &str| crate::exec::Ack {
        ok: false,
        action: action.clone(),
        state: None,
        stage: None,
        branch: None,
        error: Some(error.into()),
    };
    if handle.send(req).is_err() {
        return refused("the run has ended");
    }
    match tokio::time::timeout(OPERATOR_ANSWER, rx).await {
        Ok(Ok(ack)) => ack,
        Ok(Err(_)) => refused("the run ended before it read the request"),
        Err(_) => refused("the run did not answer within 10 s"),
    }
}

/// What the engine answered an operator request.
pub enum OperatorAnswer {
    Accepted(crate::exec::Ack),
    Refused(crate::exec::Ack),
}

/// Sends one operator request (`seqrun ctl`): waits for the engine's `<prefix>/operator`, then
/// for its answer, each up to `timeout`.
pub async fn operator_request(
    session: &Session,
    prefix: &str,
    request: &serde_json::Value,
    timeout: Duration,
) -> Result<OperatorAnswer, PeerError> {
    let q = querier(session, key(prefix, "operator"), timeout).await?;
    wait_for(
        session,
        &q,
        "engine",
        tokio::time::Instant::now() + timeout,
        timeout,
    )
    .await?;
    let payload = serde_json::to_vec(request).expect("a JSON value");
    let no_answer = || PeerError::NoPeer {
        what: "engine".into(),
        key: q.key_expr().to_string(),
        secs: timeout.as_secs_f64(),
        peers: "an engine that did not answer".into(),
    };
    let decode = |b: &[u8]| {
        serde_json::from_slice::<crate::exec::Ack>(b).map_err(|e| {
            PeerError::Zenoh(format!(
                "the engine's answer is not an acknowledgement: {e}"
            ))
        })
    };
    match ask(&q, payload).await.map_err(PeerError::Zenoh)? {
        Some(Answer::Ok(b)) => Ok(OperatorAnswer::Accepted(decode(&b)?)),
        Some(Answer::Err(b)) => Ok(OperatorAnswer::Refused(decode(&b)?)),
        None => Err(no_answer()),
    }
}
