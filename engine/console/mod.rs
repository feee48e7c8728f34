//! The operator's console: a web page the engine serves beside a run (`--console ADDR`).
//!
//! Layout: [`Console::start`] binds the address and serves, on axum:
//!
//! | route | what |
//! |---|---|
//! | `GET /` | the page (`page.html`, one file, no build step) |
//! | `GET /events` | server-sent events: every trace line of the run so far, then each new one |
//! | `GET /api/task` | the stages in order (id, branch, threshold, prompt), the branches |
//! | `GET /api/images` | the cameras of the latest observation |
//! | `GET /image/{name}` | that camera's latest image, downscaled, as PNG |
//! | `POST /api/operator` | an operator request (the JSON of `<prefix>/operator`) → its acknowledgement |
//! | `POST /api/estop` | the e-stop |
//! | `GET /fleet` | the fleet page (`fleet.html`): every engine on the zenoh network, each linking to its console |
//! | `GET /api/fleet` | those engines, as `seqrun fleet status --json` gives them (404 without a zenoh session) |
//!
//! The page learns everything from the trace events (the same lines as the trace file), so what
//! it shows is what is recorded. Camera images come from a [`Tap`] on the robot: the latest
//! observation's images, kept by reference and encoded only when the page asks.
//!
//! Invariants: bound to loopback unless a token is given, and with a token every route but
//! none answers 401 without it (`Authorization: Bearer TOKEN` or `?token=TOKEN`, for what a
//! browser loads by URL); a page that goes away mid-stream costs nothing (its stream ends, the
//! run does not notice); the console never blocks the run: the trace sink only appends a line
//! and broadcasts it.

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};

use axum::Router;
use axum::extract::{ConnectInfo, Path, Request, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::sse::{Event as SseEvent, KeepAlive, Sse};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{get, post};
use tokio::sync::{broadcast, watch};

use crate::compile::TaskGraph;
use crate::exec::{Image, Observation, OperatorHandle, Robot, RobotError, StopRequest};
use crate::trace::{Event, TraceSink};
use crate::transport::fleet::Fleet;

const PAGE: &str = include_str!("page.html");
const FLEET_PAGE: &str = include_str!("fleet.html");

/// Longest side of an image on the page, in pixels.
const IMAGE_SIDE: usize = 240;

/// The trace lines so far and the feed of new ones.
type Lines = (Vec<Arc<str>>, broadcast::Sender<Arc<str>>);

/// What the console serves from, shared with the trace sink and the robot tap.
struct Shared {
    /// Every trace line so far, and the live feed of new ones (both under one lock, so a page
    /// that connects sees each line once).
    lines: Mutex<Lines>,
    images: Mutex<Vec<Image>>,
    operator: OperatorHandle,
    estop: watch::Sender<Option<StopRequest>>,
    token: Option<String>,
    task: serde_json::Value,
    /// Every engine on the network, once the run has a zenoh session ([`Console::watch_fleet`]).
    fleet: std::sync::OnceLock<(String, Fleet)>,
}

#[derive(Debug, thiserror::Error)]
pub enum ConsoleError {
    #[error(
        "--console {0} is not a loopback address: give --console-token too, so that only who \
         has the token can act on the robot"
    )]
    NeedsToken(SocketAddr),
    #[error("--console {addr}: {message}")]
    Bind { addr: SocketAddr, message: String },
}

/// A running console.
pub struct Console {
    shared: Arc<Shared>,
    /// The address it listens on (the port, when 0 was asked).
    pub addr: SocketAddr,
    server: tokio::task::JoinHandle<()>,
}

impl Console {
    /// Binds `addr` and serves until dropped.
    pub async fn start(
        addr: SocketAddr,
        token: Option<String>,
        graph: &TaskGraph,
        operator: OperatorHandle,
        estop: watch::Sender<Option<StopRequest>>,
    ) -> Result<Console, ConsoleError> {
        if !addr.ip().is_loopback() && token.is_none() {
            return Err(ConsoleError::NeedsToken(addr));
        }
        let listener =
            tokio::net::TcpListener::bind(addr)
                .await
                .map_err(|e| ConsoleError::Bind {
                    addr,
                    message: e.to_string(),
                })?;
        let addr = listener.local_addr().unwrap_or(addr);
        let shared = Arc::new(Shared {
            lines: Mutex::new((Vec::new(), broadcast::channel(4096).0)),
            images: Mutex::new(Vec::new()),
            operator,
            estop,
            token,
            task: describe(graph),
            fleet: std::sync::OnceLock::new(),
        });
        let app = Router::new()
            .route("/", get(page))
            .route("/events", get(events))
            .route("/api/task", get(task))
            .route("/api/images", get(images))
            .route("/image/{name}", get(image))
            .route("/api/operator", post(operate))
            .route("/api/estop", post(estop_now))
            .route("/fleet", get(fleet_page))
            .route("/api/fleet", get(fleet))
            .layer(middleware::from_fn_with_state(shared.clone(), authorise))
            .with_state(shared.clone());
        let server = tokio::spawn(async move {
            let _ = axum::serve(
                listener,
                app.into_make_service_with_connect_info::<SocketAddr>(),
            )
            .await;
        });
        Ok(Console {
            shared,
            addr,
            server,
        })
    }

