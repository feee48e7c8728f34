//! Two-process benchmarks on TCP loopback: a full engine step (the executor, a null robot
//! that returns the observation, the VLA adapter, the wire format, the gate and the trace)
//! against a VLA server in another process, over zenoh and over openpi's transport (a
//! websocket carrying the same MessagePack messages), next to raw zenoh query/reply of the
//! same bytes: the floor.
//!
//! The server is this same executable, started again with `SEQRUN_BENCH_PEER` set: a zenoh
//! peer with three queryables (`bench/vla/infer` decodes the observation and answers a 50×14
//! chunk, like a VLA server without its model; `blind/vla/infer` answers the same chunk
//! without reading the observation, which splits the engine step's cost between the engine
//! and the server's decoding; `bench/raw` answers a reply of the same size without looking at
//! the query) and a websocket server that does what the first one does.
//!
//! `cargo bench --bench transport`; figures go to `target/seqrun-bench.jsonl`.

mod common;

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use bytes::Bytes;
use futures_util::{SinkExt, StreamExt};
use tokio::net::{TcpListener, TcpStream};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};

use seqrun::compile::{TaskGraph, compile};
use seqrun::exec::{Executor, Observation, Reply, RunInfo, Vla, VlaError, WallClock};
use seqrun::spec::load_bytes;
use seqrun::trace::Tracer;
use seqrun::transport::peer::{self, PeerOptions, ZenohVla};
use seqrun::transport::wire;

use common::{NullRobot, chunk, figures, observation, record};

/// Labels the figures of a build with zenoh's shared-memory transport.
fn zenoh_label(what: &str) -> String {
    if cfg!(feature = "shm") {
        format!("{what}, shared memory")
    } else {
        what.to_owned()
    }
}

const PROMPT: &str = "Pick up the kinder";

fn reply() -> Vec<u8> {
    wire::encode_reply(&chunk(), &[])
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("a runtime")
}

// ---------------------------------------------------------------------------------------
// The server process.

async fn zenoh_server(port: u16) {
    let opts = PeerOptions {
        listen: vec![format!("tcp/127.0.0.1:{port}")],
        ..PeerOptions::default()
    };
    let session = peer::open(&opts).await.expect("a zenoh session");
    let infer = session
        .declare_queryable("bench/vla/infer")
        .await
        .expect("a queryable");
    let raw = session
        .declare_queryable("bench/raw")
        .await
        .expect("a queryable");
    let blind = session
        .declare_queryable("blind/vla/infer")
        .await
        .expect("a queryable");
    let answer = reply();
    let fixed = vec![7u8; answer.len()];
    println!("ready");
    loop {
        tokio::select! {
            Ok(q) = infer.recv_async() => {
                let bytes = q.payload().map(|p| Bytes::from(p.to_bytes().into_owned()));
                let ok = bytes.is_some_and(|b| wire::decode_observation(&b).is_ok());
                let _ = if ok {
                    q.reply(q.key_expr().clone(), answer.clone()).await
                } else {
                    q.reply_err(wire::encode_error("malformed", "bad observation")).await
                };
            }
            Ok(q) = raw.recv_async() => {
                let _ = q.reply(q.key_expr().clone(), fixed.clone()).await;
            }
            Ok(q) = blind.recv_async() => {
                let _ = q.reply(q.key_expr().clone(), answer.clone()).await;
            }
        }
    }
}

async fn websocket_server(port: u16) {
    let listener = TcpListener::bind(("127.0.0.1", port))
        .await
        .expect("a port");
    let answer = Bytes::from(reply());
    println!("ready");
    while let Ok((stream, _)) = listener.accept().await {
        let answer = answer.clone();
        tokio::spawn(async move {
            let _ = stream.set_nodelay(true);
            let Ok(mut ws) = tokio_tungstenite::accept_async(stream).await else {
                return;
            };
            // openpi's server greets each client with its metadata.
            let _ = ws.send(Message::Binary(Bytes::from_static(&[0x80]))).await;
            while let Some(Ok(msg)) = ws.next().await {
                let Message::Binary(b) = msg else { continue };
                let out = match wire::decode_observation(&b) {
                    Ok(_) => answer.clone(),
                    Err(e) => Bytes::from(wire::encode_error("malformed", &e.to_string())),
                };
                if ws.send(Message::Binary(out)).await.is_err() {
                    return;
                }
            }
        });
    }
}

fn serve(spec: &str) {
    let (kind, port) = spec.split_once(':').expect("KIND:PORT");
    let port: u16 = port.parse().expect("a port");
    let rt = runtime();
    match kind {
        "zenoh" => rt.block_on(zenoh_server(port)),
        "ws" => rt.block_on(websocket_server(port)),
        other => panic!("unknown peer kind {other}"),
    }
}

/// The server process, killed when dropped.
struct Server(Child);

