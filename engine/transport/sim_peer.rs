//! `seqrun sim serve`: the simulator's VLA and robot as zenoh peers, for running the engine and
//! the simulator as separate processes or on separate machines.
//!
//! The VLA and the robot each answer their own queries one at a time, in arrival order, and
//! concurrently with each other, as a model server and a robot driver would. A synchronous run
//! against the served simulator thus gives the same replies as the in-process one for the same
//! seed. Paced (the default), the simulator's actions, homing and inferences take their time on
//! the wall clock. The ground truth the simulator records travels back in the replies
//! (`seqrun_events`) and lands in the engine's trace.

use std::sync::{Arc, Mutex};

use bytes::Bytes;
use zenoh::query::Query;

use super::peer::{PeerError, PeerOptions, key, open};
use super::wire;
use crate::compile::TaskGraph;
use crate::exec::{Robot, Vla};
use crate::sim::{Pace, Sim, SimClock, SimConfig};
use crate::trace::{Event, TraceSink, Tracer};

/// Collects the simulator's events until the next reply carries them.
#[derive(Clone, Default)]
struct Pending(Arc<Mutex<Vec<serde_json::Value>>>);

impl Pending {
    fn take(&self) -> Vec<serde_json::Value> {
        std::mem::take(&mut *self.0.lock().unwrap_or_else(|p| p.into_inner()))
    }
}

impl TraceSink for Pending {
    fn record(&mut self, event: &Event, _: &str) -> std::io::Result<()> {
        let v = serde_json::to_value(event).map_err(std::io::Error::other)?;
        self.0.lock().unwrap_or_else(|p| p.into_inner()).push(v);
        Ok(())
    }
}

fn payload(q: &Query) -> Bytes {
    q.payload()
        .map(|p| Bytes::from(p.to_bytes().into_owned()))
        .unwrap_or_default()
}

/// Answers a query: its reply, or an error reply already encoded.
async fn answer<B: Into<zenoh::bytes::ZBytes>>(q: &Query, result: Result<B, Vec<u8>>) {
    // A peer that went away cannot be answered; the next query goes on.
    let _ = match result {
        Ok(bytes) => q.reply(q.key_expr().clone(), bytes).await,
        Err(error) => q.reply_err(error).await,
    };
}

fn bad(e: wire::WireError) -> Vec<u8> {
    malformed(&e.to_string())
}

fn malformed(message: &str) -> Vec<u8> {
    wire::encode_error("malformed", message)
}

/// Serves until `shutdown` resolves. `ready` is called once every queryable is declared.
/// Which half of the simulator `serve` answers for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Serving {
    /// The VLA and the robot.
    #[default]
    Both,
    /// The robot only (beside a real VLA server on the same prefix).
    Robot,
    /// The VLA only (beside a real robot driver).
    Vla,
}