    /// Once the run has ended: waits (up to 3 s) until every open page was sent every line,
    /// so that the page shows how the run ended before the process exits.
    pub async fn drain(&self) {
        let deadline = tokio::time::Instant::now() + std::time::Duration::from_secs(3);
        loop {
            let behind = {
                let l = self.shared.lines.lock().unwrap_or_else(|p| p.into_inner());
                l.1.len()
            };
            if behind == 0 || tokio::time::Instant::now() >= deadline {
                break;
            }
            tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        }
        // The last write leaves the socket.
        tokio::time::sleep(std::time::Duration::from_millis(250)).await;
    }

    /// Lists the engines under `prefix` on the fleet page (`/fleet`, `/api/fleet`).
    pub fn watch_fleet(&self, prefix: &str, fleet: Fleet) {
        let _ = self.shared.fleet.set((prefix.to_owned(), fleet));
    }

    /// The trace sink that feeds the page.
    pub fn sink(&self) -> impl TraceSink + 'static {
        Feed(self.shared.clone())
    }
}

impl Drop for Console {
    fn drop(&mut self) {
        self.server.abort();
    }
}

/// The stages as the page lists them.
fn describe(g: &TaskGraph) -> serde_json::Value {
    let stages: Vec<serde_json::Value> = g
        .stage_list()
        .map(|s| {
            serde_json::json!({
                "id": s.id,
                "branch": s.branch,
                "threshold": s.threshold,
                "prompt": s.prompt,
                "recovery": s.recovers.is_some(),
                "confirm": s.confirm.is_some(),
            })
        })
        .collect();
    let branches: Vec<&str> = g
        .regions
        .iter()
        .flat_map(|r| r.branches.iter().map(|b| b.name.as_str()))
        .collect();
    serde_json::json!({ "task": g.task, "stages": stages, "branches": branches })
}

struct Feed(Arc<Shared>);

impl TraceSink for Feed {
    fn needs_line(&self) -> bool {
        true
    }

    fn record(&mut self, _: &Event, line: &str) -> std::io::Result<()> {
        let line: Arc<str> = Arc::from(line);
        let mut l = self.0.lines.lock().unwrap_or_else(|p| p.into_inner());
        l.0.push(line.clone());
        // No page listening is not an error.
        let _ = l.1.send(line);
        Ok(())
    }
}

/// A robot whose observations' images the console shows (with no console: the robot as it
/// is).
pub struct Tap<R> {
    inner: R,
    shared: Option<Arc<Shared>>,
}

impl<R> Tap<R> {
    pub fn new(inner: R, console: Option<&Console>) -> Self {
        Tap {
            inner,
            shared: console.map(|c| c.shared.clone()),
        }
    }
}

impl<R: Robot> Robot for Tap<R> {
    async fn observe(&mut self) -> Result<Observation, RobotError> {
        let obs = self.inner.observe().await?;
        if let Some(s) = self.shared.as_ref().filter(|_| !obs.images.is_empty()) {
            // Clones share the image bytes.
            *s.images.lock().unwrap_or_else(|p| p.into_inner()) = obs.images.clone();
        }
        Ok(obs)
    }

    crate::exec::forward_robot!(inner: execute, stop, home, home_dims);

    fn split(&self) -> Option<Self> {
        Some(Tap {
            inner: self.inner.split()?,
            shared: self.shared.clone(),
        })
    }

    crate::exec::forward_robot!(inner: records_frames, execute_recorded);
}

/// With a token, every request must carry it.
async fn authorise(
    State(s): State<Arc<Shared>>,
    headers: HeaderMap,
    req: Request,
    next: Next,
) -> Response {
    let Some(token) = &s.token else {
        return next.run(req).await;
    };
    let bearer = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "));
    let query = req
        .uri()
        .query()
        .unwrap_or_default()
        .split('&')
        .find_map(|kv| kv.strip_prefix("token="));
    if bearer == Some(token.as_str()) || query == Some(token.as_str()) {
        next.run(req).await
    } else {
        // An action refused for want of the token is still recorded, by the run itself.
        let action = match req.uri().path() {
            "/api/operator" => Some("?"),
            "/api/estop" => Some("estop"),
            _ => None,
        };
        if let Some(name) = action {
            let peer = req
                .extensions()
                .get::<ConnectInfo<SocketAddr>>()
                .map_or("?".to_owned(), |c| c.0.to_string());
            let invalid = crate::exec::Action::Invalid {
                name: name.into(),
                error: "no valid console token (HTTP 401)".into(),
            };
            let (r, _) = crate::exec::Request::new(invalid, format!("console {peer}"));
            let _ = s.operator.send(r);
        }
        (
            StatusCode::UNAUTHORIZED,
            [(header::WWW_AUTHENTICATE, "Bearer")],
            "a valid console token is needed (Authorization: Bearer TOKEN, or ?token=TOKEN)\n",
        )
            .into_response()
    }
}

async fn page() -> Html<&'static str> {
    Html(PAGE)
}

