//! The built-in simulator: a seeded, deterministic robot and VLA on virtual time.
//!
//! A [`World`] holds one *item* per stage (the gummies, each kinder, ...) with hidden progress.
//! The [`SimVla`] picks the item its prompt is about (the first one of that prompt not yet done),
//! and answers with a chunk of actions and a `p` that stays near 1 while the item is in
//! progress and falls near 0 once it is done, with configurable noise, spurious dips and
//! faults. The [`SimRobot`] advances the active item's progress by one step per executed
//! action at the control rate; a stalled item stops progressing. Inference, actions and homing
//! advance the [`SimClock`], never the wall clock — unless the clock is paced (beside a real
//! peer), when they take their time on the wall clock. [`Stepped`] puts real peers on the
//! same virtual time (a simulated robot behind a driver, `seqrun run --clock steps`).
//!
//! Invariants: the same [`SimConfig`] (seed included) and the same calls give the same replies
//! and, on virtual time, the same times, bit for bit. The simulator records ground truth as `truth`
//! events (an item done; an item left undone) and in each reply's `sim` field, but it never
//! looks at the executor's thresholds: it only knows what a real robot and model would.

//!
//! The layout: [`world`] holds the scene and its ground truth, [`vla`] and [`robot`] what the
//! model and the robot do to it, [`clock`] virtual time, [`config`] the simulator's settings,
//! [`stepped`] real peers on virtual time; the wiring of a run (and of a resumed one) here.

mod clock;
mod config;
mod robot;
mod stepped;
#[cfg(test)]
mod tests;
mod vla;
mod world;

use std::sync::{Arc, Mutex};
use std::time::Duration;

use crate::compile::TaskGraph;
use crate::trace::{Event, Tracer};
pub use clock::*;
pub use config::*;
pub use robot::*;
pub use stepped::*;
pub use vla::*;
pub use world::{Truth, World, item_names};

/// A simulated VLA, robot and clock over one world.
pub struct Sim {
    pub world: World,
    pub vla: SimVla,
    pub robot: SimRobot,
    pub clock: SimClock,
}

impl Sim {
    pub fn new(graph: &TaskGraph, cfg: SimConfig, tracer: Option<Tracer>) -> Self {
        Sim::with_clock(graph, cfg, tracer, SimClock::default())
    }

    /// A simulator (virtual time) whose scene is where an `earlier` run left it, for a run
    /// that resumes it. When the resumed run takes the earlier one up at the start of a stage
    /// attempt, the earlier run is simulated again, unrecorded, up to that start: the
    /// simulator is deterministic, so its items, its model's random draws and its scene clock
    /// are then exactly where the uninterrupted run had them, and a resumed run on the
    /// simulator gets the replies the uninterrupted one got. Elsewhere (in a region, at a
    /// confirmation) the items the earlier run completed are marked done and the scene's clock
    /// goes on from where the run is taken up.
    pub async fn resumed(
        graph: &TaskGraph,
        cfg: SimConfig,
        tracer: Option<Tracer>,
        earlier: &crate::exec::Replay,
    ) -> Self {
        if let Some(k) = earlier.live_stage() {
            let sim = Sim::new(graph, cfg.clone(), None);
            let (tx, rx) = tokio::sync::watch::channel(None);
            let reached = Arc::new(Mutex::new(None));
            let sink = StopAtStage {
                k,
                seen: 0,
                tx,
                reached: reached.clone(),
            };
            let clock = sim.clock.clone();
            let mut ex = crate::exec::Executor::new(
                graph,
                sim.vla,
                sim.robot,
                clock,
                Tracer::new().with(sink),
            )
            .with_stop(rx);
            let _ = ex.run(crate::exec::RunInfo::default()).await;
            let (vla, robot) = ex.into_parts();
            let at = *reached.lock().unwrap_or_else(|p| p.into_inner());
            if let Some(at) = at {
                sim.clock.rebase();
                {
                    let mut w = sim.world.lock();
                    w.scene_from = at;
                    w.tracer = tracer;
                }
                return Sim {
                    world: sim.world,
                    vla,
                    robot,
                    clock: sim.clock,
                };
            }
        }
        let sim = Sim::new(graph, cfg, tracer);
        sim.world.resume(earlier);
        sim
    }

    /// A simulator on the given clock (a [`SimClock::paced`] one beside real peers).
    pub fn with_clock(
        graph: &TaskGraph,
        cfg: SimConfig,
        tracer: Option<Tracer>,
        clock: SimClock,
    ) -> Self {
        let world = World::new(graph, cfg, clock.clone(), tracer);
        Sim {
            vla: SimVla::new(world.clone()),
            robot: SimRobot(world.clone()),
            world,
            clock,
        }
    }
}

/// Runs a task on the simulator: the same executor as on a robot, with the simulated VLA,
/// robot and clock. `info.sim` and `info.seed` are filled in from `cfg`.
pub async fn run(
    graph: &TaskGraph,
    cfg: SimConfig,
    tracer: Tracer,
    mut info: crate::exec::RunInfo,
    stop: Option<tokio::sync::watch::Receiver<Option<crate::exec::StopRequest>>>,
) -> Result<(crate::exec::RunResult, Truth), crate::exec::ExecError> {
    info.seed = Some(cfg.seed);
    info.sim = Some(serde_json::to_value(&cfg).expect("the config is JSON"));
    if info.vla.is_empty() {
        info.vla = "sim".into();
    }
    if info.robot.is_empty() {
        info.robot = "sim".into();
    }
    let sim = match &info.replay {
        Some(r) => Sim::resumed(graph, cfg, Some(tracer.clone()), r).await,
        None => Sim::new(graph, cfg, Some(tracer.clone())),
    };
    let mut ex = crate::exec::Executor::new(graph, sim.vla, sim.robot, sim.clock, tracer);
    if let Some(stop) = stop {
        ex = ex.with_stop(stop);
    }
    let result = ex.run(info).await?;
    Ok((result, sim.world.truth()))
}

/// Stops a run at the start of the `k`-th stage attempt of its own walk, noting its time.
struct StopAtStage {
    k: usize,
    seen: usize,
    tx: tokio::sync::watch::Sender<Option<crate::exec::StopRequest>>,
    reached: Arc<Mutex<Option<Duration>>>,
}

impl crate::trace::TraceSink for StopAtStage {
    fn record(&mut self, event: &Event, _: &str) -> std::io::Result<()> {
        if let Event::StageStarted {
            t_ms, branch: None, ..
        } = event
        {
            self.seen += 1;
            if self.seen == self.k {
                *self.reached.lock().unwrap_or_else(|p| p.into_inner()) =
                    Some(Duration::from_secs_f64(t_ms / 1000.0));
                let _ = self
                    .tx
                    .send(Some(crate::exec::StopRequest::Interrupt("resume".into())));
            }
        }
        Ok(())
    }
}
