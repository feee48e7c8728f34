//! Real peers on virtual time (`seqrun run --clock steps`): a simulated robot behind a driver
//! (the MuJoCo ALOHA one) whose physics steps only when asked, run so that the run is the
//! same every time.
//!
//! On the wall clock such a run depends on how long each request takes: a timeout counts the
//! seconds the driver took to step, not the simulated ones, and in a parallel region what one
//! arm does while the other waits for its reply is as many rows as the wall clock let through.
//! Wrapped in [`Stepped`], every request to a peer holds the virtual [`SimClock`] where it is
//! until it is answered ([`SimClock::hold`]: it takes no virtual time, and no wait jumps and no
//! control step of the region's merger goes ahead meanwhile), and each row the robot executed
//! moves it one control period. Time is then the robot's executed rows; an inference takes
//! none, and neither does a homing (the driver's own time for it is its business), which holds
//! the other arm of a region still: the robot is never [`Robot::split`], since the driver would
//! interleave two requests' physics steps as the wall clock let it.
//!
//! Invariants: nothing but an executed row moves the clock, or a wait that nothing in flight
//! holds back; a request in flight is answered before the clock moves. What it cannot make
//! repeatable: a pipelined stage executes rows while its request is in flight, as many as come
//! before the answer.

use super::*;
use crate::exec::{Frame, Recording};

/// A VLA or a robot whose every request holds the clock until it is answered; a robot's
/// executed rows move it one `period` each.
#[derive(Debug, Clone)]
pub struct Stepped<T> {
    inner: T,
    clock: SimClock,
    period: Duration,
}

impl<T> Stepped<T> {
    /// `inner` on `clock` (a virtual one: on a paced clock the holds do nothing), a row taking
    /// `period` (one over the robot's control rate).
    pub fn new(inner: T, clock: SimClock, period: Duration) -> Self {
        Stepped {
            inner,
            clock,
            period,
        }
    }
}

impl<V: Vla> Vla for Stepped<V> {
    async fn infer(&mut self, obs: &Observation, prompt: &str) -> Result<Reply, VlaError> {
        let _held = self.clock.hold();
        self.inner.infer(obs, prompt).await
    }

    fn another(&self) -> Option<Self> {
        self.inner
            .another()
            .map(|inner| Stepped::new(inner, self.clock.clone(), self.period))
    }
}

impl<R: Robot> Stepped<R> {
    fn moved(&self, rows: usize) {
        self.clock.advance(self.period * rows as u32);
    }
}

impl<R: Robot> Robot for Stepped<R> {
    async fn observe(&mut self) -> Result<Observation, RobotError> {
        let _held = self.clock.hold();
        self.inner.observe().await
    }

    async fn execute(&mut self, actions: &[f32], dof: usize) -> Result<(), RobotError> {
        let _held = self.clock.hold();
        let res = self.inner.execute(actions, dof).await;
        if res.is_ok() {
            self.moved(actions.len() / dof.max(1));
        }
        res
    }

    async fn stop(&mut self) -> Result<(), RobotError> {
        let _held = self.clock.hold();
        self.inner.stop().await
    }

    async fn home(&mut self, pose: &[f32]) -> Result<(), RobotError> {
        let _held = self.clock.hold();
        self.inner.home(pose).await
    }

    async fn home_dims(&mut self, pose: &[f32], dims: &[usize]) -> Result<(), RobotError> {
        let _held = self.clock.hold();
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
        let _held = self.clock.hold();
        let res = self.inner.execute_recorded(actions, dof, recording).await;
        if res.is_ok() {
            self.moved(actions.len() / dof.max(1));
        }
        res
    }
}
