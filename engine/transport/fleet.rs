//! Every engine on one zenoh network, under a prefix (`lab` finds `lab/r1`, `lab/r2`, ...):
//! what `seqrun fleet status` and the console's fleet page show.
//!
//! A [`Fleet`] subscribes to `<prefix>/**/events` first, then asks `<prefix>/**/status` once,
//! so that an engine already running is there at once and no event between the two is lost:
//! the events that came before an engine's status reply are applied only if newer than it. An
//! engine first found by its events later (it started after the watch) is asked for its status
//! then, for its console's address. From then on each engine's [`RunStatus`] is folded from its
//! live events, as the engine folds its own.
//!
//! Invariants: watching never sends anything to an engine but the one status query; a line
//! that is not a trace event is skipped, never an error.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use zenoh::Session;

use super::peer::{PeerError, StatusReply, key};
use crate::trace::{Event, RunStatus};

/// One engine as the fleet sees it.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Engine {
    /// Its prefix, `lab/r1`.
    pub prefix: String,
    /// Its console, when it serves one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub console: Option<String>,
    #[serde(flatten)]
    pub status: RunStatus,
    /// When its latest event (or status) came.
    #[serde(skip)]
    pub seen: Instant,
}

impl Engine {
    /// Time since the run started, ms: the latest event's, plus the time since it came while
    /// the run is on.
    pub fn elapsed_ms(&self) -> f64 {
        if self.status.outcome.is_some() || self.status.task.is_empty() {
            self.status.t_ms
        } else {
            self.status.t_ms + self.seen.elapsed().as_secs_f64() * 1e3
        }
    }

    /// As `seqrun fleet status --json` and the console's `/api/fleet` give it: the status,
    /// with the elapsed time as of now.
    pub fn json(&self) -> serde_json::Value {
        let mut v = serde_json::to_value(self).expect("an engine is JSON");
        v["elapsed_ms"] = self.elapsed_ms().round().into();
        v
    }
}

/// The engines by prefix, and until the status replies are in, the events that came before.
#[derive(Default)]
struct Rows {
    engines: BTreeMap<String, Engine>,
    /// Events seen while the status query was out, by engine, with their times.
    early: Option<BTreeMap<String, Vec<(f64, Event)>>>,
}

/// The engines under a prefix, kept up to date from their events.
pub struct Fleet {
    rows: Arc<Mutex<Rows>>,
    _events: zenoh::pubsub::Subscriber<()>,
    /// Asks each engine first found by its events for its status (its console, and what it
    /// did before this watch began).
    asking: tokio::task::JoinHandle<()>,
}

impl Drop for Fleet {
    fn drop(&mut self) {
        self.asking.abort();
    }
}

