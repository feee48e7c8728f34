//! openpi's websocket policy protocol, spoken directly: an unmodified `serve_policy.py` is a
//! VLA server with no glue.
//!
//! The protocol: the client connects (optionally with `Authorization: Api-Key KEY`), the
//! server first sends its metadata as one binary msgpack_numpy frame, then each request is one
//! binary frame (the observation: `state`, `images` CHW uint8, `prompt` and this engine's
//! `request_id`, what [`wire::encode_request`] writes) answered by one binary frame, in
//! lock-step. A text
//! frame is the server's traceback; it closes the connection (1011) after it. `GET /healthz`
//! answers 200 once the server is up.
//!
//! Invariants: connecting is bounded by the connect timeout (health, handshake and metadata
//! alike); a request whose reply was not read (the executor gave up on it, or the connection
//! broke) leaves the connection out of step, so the next request opens a new one rather than
//! take a stale reply for a fresh one; a reply that echoes another request's id (a server
//! that batches requests and mixed up their slices) is refused, and its connection dropped.
//! Faults go back to the executor as [`VlaError`]s; it
//! decides about backoff and limits.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::http::HeaderValue;
use tokio_tungstenite::tungstenite::protocol::WebSocketConfig;
use tokio_tungstenite::tungstenite::{self, Message};
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};

use super::wire;
use crate::exec::{Observation, Reply, Vla, VlaError};

type Socket = WebSocketStream<MaybeTlsStream<TcpStream>>;

/// Why an openpi server could not be used.
#[derive(Debug, thiserror::Error)]
pub enum OpenpiError {
    #[error("invalid --vla-url `{url}`: {why}")]
    Url { url: String, why: String },
    #[error("no openpi server answers at {url} after {secs:.1} s{detail}")]
    Unreachable {
        url: String,
        secs: f64,
        detail: String,
    },
}

/// Where and how to reach the server.
#[derive(Debug, Clone)]
pub struct OpenpiOptions {
    /// `ws://HOST:PORT[/PATH]`.
    pub url: String,
    pub api_key: Option<String>,
    /// For health, handshake and the metadata frame, at the start and on every reconnect.
    pub connect_timeout: Duration,
    /// Names this engine in its request ids (`CLIENT:N`): its `--prefix`, so that a server
    /// shared by a fleet can tell whose request it answers.
    pub client: String,
}

/// An openpi policy server as the executor's VLA.
pub struct OpenpiVla {
    opts: OpenpiOptions,
    host: String,
    port: u16,
    dof: usize,
    socket: Option<Socket>,
    /// The server's metadata frame, as JSON.
    pub metadata: serde_json::Value,
    /// Connections opened, the first included.
    pub connections: u32,
    /// The number of the next request, shared by every connection of the run ([`Vla::another`]).
    ids: Arc<AtomicU64>,
}

impl OpenpiVla {
    /// Waits for `/healthz`, connects and reads the metadata frame, all within the connect
    /// timeout.
    pub async fn connect(opts: OpenpiOptions, dof: usize) -> Result<OpenpiVla, OpenpiError> {
        let (host, port) = host_port(&opts.url)?;
        let deadline = tokio::time::Instant::now() + opts.connect_timeout;
        let (url, secs) = (opts.url.clone(), opts.connect_timeout.as_secs_f64());
        let unreachable = |detail: String| OpenpiError::Unreachable {
            url: url.clone(),
            secs,
            detail,
        };
        wait_healthy(&host, port, deadline)
            .await
            .map_err(|e| unreachable(format!(" ({e})")))?;
        let mut vla = OpenpiVla {
            host,
            port,
            dof,
            socket: None,
            metadata: serde_json::Value::Null,
            connections: 0,
            ids: Arc::new(AtomicU64::new(1)),
            opts,
        };
        vla.open(deadline)
            .await
            .map_err(|e| unreachable(format!(": {}", e.message)))?;
        Ok(vla)
    }

