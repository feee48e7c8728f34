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
//! next row goes out: it asks again at every row. An answer is handed to its requester only
//! once the instant has settled ([`SimClock::quiet`]), so that what the rest of the task did
//! meanwhile (another branch reaching its next request, the merger taking a call) is all it can
//! do at that instant, not as much as the wall clock let through before the answer came: the
//! order of the requests, and of the events, is then the same in every run.

use std::sync::Arc;
use std::time::Duration;

use crate::exec::{Clock, Observation, Reply, Robot, RobotError, Vla, VlaError};

use super::clock::*;
use crate::exec::{Frame, Recording};

/// The virtual time of one run on `--clock steps` and its one lane to the peers: every
/// [`Stepped`] made from it shares both.
#[derive(Debug, Clone)]
pub struct Steps {
    clock: SimClock,
    period: Duration,
    /// One request to a peer at a time: two in flight at once (an arm's homing and the other
    /// arm's inference, whose expert reads the scene) would meet in whichever order the network
    /// let them, and the run would depend on it. Taken in the order the requests are made.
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

    /// Makes the request `req`: holds the clock, waits for the lane (the hold covers the wait,
    /// so no wait jumps while a request is queued), sends it, and hands its answer over once
    /// the instant has settled: everything else in the task has then gone as far as it can
    /// without the answer, whenever the answer came on the wall clock.
    async fn request<T>(&self, req: impl std::future::Future<Output = T>) -> T {
        let held = self.clock.hold();
        // Queued is a change at this instant: a settle under way must see it.
        self.clock.touch();
        let lane = self.one.clone().lock_owned().await;
        let out = req.await;
        self.clock.quiet().await;
        drop(lane);
        drop(held);
        out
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
        self.steps.request(self.inner.infer(obs, prompt)).await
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
    crate::exec::forward_robot!(inner through steps.request: observe, stop, home, home_dims);
    crate::exec::forward_robot!(inner: records_frames);

    async fn execute(&mut self, actions: &[f32], dof: usize) -> Result<(), RobotError> {
        let res = self.steps.request(self.inner.execute(actions, dof)).await;
        if res.is_ok() {
            self.moved(actions.len() / dof.max(1));
        }
        res
    }

    async fn execute_recorded(
        &mut self,
        actions: &[f32],
        dof: usize,
        recording: Recording<'_>,
    ) -> Result<Vec<Frame>, RobotError> {
        let res = self
            .steps
            .request(self.inner.execute_recorded(actions, dof, recording))
            .await;
        if res.is_ok() {
            self.moved(actions.len() / dof.max(1));
        }
        res
    }
}