impl Fleet {
    /// Watches `prefix`, asking every engine already there for its status (waiting at most
    /// `wait` for the answers).
    pub async fn watch(
        session: &Session,
        prefix: &str,
        wait: Duration,
    ) -> Result<Fleet, PeerError> {
        let rows = Arc::new(Mutex::new(Rows {
            early: Some(BTreeMap::new()),
            ..Rows::default()
        }));
        let into = rows.clone();
        let (newcomers, mut asked) = tokio::sync::mpsc::unbounded_channel::<String>();
        let ask_later = newcomers.clone();
        let events = session
            .declare_subscriber(key(prefix, "**/events"))
            .callback(move |sample| {
                let Some(engine) = sample.key_expr().as_str().strip_suffix("/events") else {
                    return;
                };
                let Ok(line) = sample.payload().try_to_string() else {
                    return;
                };
                let Ok(json) = serde_json::from_str::<serde_json::Value>(&line) else {
                    return;
                };
                let t_ms = json["t_ms"].as_f64().unwrap_or(0.0);
                let Ok(event) = serde_json::from_value::<Event>(json) else {
                    return;
                };
                let mut rows = into.lock().expect("fleet lock");
                match rows.early.as_mut() {
                    Some(early) => early
                        .entry(engine.to_owned())
                        .or_default()
                        .push((t_ms, event)),
                    None => {
                        if rows.apply(engine, &event) {
                            let _ = newcomers.send(engine.to_owned());
                        }
                    }
                }
            })
            .await
            .map_err(|e| PeerError::Zenoh(e.to_string()))?;
        // A session just opened learns the network's queryables a moment later, and a query
        // with none to go to ends at once: wait (within `wait`) until one is known.
        let querier = session
            .declare_querier(key(prefix, "**/status"))
            .timeout(wait)
            .await
            .map_err(|e| PeerError::Zenoh(e.to_string()))?;
        let deadline = Instant::now() + wait;
        while Instant::now() < deadline
            && !querier.matching_status().await.is_ok_and(|s| s.matching())
        {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let replies = querier
            .get()
            .await
            .map_err(|e| PeerError::Zenoh(e.to_string()))?;
        let mut statuses = Vec::new();
        while let Ok(reply) = replies.recv_async().await {
            let Ok(sample) = reply.result() else { continue };
            let Ok(text) = sample.payload().try_to_string() else {
                continue;
            };
            if let Ok(r) = serde_json::from_str::<StatusReply>(&text) {
                statuses.push(r);
            }
        }
        {
            let mut rows = rows.lock().expect("fleet lock");
            let mut early = rows.early.take().unwrap_or_default();
            for r in statuses {
                // The engine answers in the order it publishes: its status holds every event
                // up to its time, and the events after it come on top.
                let after = early.remove(&r.prefix).unwrap_or_default();
                let t = r.status.t_ms;
                rows.engines.insert(
                    r.prefix.clone(),
                    Engine {
                        prefix: r.prefix.clone(),
                        console: r.console,
                        status: r.status,
                        seen: Instant::now(),
                    },
                );
                for (t_ms, e) in after {
                    if t_ms > t {
                        rows.apply(&r.prefix, &e);
                    }
                }
            }
            // Engines that did not answer (yet): what their events say, and asked again.
            for (engine, events) in early {
                for (_, e) in events {
                    rows.apply(&engine, &e);
                }
                let _ = ask_later.send(engine);
            }
        }
        let (from, into) = (session.clone(), rows.clone());
        let asking = tokio::spawn(async move {
            while let Some(engine) = asked.recv().await {
                let Ok(replies) = from.get(key(&engine, "status")).timeout(wait).await else {
                    continue;
                };
                while let Ok(reply) = replies.recv_async().await {
                    let Some(r) = reply
                        .result()
                        .ok()
                        .and_then(|s| s.payload().try_to_string().ok().map(|t| t.into_owned()))
                        .and_then(|t| serde_json::from_str::<StatusReply>(&t).ok())
                    else {
                        continue;
                    };
                    let mut rows = into.lock().expect("fleet lock");
                    if let Some(row) = rows.engines.get_mut(&r.prefix) {
                        row.console = row.console.take().or(r.console);
                        // Found mid-run: what its events so far could not say (the task).
                        if row.status.task.is_empty() && r.status.t_ms >= row.status.t_ms {
                            row.status = r.status;
                        }
                    }
                }
            }
        });
        Ok(Fleet {
            rows,
            _events: events,
            asking,
        })
    }

    /// The engines, by prefix.
    pub fn engines(&self) -> Vec<Engine> {
        let rows = self.rows.lock().expect("fleet lock");
        rows.engines.values().cloned().collect()
    }
}

impl Rows {
    /// Folds one event of `engine`; whether the engine is new.
    fn apply(&mut self, engine: &str, event: &Event) -> bool {
        let new = !self.engines.contains_key(engine);
        let row = self
            .engines
            .entry(engine.to_owned())
            .or_insert_with(|| Engine {
                prefix: engine.to_owned(),
                console: None,
                status: RunStatus::default(),
                seen: Instant::now(),
            });
        row.status.apply(event);
        row.seen = Instant::now();
        new
    }
}