    /// A new connection: handshake, then the metadata frame, by `deadline`.
    async fn open(&mut self, deadline: tokio::time::Instant) -> Result<(), VlaError> {
        self.socket = None;
        let mut request = self
            .opts
            .url
            .as_str()
            .into_client_request()
            .map_err(|e| VlaError::new("disconnected", e.to_string()))?;
        if let Some(key) = &self.opts.api_key {
            let value = HeaderValue::from_str(&format!("Api-Key {key}"))
                .map_err(|_| VlaError::new("disconnected", "the API key is not a header value"))?;
            request.headers_mut().insert("Authorization", value);
        }
        let mut config = WebSocketConfig::default();
        // openpi serves with no size limit: observations of three 480×640 cameras are large.
        config.max_message_size = Some(256 << 20);
        config.max_frame_size = Some(256 << 20);
        let connecting = tokio_tungstenite::connect_async_with_config(request, Some(config), false);
        let (mut socket, _) = tokio::time::timeout_at(deadline, connecting)
            .await
            .map_err(|_| VlaError::new("timeout", "no websocket handshake in time"))?
            .map_err(|e| VlaError::new("disconnected", handshake_error(e)))?;
        let first = tokio::time::timeout_at(deadline, socket.next())
            .await
            .map_err(|_| VlaError::new("timeout", "the server sent no metadata frame"))?;
        self.metadata = match first {
            Some(Ok(Message::Binary(b))) => wire::parse(&b)
                .map(|v| wire::to_json(&v))
                .map_err(|e| VlaError::malformed("metadata", e.message))?,
            Some(Ok(Message::Text(t))) => {
                return Err(VlaError::new(
                    "error_reply",
                    format!("instead of metadata: {t}"),
                ));
            }
            Some(Ok(other)) => {
                return Err(VlaError::malformed(
                    "metadata",
                    format!("expected a binary frame, found {other:?}"),
                ));
            }
            Some(Err(e)) => return Err(VlaError::new("disconnected", e.to_string())),
            None => return Err(VlaError::new("disconnected", "closed before its metadata")),
        };
        self.socket = Some(socket);
        self.connections += 1;
        Ok(())
    }
}

fn handshake_error(e: tungstenite::Error) -> String {
    match e {
        tungstenite::Error::Http(r) => {
            let status = r.status();
            if status.as_u16() == 401 || status.as_u16() == 403 {
                format!("the server refused the connection ({status}): check --vla-api-key")
            } else {
                format!("the server refused the websocket ({status})")
            }
        }
        other => other.to_string(),
    }
}

impl Vla for OpenpiVla {
    async fn infer(&mut self, obs: &Observation, prompt: &str) -> Result<Reply, VlaError> {
        if self.socket.is_none() {
            let deadline = tokio::time::Instant::now() + self.opts.connect_timeout;
            self.open(deadline).await?;
        }
        let id = format!(
            "{}:{}",
            self.opts.client,
            self.ids.fetch_add(1, Ordering::Relaxed)
        );
        let payload = match to_chw(obs) {
            Some(chw) => wire::encode_request(&chw, Some(prompt), Some(&id)),
            None => wire::encode_request(obs, Some(prompt), Some(&id)),
        };
        // Taken out while the request is in flight: if this future is dropped before the
        // reply was read, the connection is gone and the next request opens another.
        let mut socket = self.socket.take().expect("connected above");
        socket
            .send(Message::Binary(payload.into()))
            .await
            .map_err(|e| VlaError::new("disconnected", e.to_string()))?;
        loop {
            match socket.next().await {
                Some(Ok(Message::Binary(b))) => {
                    // One frame answered one frame: the connection is in step, whatever the
                    // frame holds, unless it answers another request.
                    let reply = wire::decode_reply(&b, self.dof)
                        .map(|(r, _)| r)
                        .map_err(|e| VlaError::malformed(&e.field, e.message));
                    let reply = reply.and_then(|r| answers(&r, &id).map(|()| r));
                    if !matches!(&reply, Err(e) if e.kind == "wrong_reply") {
                        self.socket = Some(socket);
                    }
                    return reply;
                }
                // The server's traceback; it closes the connection after it.
                Some(Ok(Message::Text(t))) => {
                    return Err(VlaError::new("error_reply", t.trim_end().to_owned()));
                }
                Some(Ok(Message::Close(frame))) => {
                    let why = frame.map_or_else(
                        || "closed".to_owned(),
                        |f| format!("closed ({}: {})", u16::from(f.code), f.reason),
                    );
                    return Err(VlaError::new("disconnected", why));
                }
                Some(Ok(_)) => continue,
                Some(Err(e)) => return Err(VlaError::new("disconnected", e.to_string())),
                None => {
                    return Err(VlaError::new(
                        "disconnected",
                        "the server closed the connection",
                    ));
                }
            }
        }
    }