#[allow(clippy::too_many_arguments)]
pub async fn serve(
    graph: &TaskGraph,
    cfg: SimConfig,
    pace: Pace,
    opts: &PeerOptions,
    serving: Serving,
    ready: impl FnOnce(),
    shutdown: impl std::future::Future<Output = ()>,
) -> Result<(), PeerError> {
    let session = open(opts).await?;
    let zerr = |e: zenoh::Error| PeerError::Zenoh(e.to_string());
    let p = &opts.prefix;
    // The keys of the half that is not served get no queryable (another peer answers them).
    let (vla_key, robot_key) = match serving {
        Serving::Both => ("vla/infer", "robot"),
        Serving::Robot => ("vla/infer-not-served", "robot"),
        Serving::Vla => ("vla/infer", "robot-not-served"),
    };
    let infer = session
        .declare_queryable(key(p, vla_key))
        .await
        .map_err(zerr)?;
    let observe = session
        .declare_queryable(key(p, &format!("{robot_key}/observe")))
        .await
        .map_err(zerr)?;
    let execute = session
        .declare_queryable(key(p, &format!("{robot_key}/execute")))
        .await
        .map_err(zerr)?;
    let stop = session
        .declare_queryable(key(p, &format!("{robot_key}/stop")))
        .await
        .map_err(zerr)?;
    let home = session
        .declare_queryable(key(p, &format!("{robot_key}/home")))
        .await
        .map_err(zerr)?;
    let pending = Pending::default();
    // Paced, the served simulator takes the time a robot and a model would, on the wall clock.
    let clock = SimClock::for_pace(pace, tokio::time::Instant::now());
    let tracer = Tracer::new().with(pending.clone());
    let Sim {
        mut vla, mut robot, ..
    } = Sim::with_clock(graph, cfg, Some(tracer), clock);
    let dof = graph.robot.dof;
    ready();
    // Concurrent (see the module doc), so a pipelined engine's inference overlaps its actions.
    let models = async {
        while let Ok(q) = infer.recv_async().await {
            let r = match wire::decode_observation(&payload(&q)) {
                Err(e) => Err(bad(e)),
                Ok((_, None)) => Err(malformed("prompt: missing")),
                Ok((obs, Some(prompt))) => match vla.infer(&obs, &prompt).await {
                    Ok(reply) => Ok(wire::encode_reply(&reply, &pending.take())),
                    Err(e) => Err(wire::encode_error(&e.kind, &e.message)),
                },
            };
            answer(&q, r).await;
        }
    };
    let robots = async {
        loop {
            tokio::select! {
                Ok(q) = observe.recv_async() => {
                    let r = match robot.observe().await {
                        Ok(obs) => Ok(super::peer::observation_payload(&obs, None)),
                        Err(e) => Err(wire::encode_robot_error(&e)),
                    };
                    answer(&q, r).await;
                }
                Ok(q) = execute.recv_async() => {
                    let r = match wire::decode_execute(&payload(&q)) {
                        Err(e) => Err(bad(e)),
                        Ok(wire::Command::Execute { actions, dof: d, frames: None, .. }) if d == dof => {
                            match robot.execute(&actions, d).await {
                                Ok(()) => Ok(wire::encode_ack(&pending.take())),
                                Err(e) => Err(wire::encode_robot_error(&e)),
                            }
                        }
                        // Recorded: a frame per row, observed just before it, labelled by the
                        // simulator's ground truth.
                        Ok(wire::Command::Execute { actions, dof: d, frames: Some(rows), stages }) if d == dof => {
                            match robot.execute_labelled(&actions, d, &rows, &stages).await {
                                Ok(frames) => Ok(wire::encode_frames(&pending.take(), &frames, &stages)),
                                Err(e) => Err(wire::encode_robot_error(&e)),
                            }
                        }
                        Ok(_) => Err(malformed(&format!("actions.shape: expected [N, {dof}]"))),
                    };
                    answer(&q, r).await;
                }
                Ok(q) = stop.recv_async() => {
                    let r = match robot.stop().await {
                        Ok(()) => Ok(wire::encode_ack(&pending.take())),
                        Err(e) => Err(wire::encode_robot_error(&e)),
                    };
                    answer(&q, r).await;
                }
                Ok(q) = home.recv_async() => {
                    // Going home takes its time on its own task: an arm homes while the other
                    // arm's actions keep coming (per-arm homing in a parallel region).
                    let (mut robot, pending) = (robot.clone(), pending.clone());
                    tokio::spawn(async move {
                        let r = match wire::decode_home(&payload(&q)) {
                            Err(e) => Err(bad(e)),
                            Ok(wire::Command::Home { pose, dims }) => {
                                let homed = match dims {
                                    Some(dims) => robot.home_dims(&pose, &dims).await,
                                    None => robot.home(&pose).await,
                                };
                                match homed {
                                    Ok(()) => Ok(wire::encode_ack(&pending.take())),
                                    Err(e) => Err(wire::encode_robot_error(&e)),
                                }
                            }
                            Ok(_) => Err(malformed("pose: missing")),
                        };
                        answer(&q, r).await;
                    });
                }
                else => break,
            }
        }
    };
    tokio::select! {
        _ = shutdown => {}
        _ = async { tokio::join!(models, robots) } => {}
    }
    let _ = session.close().await;
    Ok(())
}
