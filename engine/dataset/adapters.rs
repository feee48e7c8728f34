//! The adapters a recorded run goes through: [`RecordingRobot`] hands the recorder every
//! executed step (and its frame), [`RecordingVla`] the features of each reply.

use super::*;

/// The robot, with every executed step recorded, each row with the observation it was executed
/// from. A robot that [`Robot::records_frames`] (a zenoh driver: it renders as it steps) returns
/// them with the chunk's execution, labelled by its own ground truth where it has one; any
/// other executes each row on its own (the first row's observation is the one the chunk was
/// asked with; each later one is observed just before its row). The frames of a chunk are kept
/// once it was executed whole, as the trace counts executed steps.
pub struct RecordingRobot<R> {
    pub(super) inner: R,
    pub(super) recorder: Recorder,
    pub(super) last: Option<Observation>,
}

impl<R: Robot + Send> Robot for RecordingRobot<R> {
    async fn observe(&mut self) -> Result<Observation, RobotError> {
        let obs = self.inner.observe().await?;
        self.last = Some(obs.clone());
        Ok(obs)
    }

    async fn execute(&mut self, actions: &[f32], dof: usize) -> Result<(), RobotError> {
        let err = |e: io::Error| RobotError::new("record", e.to_string());
        // Kept only when the whole chunk was executed: a chunk cut short (a fault, a stop)
        // is not in the trace's count of executed steps either.
        let rows = actions.len() / dof.max(1);
        let plan = self.recorder.plan(rows);
        let row_of = |i: usize| &actions[i * dof..(i + 1) * dof];
        let mut frames = Vec::new();
        if self.inner.records_frames() {
            // The driver renders as it steps: the frames come with the execution, and
            // recording costs the run no round trip.
            if plan.stages.is_empty() {
                return self.inner.execute(actions, dof).await;
            }
            self.last = None;
            let recording = crate::exec::Recording {
                stages: &plan.stages,
                rows: &plan.rows,
            };
            let got = self.inner.execute_recorded(actions, dof, recording).await?;
            for (f, &i) in got.iter().zip(&plan.rows) {
                self.recorder
                    .frames(&plan, i, &f.obs, row_of(i), &f.labels, &mut frames)
                    .map_err(err)?;
            }
            self.recorder.commit(&plan, frames, rows);
            return Ok(());
        }
        for (i, row) in actions.chunks_exact(dof.max(1)).enumerate() {
            if plan.rows.contains(&i) {
                let obs = match self.last.take() {
                    Some(o) => o,
                    None => self.inner.observe().await?,
                };
                self.recorder
                    .frames(&plan, i, &obs, row, &[], &mut frames)
                    .map_err(err)?;
            } else {
                self.last = None;
            }
            self.inner.execute(row, dof).await?;
        }
        self.recorder.commit(&plan, frames, rows);
        Ok(())
    }

    async fn stop(&mut self) -> Result<(), RobotError> {
        self.last = None;
        self.inner.stop().await
    }

    async fn home(&mut self, pose: &[f32]) -> Result<(), RobotError> {
        self.last = None;
        self.inner.home(pose).await
    }

    // Recording does not change the run: an arm goes home as it would unrecorded.
    async fn home_dims(&mut self, pose: &[f32], dims: &[usize]) -> Result<(), RobotError> {
        self.last = None;
        self.inner.home_dims(pose, dims).await
    }

    fn split(&self) -> Option<Self> {
        Some(RecordingRobot {
            inner: self.inner.split()?,
            recorder: self.recorder.clone(),
            last: None,
        })
    }
}

/// The VLA, with the latest reply's features kept for the frames its chunk becomes.
pub struct RecordingVla<V> {
    pub(super) inner: V,
    pub(super) recorder: Recorder,
}

impl<V: Vla + Send> Vla for RecordingVla<V> {
    async fn infer(&mut self, obs: &Observation, prompt: &str) -> Result<Reply, VlaError> {
        let r = self.inner.infer(obs, prompt).await?;
        if let Some(f) = &r.features {
            self.recorder
                .lock()
                .features
                .insert(prompt.to_owned(), f.clone());
        }
        Ok(r)
    }
}