    /// A connection of its own (opened at the first request): lock-step frames carry no
    /// request id, so concurrent requests need one connection each.
    fn another(&self) -> Option<Self> {
        Some(OpenpiVla {
            opts: self.opts.clone(),
            host: self.host.clone(),
            port: self.port,
            dof: self.dof,
            socket: None,
            metadata: self.metadata.clone(),
            connections: 0,
            ids: self.ids.clone(),
        })
    }
}

/// Whether `reply` answers the request `id`: a reply that echoes another request's id is
/// refused (a fault, never actions), and the connection it came on, out of step, is dropped.
/// A reply without an id is taken: an unmodified openpi server echoes nothing.
fn answers(reply: &Reply, id: &str) -> Result<(), VlaError> {
    match reply.extra.get(wire::REQUEST_ID_KEY) {
        None => Ok(()),
        Some(serde_json::Value::String(echoed)) if echoed == id => Ok(()),
        Some(serde_json::Value::String(echoed)) => Err(VlaError {
            kind: "wrong_reply".into(),
            field: Some(wire::REQUEST_ID_KEY.into()),
            message: format!("the reply answers request {echoed}, not {id}: refused"),
        }),
        Some(other) => Err(VlaError::malformed(
            wire::REQUEST_ID_KEY,
            format!("expected the request's id as a string, found {other}"),
        )),
    }
}

/// The observation with HWC camera images made CHW, as openpi's ALOHA example sends them;
/// `None` when they all are CHW already.
fn to_chw(obs: &Observation) -> Option<Observation> {
    let hwc = |shape: &[usize]| matches!(shape, [_, _, 3]) && shape[0] != 3;
    if !obs.images.iter().any(|i| hwc(&i.shape)) {
        return None;
    }
    let images = obs
        .images
        .iter()
        .map(|img| {
            if !hwc(&img.shape) {
                return img.clone();
            }
            let (h, w) = (img.shape[0], img.shape[1]);
            let mut data = vec![0u8; 3 * h * w];
            for (i, px) in img.data.chunks_exact(3).enumerate() {
                for (c, v) in px.iter().enumerate() {
                    data[c * h * w + i] = *v;
                }
            }
            crate::exec::Image {
                name: img.name.clone(),
                shape: vec![3, h, w],
                data: data.into(),
            }
        })
        .collect();
    Some(Observation {
        state: obs.state.clone(),
        images,
    })
}

impl OpenpiVla {
    /// `host:port`, for messages.
    pub fn address(&self) -> String {
        format!("{}:{}", self.host, self.port)
    }
}

/// Host and port of a `ws://` URL.
fn host_port(url: &str) -> Result<(String, u16), OpenpiError> {
    let bad = |why: &str| OpenpiError::Url {
        url: url.to_owned(),
        why: why.to_owned(),
    };
    let rest = match url.split_once("://") {
        Some(("ws", rest)) => rest,
        Some(("wss", _)) => {
            return Err(bad(
                "wss:// is not supported; reach the server over ws:// (a tunnel or a TLS-terminating proxy)",
            ));
        }
        _ => return Err(bad("expected ws://HOST:PORT")),
    };
    let authority = rest.split('/').next().unwrap_or(rest);
    let (host, port) = match authority.rsplit_once(':') {
        Some((h, p)) => (
            h.trim_start_matches('[').trim_end_matches(']'),
            p.parse::<u16>()
                .map_err(|_| bad("the port is not a number"))?,
        ),
        None => (authority, 80),
    };
    if host.is_empty() {
        return Err(bad("no host"));
    }
    Ok((host.to_owned(), port))
}