async fn fleet_page() -> Html<&'static str> {
    Html(FLEET_PAGE)
}

/// The engines on the network, as `seqrun fleet status --json` gives them; 404 for a run
/// without a zenoh session.
async fn fleet(State(s): State<Arc<Shared>>) -> Response {
    match s.fleet.get() {
        Some((prefix, fleet)) => {
            let engines: Vec<_> = fleet.engines().iter().map(|e| e.json()).collect();
            axum::Json(serde_json::json!({ "prefix": prefix, "engines": engines })).into_response()
        }
        None => (
            StatusCode::NOT_FOUND,
            "this run is on no zenoh network: no fleet to show\n",
        )
            .into_response(),
    }
}

async fn task(State(s): State<Arc<Shared>>) -> axum::Json<serde_json::Value> {
    axum::Json(s.task.clone())
}

async fn events(
    State(s): State<Arc<Shared>>,
) -> Sse<impl futures_util::Stream<Item = Result<SseEvent, std::convert::Infallible>>> {
    let (backlog, rx) = {
        let l = s.lines.lock().unwrap_or_else(|p| p.into_inner());
        (l.0.clone(), l.1.subscribe())
    };
    let stream = futures_util::stream::unfold(
        (backlog.into_iter(), rx),
        |(mut backlog, mut rx)| async move {
            if let Some(line) = backlog.next() {
                return Some((Ok(SseEvent::default().data(&*line)), (backlog, rx)));
            }
            loop {
                match rx.recv().await {
                    Ok(line) => return Some((Ok(SseEvent::default().data(&*line)), (backlog, rx))),
                    // A page too slow for the run misses lines, not the run.
                    Err(broadcast::error::RecvError::Lagged(_)) => continue,
                    Err(broadcast::error::RecvError::Closed) => return None,
                }
            }
        },
    );
    Sse::new(stream).keep_alive(KeepAlive::default())
}

async fn images(State(s): State<Arc<Shared>>) -> axum::Json<serde_json::Value> {
    let images = s.images.lock().unwrap_or_else(|p| p.into_inner());
    axum::Json(
        images
            .iter()
            .map(|i| serde_json::json!({"name": i.name, "shape": i.shape}))
            .collect(),
    )
}

async fn image(State(s): State<Arc<Shared>>, Path(name): Path<String>) -> Response {
    let img = s
        .images
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .iter()
        .find(|i| i.name == name)
        .cloned();
    match img.as_ref().and_then(thumbnail) {
        Some(png) => ([(header::CONTENT_TYPE, "image/png")], png).into_response(),
        None => (StatusCode::NOT_FOUND, format!("no image `{name}`\n")).into_response(),
    }
}

/// An 8-bit RGB image (CHW or HWC), downscaled to at most [`IMAGE_SIDE`] on its longest side
/// by nearest neighbour, as PNG.
fn thumbnail(img: &Image) -> Option<Vec<u8>> {
    let (h, w, chw) = match img.shape.as_slice() {
        [3, h, w] => (*h, *w, true),
        [h, w, 3] => (*h, *w, false),
        _ => return None,
    };
    if h == 0 || w == 0 || img.data.len() != h * w * 3 {
        return None;
    }
    let step = h.max(w).div_ceil(IMAGE_SIDE).max(1);
    // Tiny simulated images are scaled up, so they can be seen at all.
    let up = (IMAGE_SIDE / h.max(w)).clamp(1, 16);
    let (th, tw) = (h.div_ceil(step) * up, w.div_ceil(step) * up);
    let mut rgb = Vec::with_capacity(th * tw * 3);
    for y in 0..th {
        let sy = (y / up) * step;
        for x in 0..tw {
            let sx = (x / up) * step;
            for c in 0..3 {
                let k = if chw {
                    c * h * w + sy * w + sx
                } else {
                    (sy * w + sx) * 3 + c
                };
                rgb.push(img.data[k]);
            }
        }
    }
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, tw as u32, th as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header().ok()?;
        writer.write_image_data(&rgb).ok()?;
    }
    Some(out)
}

async fn operate(
    State(s): State<Arc<Shared>>,
    ConnectInfo(peer): ConnectInfo<SocketAddr>,
    body: axum::body::Bytes,
) -> Response {
    let (req, rx) = crate::exec::Request::from_json(&body, &format!("console {peer}"));
    let invalid = matches!(req.action, crate::exec::Action::Invalid { .. });
    let ack = crate::transport::peer::ask_run(&s.operator, req, rx).await;
    let status = if ack.ok {
        StatusCode::OK
    } else if invalid {
        StatusCode::BAD_REQUEST
    } else {
        StatusCode::CONFLICT
    };
    (status, axum::Json(ack)).into_response()
}

async fn estop_now(
    State(s): State<Arc<Shared>>,
    ConnectInfo(peer): ConnectInfo<SocketAddr>,
) -> axum::Json<serde_json::Value> {
    let _ = s
        .estop
        .send(Some(StopRequest::Estop(format!("console {peer}"))));
    axum::Json(serde_json::json!({"ok": true, "action": "estop"}))
}