impl Server {
    fn start(kind: &str, port: u16) -> Server {
        let mut child = Command::new(std::env::current_exe().expect("this executable"))
            .env("SEQRUN_BENCH_PEER", format!("{kind}:{port}"))
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("the server process");
        let mut line = String::new();
        BufReader::new(child.stdout.take().expect("its stdout"))
            .read_line(&mut line)
            .expect("its first line");
        assert_eq!(line.trim(), "ready", "the {kind} server did not start");
        Server(child)
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

// ---------------------------------------------------------------------------------------
// The engine's side.

/// openpi's transport as a VLA adapter: the observation as one binary websocket message, the
/// reply as another.
struct WebsocketVla {
    ws: WebSocketStream<MaybeTlsStream<TcpStream>>,
}

impl WebsocketVla {
    async fn connect(port: u16) -> Self {
        let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://127.0.0.1:{port}"))
            .await
            .expect("a websocket");
        // The server's metadata.
        let _ = ws.next().await;
        WebsocketVla { ws }
    }
}

impl Vla for WebsocketVla {
    async fn infer(&mut self, obs: &Observation, prompt: &str) -> Result<Reply, VlaError> {
        let payload = wire::encode_observation(obs, Some(prompt));
        self.ws
            .send(Message::Binary(Bytes::from(payload)))
            .await
            .map_err(|e| VlaError::new("disconnected", e.to_string()))?;
        loop {
            match self.ws.next().await {
                Some(Ok(Message::Binary(b))) => {
                    return wire::decode_reply(&b, 14)
                        .map(|(r, _)| r)
                        .map_err(|e| VlaError::malformed(&e.field, e.message));
                }
                Some(Ok(_)) => continue,
                Some(Err(e)) => return Err(VlaError::new("disconnected", e.to_string())),
                None => return Err(VlaError::new("disconnected", "closed")),
            }
        }
    }
}

/// One stage that never completes (the server's `p` is 0.9) and times out after `secs`.
fn task(secs: f64) -> TaskGraph {
    let candy = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/tasks/candy.yaml"))
        .expect("tasks/candy.yaml");
    let head = &candy[..candy.find("subtasks:").expect("subtasks")];
    let text =
        format!("{head}subtasks:\n  - {{id: s, prompt: {PROMPT}, arm: left, timeout_s: {secs}}}\n");
    compile(&load_bytes("bench.yaml", text.as_bytes()).unwrap().task).unwrap()
}

/// Engine steps with `vla` for about `secs`, the first tenth discarded as warm-up.
async fn engine_steps<V: Vla>(vla: V, obs: &Observation, secs: f64) -> Vec<Duration> {
    let graph = task(secs);
    let observed = Arc::new(Mutex::new(Vec::new()));
    let robot = NullRobot {
        obs: obs.clone(),
        observed: Some(observed.clone()),
    };
    let mut ex = Executor::new(&graph, vla, robot, WallClock::default(), Tracer::new());
    ex.run(RunInfo::default()).await.expect("a run");
    let t = observed.lock().unwrap();
    let steps: Vec<Duration> = t.windows(2).map(|w| w[1] - w[0]).collect();
    steps[steps.len() / 10..].to_vec()
}

fn main() {
    if let Ok(spec) = std::env::var("SEQRUN_BENCH_PEER") {
        serve(&spec);
        return;
    }
    let secs = if common::measuring() { 4.0 } else { 0.3 };
    let zport = free_port();
    let _zenoh = Server::start("zenoh", zport);
    let wport = free_port();
    let _ws = Server::start("ws", wport);
    let rt = runtime();
    rt.block_on(async {
        let opts = PeerOptions {
            connect: vec![format!("tcp/127.0.0.1:{zport}")],
            prefix: "bench".into(),
            ..PeerOptions::default()
        };
        let session = peer::open(&opts).await.expect("a zenoh session");
        for (label, shape) in [("452 KB", [3, 224, 224]), ("2.76 MB", [480, 640, 3])] {
            let obs = observation(shape);
            // The floor: the same bytes as one zenoh query, a reply of the engine's size. The
            // bytes are shared, not copied, from query to query: zenoh's own cost alone.
            let bytes = Bytes::from(wire::encode_observation(&obs, Some(PROMPT)));
            let n = if common::measuring() { 2_000 } else { 5 };
            let mut raw = Vec::with_capacity(n);
            // A declared querier, as the engine's VLA adapter uses.
            let querier = session
                .declare_querier("bench/raw")
                .await
                .expect("a querier");
            for i in 0..n + n / 10 {
                let t = Instant::now();
                let replies = querier.get().payload(bytes.clone()).await.expect("a query");
                let r = replies.recv_async().await.expect("a reply");
                std::hint::black_box(r.result().expect("ok").payload().to_bytes());
                if i >= n / 10 {
                    raw.push(t.elapsed());
                }
            }
            record(
                "transport",
                &format!("{} {label}", zenoh_label("raw zenoh query/reply")),
                figures(raw),
            );
            let vla = ZenohVla::connect(&session, &opts, 14, Tracer::new(), WallClock::default())
                .await
                .expect("the zenoh VLA");
            let steps = engine_steps(vla, &obs, secs).await;
            record(
                "transport",
                &format!("{} {label}", zenoh_label("engine step, zenoh")),
                figures(steps),
            );
            // The same step against a server that does not read the observation: what the
            // engine's side costs, apart from the server's decoding.
            let blind = PeerOptions {
                prefix: "blind".into(),
                ..opts.clone()
            };
            let vla = ZenohVla::connect(&session, &blind, 14, Tracer::new(), WallClock::default())
                .await
                .expect("the zenoh VLA");
            let steps = engine_steps(vla, &obs, secs).await;
            record(
                "transport",
                &format!(
                    "{} {label}",
                    zenoh_label("engine step, zenoh, server not reading it")
                ),
                figures(steps),
            );
            if cfg!(feature = "shm") {
                // The websocket does not change with zenoh's features.
                continue;
            }
            let ws = WebsocketVla::connect(wport).await;
            let steps = engine_steps(ws, &obs, secs).await;
            record(
                "transport",
                &format!("engine step, websocket (openpi) {label}"),
                figures(steps),
            );
        }
        let _ = session.close().await;
    });
}