/// Waits until `GET /healthz` answers 200, or the server answers HTTP at all without one (an
/// older openpi), by `deadline`.
async fn wait_healthy(host: &str, port: u16, deadline: tokio::time::Instant) -> Result<(), String> {
    loop {
        let attempt = async {
            let mut s = TcpStream::connect((host, port))
                .await
                .map_err(|e| format!("cannot connect: {e}"))?;
            let req = format!(
                "GET /healthz HTTP/1.1\r\nHost: {host}:{port}\r\nConnection: close\r\n\r\n"
            );
            s.write_all(req.as_bytes())
                .await
                .map_err(|e| e.to_string())?;
            let mut buf = [0u8; 64];
            let n = s.read(&mut buf).await.map_err(|e| e.to_string())?;
            let head = String::from_utf8_lossy(&buf[..n]).into_owned();
            if head.starts_with("HTTP/") {
                Ok(())
            } else {
                Err(format!("not an HTTP answer: {head:?}"))
            }
        };
        let left = deadline.saturating_duration_since(tokio::time::Instant::now());
        let last = match tokio::time::timeout(left.min(Duration::from_secs(2)), attempt).await {
            Ok(Ok(())) => return Ok(()),
            Ok(Err(e)) => e,
            Err(_) => "no answer to GET /healthz".into(),
        };
        if tokio::time::Instant::now() + Duration::from_millis(100) >= deadline {
            return Err(last);
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_give_host_and_port() {
        assert_eq!(
            host_port("ws://127.0.0.1:8000").unwrap(),
            ("127.0.0.1".to_owned(), 8000)
        );
        assert_eq!(
            host_port("ws://gpu-box:9000/policy").unwrap(),
            ("gpu-box".to_owned(), 9000)
        );
        assert_eq!(
            host_port("ws://[::1]:8000").unwrap(),
            ("::1".to_owned(), 8000)
        );
        assert!(host_port("http://x:1").is_err());
        assert!(
            host_port("wss://x:1")
                .unwrap_err()
                .to_string()
                .contains("wss")
        );
        assert!(host_port("ws://x:port").is_err());
    }

    #[test]
    fn hwc_images_are_sent_chw() {
        let img = crate::exec::Image {
            name: "cam_high".into(),
            shape: vec![1, 2, 3],
            // Two pixels: (1, 2, 3) and (4, 5, 6).
            data: vec![1, 2, 3, 4, 5, 6].into(),
        };
        let obs = Observation {
            state: vec![0.0],
            images: vec![img],
        };
        let chw = to_chw(&obs).unwrap();
        assert_eq!(chw.images[0].shape, [3, 1, 2]);
        assert_eq!(&chw.images[0].data[..], [1, 4, 2, 5, 3, 6]);
        assert!(to_chw(&chw).is_none());
    }

    #[test]
    fn a_request_id_is_sent_and_only_a_reply_to_it_is_taken() {
        let obs = Observation {
            state: vec![0.5],
            images: vec![],
        };
        let sent = wire::to_json(
            &wire::parse(&wire::encode_request(&obs, Some("Pick"), Some("lab/r1:7"))).unwrap(),
        );
        assert_eq!(sent["request_id"], "lab/r1:7");
        assert_eq!(sent["prompt"], "Pick");
        let reply = |id: Option<serde_json::Value>| {
            let mut extra = serde_json::Map::new();
            if let Some(id) = id {
                extra.insert("request_id".into(), id);
            }
            Reply {
                actions: crate::exec::Actions {
                    horizon: 1,
                    dof: 1,
                    data: vec![0.0],
                },
                p: Some(0.5),
                features: None,
                outputs: Default::default(),
                extra,
            }
        };
        assert!(answers(&reply(Some("lab/r1:7".into())), "lab/r1:7").is_ok());
        // An unmodified openpi server echoes nothing.
        assert!(answers(&reply(None), "lab/r1:7").is_ok());
        let e = answers(&reply(Some("lab/r2:7".into())), "lab/r1:7").unwrap_err();
        assert_eq!(
            (e.kind.as_str(), e.field.as_deref()),
            ("wrong_reply", Some("request_id"))
        );
        assert!(
            e.message.contains("lab/r2:7") && e.message.contains("lab/r1:7"),
            "{}",
            e.message
        );
        let e = answers(&reply(Some(7.into())), "lab/r1:7").unwrap_err();
        assert_eq!(e.kind, "malformed");
    }
}
