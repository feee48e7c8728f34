//! The simulated robot: actions advance the world and its clock; homing releases the items
//! of the arms it covers.

use std::time::Duration;

use crate::exec::{Image, Observation, Robot, RobotError};

use super::clock::*;
use super::config::*;
use super::world::*;

/// The simulated robot.
#[derive(Clone)]
pub struct SimRobot(pub World);

impl SimRobot {
    /// Executes the rows one at a time, with the frame each of `rows` was executed from and, for
    /// each of `stages`, whether its work was still in progress then (the simulator's ground
    /// truth): what the served simulator answers to a recorded chunk. One stage: the active
    /// item's; several (a parallel region): the item each stage's branch is working on, if it
    /// is that stage's; none where no item is active.
    pub async fn execute_labelled(
        &mut self,
        actions: &[f32],
        dof: usize,
        rows: &[usize],
        stages: &[String],
    ) -> Result<Vec<crate::exec::Frame>, RobotError> {
        let mut frames = Vec::new();
        for (i, row) in actions.chunks_exact(dof.max(1)).enumerate() {
            if rows.contains(&i) {
                let obs = self.observe().await?;
                let labels = {
                    let w = self.0.lock();
                    if stages.len() > 1 {
                        stages
                            .iter()
                            .map(|s| {
                                w.active
                                    .iter()
                                    .flatten()
                                    .find(|&&i| &w.items[i].stage == s)
                                    .map(|&i| !w.items[i].done)
                            })
                            .collect()
                    } else {
                        vec![w.active[0].map(|i| !w.items[i].done)]
                    }
                };
                frames.push(crate::exec::Frame { obs, labels });
            }
            self.execute(row, dof).await?;
        }
        Ok(frames)
    }
}

impl Robot for SimRobot {
    async fn observe(&mut self) -> Result<Observation, RobotError> {
        let mut guard = self.0.lock();
        let w = &mut *guard;
        // The cameras see the item being worked on: its brightness grows with the work done
        // (up to 200), and jumps to 255 once it is done (the item is in the box). Once the
        // robot went home after it, nothing is in hand until the next item is prompted.
        let level = match w.active[0] {
            Some(i) if !w.released[0] && w.items[i].done => 255,
            Some(i) if !w.released[0] => (w.items[i].progress() * 200.0) as u8,
            _ => 0,
        };
        let (h, wd) = (w.cfg.image_height, w.cfg.image_width);
        let shape = match w.cfg.image_layout {
            ImageLayout::Chw => vec![3, h, wd],
            ImageLayout::Hwc => vec![h, wd, 3],
        };
        let images = (0..CAMERAS.len())
            .map(|c| Image {
                name: CAMERAS[c].into(),
                shape: shape.clone(),
                data: w.image(c, level),
            })
            .collect();
        Ok(Observation {
            state: w.pose.clone(),
            images,
        })
    }

    async fn execute(&mut self, actions: &[f32], dof: usize) -> Result<(), RobotError> {
        let (step, clock) = {
            let mut guard = self.0.lock();
            let w = &mut *guard;
            if dof != w.pose.len() {
                return Err(RobotError::new(
                    "bad_command",
                    format!("expected {} values per action, got {dof}", w.pose.len()),
                ));
            }
            let step = Duration::from_secs_f64(1.0 / w.cfg.control_hz);
            if !w.clock.is_paced() {
                // Virtual time: the whole chunk at once, under one lock.
                for row in actions.chunks_exact(dof) {
                    w.clock.advance(step);
                    w.apply(row);
                    if w.slipped.is_some() {
                        break;
                    }
                }
                return w.slip_reported();
            }
            (step, w.clock.clone())
        };
        // Paced: each action takes its control period on the wall clock, and the world changes
        // action by action, as an observation taken meanwhile would see it.
        let start = tokio::time::Instant::now();
        for (k, row) in actions.chunks_exact(dof).enumerate() {
            let slipped = {
                let mut w = self.0.lock();
                w.apply(row);
                w.slipped.is_some()
            };
            clock.take(start, step * (k as u32 + 1)).await;
            if slipped {
                break;
            }
        }
        self.0.lock().slip_reported()
    }

    async fn stop(&mut self) -> Result<(), RobotError> {
        let mut guard = self.0.lock();
        let w = &mut *guard;
        for l in 0..w.active.len() {
            w.stopped(l);
        }
        Ok(())
    }

    async fn home(&mut self, pose: &[f32]) -> Result<(), RobotError> {
        let (clock, homing) = self.homing();
        clock.take(tokio::time::Instant::now(), homing).await;
        let mut guard = self.0.lock();
        let w = &mut *guard;
        w.pose.clear();
        w.pose.extend_from_slice(pose);
        for l in 0..w.active.len() {
            w.homed(l);
        }
        Ok(())
    }

    async fn home_dims(&mut self, pose: &[f32], dims: &[usize]) -> Result<(), RobotError> {
        let (clock, homing) = self.homing();
        // The other arm may work meanwhile: the homing time is a wait its actions count
        // towards.
        clock.pass(tokio::time::Instant::now(), homing).await;
        let mut guard = self.0.lock();
        let w = &mut *guard;
        for &d in dims {
            if let (Some(v), Some(p)) = (pose.get(d), w.pose.get_mut(d)) {
                *p = *v;
            }
        }
        for l in 0..w.active.len() {
            let homed =
                w.active[l].is_some_and(|i| w.items[i].dims.iter().all(|d| dims.contains(d)));
            if homed {
                // The arm stopped before it went home; its stop latency counts to here.
                w.stopped(l);
                w.homed(l);
            }
        }
        Ok(())
    }

    fn split(&self) -> Option<Self> {
        Some(self.clone())
    }
}

impl SimRobot {
    pub(super) fn homing(&self) -> (SimClock, Duration) {
        let w = self.0.lock();
        (
            w.clock.clone(),
            Duration::from_secs_f64(w.cfg.home_ms / 1000.0),
        )
    }
}
