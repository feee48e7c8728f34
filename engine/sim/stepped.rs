//! Real peers on virtual time (`seqrun run --clock steps`): a simulated robot behind a driver
//! (the MuJoCo ALOHA one) whose physics steps only when asked, run so that the run is the
//! same again.
//!
//! On the wall clock such a run depends on how long each request takes: a timeout counts the
//! seconds the driver took to step, not the simulated ones, and in a parallel region what one
//! arm does while the other waits for its reply is as many rows as the wall clock let through.
//! Wrapped in [`Stepped`], every request to a peer holds the virtual [`SimClock`] where it is
//! until it is answered ([`SimClock::hold`]: it takes no virtual time, and no wait jumps and no
//! control step of the region's merger goes ahead meanwhile), the requests go to the peers one
//! at a time in the order they are made, and each row the robot executed moves it one control
//! period. Time is then the robot's executed rows; an inference takes
//! none, and neither does a homing (the driver's own time for it is its business), which holds
//! the other arm of a region still: the robot is never [`Robot::split`], since the driver would
//! interleave two requests' physics steps as the wall clock let it.
//!
//! Invariants: nothing but an executed row moves the clock, or a wait that nothing in flight
//! holds back; a request in flight is answered before the clock moves; no two requests to the
//! peers are in flight at once. A pipelined stage's request is therefore answered before its
//! next row goes out: it asks again at every row. Not yet: two requests made at the same instant
//! (an arm's homing through the merger, the other arm's inference) take the lane in the order
//! they were made, which an extra wake-up of the task by a reply can change, so rarely the two
//! branches' events at one instant, and what the driver does, come in the other order.

use super::*;
use crate::exec::{Frame, Recording};

/// The virtual time of one run on `--clock steps` and its one lane to the peers: every
/// [`Stepped`] made from it shares both.
#[derive(Debug, Clone)]
pub struct Steps {
    clock: SimClock,
    period: Duration,
    /// One request to a peer at a time: two in flight at once (an arm's homing and the other
    /// arm's inference, whose expert reads the scene) would meet in whichever order the network
    /// let them, and the run would depend on it. Taken in the order the requests are made,
    /// which on one task is nearly always the same (see the module's last paragraph).
    one: Arc<tokio::sync::Mutex<()>>,
}

impl Steps {
    /// Virtual time on `clock` (a virtual one: on a paced clock the holds do nothing), a row
    /// taking `period` (one over the robot's control rate).
    pub fn new(clock: SimClock, period: Duration) -> Self {
        Steps {
            clock,
            period,
            one: Arc::new(tokio::sync::Mutex::new(())),
        }
    }

    /// `inner` on this time.
    pub fn wrap<T>(&self, inner: T) -> Stepped<T> {
        Stepped {
            inner,
            steps: self.clone(),
        }
    }

    /// Holds the clock, then waits for the lane: the hold covers the wait, so no wait jumps
    /// while a request is queued.
    async fn request(&self) -> (Hold, tokio::sync::OwnedMutexGuard<()>) {
        let held = self.clock.hold();
        let lane = self.one.clone().lock_owned().await;
        (held, lane)
    }
}

/// A VLA or a robot whose every request holds the clock until it is answered, one request to
/// the peers at a time; a robot's executed rows move it one period each.
#[derive(Debug, Clone)]
pub struct Stepped<T> {
    inner: T,
    steps: Steps,
}

impl<V: Vla> Vla for Stepped<V> {
    async fn infer(&mut self, obs: &Observation, prompt: &str) -> Result<Reply, VlaError> {
        let _held = self.steps.request().await;
        self.inner.infer(obs, prompt).await
    }

    fn another(&self) -> Option<Self> {
        self.inner.another().map(|inner| self.steps.wrap(inner))
    }
}

impl<R: Robot> Stepped<R> {
    fn moved(&self, rows: usize) {
        self.steps.clock.advance(self.steps.period * rows as u32);
    }
}

impl<R: Robot> Robot for Stepped<R> {
    async fn observe(&mut self) -> Result<Observation, RobotError> {
        let _held = self.steps.request().await;
        self.inner.observe().await
    }

    async fn execute(&mut self, actions: &[f32], dof: usize) -> Result<(), RobotError> {
        let _held = self.steps.request().await;
        let res = self.inner.execute(actions, dof).await;
        if res.is_ok() {
            self.moved(actions.len() / dof.max(1));
        }
        res
    }

    async fn stop(&mut self) -> Result<(), RobotError> {
        let _held = self.steps.request().await;
        self.inner.stop().await
    }

    async fn home(&mut self, pose: &[f32]) -> Result<(), RobotError> {
        let _held = self.steps.request().await;
        self.inner.home(pose).await
    }

    async fn home_dims(&mut self, pose: &[f32], dims: &[usize]) -> Result<(), RobotError> {
        let _held = self.steps.request().await;
        self.inner.home_dims(pose, dims).await
    }

    fn records_frames(&self) -> bool {
        self.inner.records_frames()
    }

    async fn execute_recorded(
        &mut self,
        actions: &[f32],
        dof: usize,
        recording: Recording<'_>,
    ) -> Result<Vec<Frame>, RobotError> {
        let _held = self.steps.request().await;
        let res = self.inner.execute_recorded(actions, dof, recording).await;
        if res.is_ok() {
            self.moved(actions.len() / dof.max(1));
        }
        res
    }
}
