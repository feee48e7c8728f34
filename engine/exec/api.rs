//! The executor's public types: what the VLA answers, what the robot observes, the traits
//! [`Vla`], [`Robot`] and [`Clock`] that adapters implement, stop requests, and what a run
//! returns. Re-exported as `seqrun::exec::*`.

use super::*;

/// One camera image as the robot sent it.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub name: String,
    /// Such as `[3, 224, 224]` (CHW) or `[480, 640, 3]` (HWC).
    pub shape: Vec<usize>,
    pub data: Bytes,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// The robot's `dof` positions, optionally followed by more values it measures (a
    /// gripper's actual opening, forces): the safety rules read the positions, a detector
    /// and a recording read them all.
    pub state: Vec<f32>,
    pub images: Vec<Image>,
}

impl Observation {
    /// The state's first `dof` values, which the safety rules measure each step from; `None`
    /// when the state is shorter (the rules then measure from home).
    pub fn positions(&self, dof: usize) -> Option<&[f32]> {
        self.state.get(..dof)
    }
}

/// An action chunk: `horizon` rows of `dof` values, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Actions {
    pub horizon: usize,
    pub dof: usize,
    pub data: Vec<f32>,
}

impl Actions {
    /// The first `n` rows.
    pub fn first(&self, n: usize) -> &[f32] {
        &self.data[..n.min(self.horizon) * self.dof]
    }
}

/// What the VLA answered.
#[derive(Debug, Clone, PartialEq)]
pub struct Reply {
    pub actions: Actions,
    /// Probability that the subtask is still in progress, when the VLA computed it.
    pub p: Option<f64>,
    /// The VLA's embedding, for a completion head run in the engine.
    pub features: Option<Vec<f32>>,
    /// Named outputs beside `p` (`outputs: {bowl_full: 0.9}`): what `next` rules and
    /// any-order groups read.
    pub outputs: BTreeMap<String, f64>,
    /// Any other fields of the reply, kept for the trace.
    pub extra: serde_json::Map<String, serde_json::Value>,
}

/// A fault reported by the VLA adapter or found in its reply.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{kind}: {message}")]
pub struct VlaError {
    /// Short machine-readable kind: `no_reply`, `timeout`, `malformed`, `disconnected`.
    pub kind: String,
    /// The reply field at fault, when there is one.
    pub field: Option<String>,
    pub message: String,
}

impl VlaError {
    pub fn new(kind: &str, message: impl Into<String>) -> Self {
        VlaError {
            kind: kind.into(),
            field: None,
            message: message.into(),
        }
    }

    pub fn malformed(field: &str, message: impl Into<String>) -> Self {
        VlaError {
            kind: "malformed".into(),
            field: Some(field.into()),
            message: message.into(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{kind}: {message}")]
pub struct RobotError {
    pub kind: String,
    pub message: String,
    /// The action dimensions the error concerns (an arm's joints, a gripper); `None`: the
    /// whole robot. In a parallel region only the branches owning one of them fail.
    pub dims: Option<Vec<usize>>,
}

impl RobotError {
    pub fn new(kind: &str, message: impl Into<String>) -> Self {
        RobotError {
            kind: kind.into(),
            message: message.into(),
            dims: None,
        }
    }

    /// The same error, about these dimensions only.
    pub fn on_dims(mut self, dims: Vec<usize>) -> Self {
        self.dims = Some(dims);
        self
    }

    /// Whether it concerns any of `dims`.
    pub fn concerns(&self, dims: &[usize]) -> bool {
        self.dims
            .as_ref()
            .is_none_or(|own| own.iter().any(|d| dims.contains(d)))
    }
}

/// The model: one inference per call.
pub trait Vla: Send {
    fn infer(
        &mut self,
        obs: &Observation,
        prompt: &str,
    ) -> impl Future<Output = Result<Reply, VlaError>> + Send;

    /// Another handle to the same model, whose requests can be in flight beside this one's
    /// (the branches of a parallel region). `None`: the branches share this handle and ask
    /// one at a time.
    fn another(&self) -> Option<Self>
    where
        Self: Sized,
    {
        None
    }
}

/// One executed row as a recording saw it: the observation it was executed from, and, for each
/// stage recorded ([`Recording::stages`], in order), whether its subtask was still in progress
/// then, where the robot knows it (its own ground truth, such as a physics simulator's staged
/// reward).
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub obs: Observation,
    pub labels: Vec<Option<bool>>,
}

/// What a recording asks of a chunk: the rows to take frames before (indices into the chunk,
/// ascending), and the stage attempts the rows belong to (stage id, prompt), for a robot that
/// labels its frames: one, or in a parallel region every branch's that is running.
#[derive(Debug, Clone, Copy)]
pub struct Recording<'a> {
    pub stages: &'a [(String, String)],
    pub rows: &'a [usize],
}

/// The robot: observe, execute actions at its control rate, stop, go home.
pub trait Robot: Send {
    fn observe(&mut self) -> impl Future<Output = Result<Observation, RobotError>> + Send;
    /// Executes rows of `dof` values, returning when they were carried out.
    fn execute(
        &mut self,
        actions: &[f32],
        dof: usize,
    ) -> impl Future<Output = Result<(), RobotError>> + Send;
    /// Stops at once, holding the current position.
    fn stop(&mut self) -> impl Future<Output = Result<(), RobotError>> + Send;
    fn home(&mut self, pose: &[f32]) -> impl Future<Output = Result<(), RobotError>> + Send;

    /// Sends only the dimensions `dims` home: one arm, while the other may keep working.
    /// `pose` is the home pose for `dims` and the last commanded position elsewhere, so a robot
    /// that only homes whole poses does the right thing by [`Robot::home`].
    fn home_dims(
        &mut self,
        pose: &[f32],
        dims: &[usize],
    ) -> impl Future<Output = Result<(), RobotError>> + Send {
        let _ = dims;
        self.home(pose)
    }

    /// A second handle to the same robot, for a request beside one in progress (an arm going
    /// home while the other executes). `None`: one request at a time, so an arm going home
    /// holds the other one still meanwhile.
    fn split(&self) -> Option<Self>
    where
        Self: Sized,
    {
        None
    }

    /// Whether [`Robot::execute_recorded`] returns the frames with the rows' execution (a
    /// driver that renders its cameras as it steps), so that recording costs no round trip.
    fn records_frames(&self) -> bool {
        false
    }

    /// Executes the rows like [`Robot::execute`] and returns one [`Frame`] per row of
    /// `recording.rows`: the observation just before it. The default observes before each of
    /// them, one round trip each; a robot that [`Robot::records_frames`] returns them with its
    /// answer.
    fn execute_recorded(
        &mut self,
        actions: &[f32],
        dof: usize,
        recording: Recording<'_>,
    ) -> impl Future<Output = Result<Vec<Frame>, RobotError>> + Send {
        async move {
            let mut frames = Vec::new();
            for (i, row) in actions.chunks_exact(dof.max(1)).enumerate() {
                if recording.rows.contains(&i) {
                    frames.push(Frame {
                        obs: self.observe().await?,
                        labels: vec![None; recording.stages.len()],
                    });
                }
                self.execute(row, dof).await?;
            }
            Ok(frames)
        }
    }
}

/// Time since the run started: virtual on the simulator, the wall clock on a robot.
pub trait Clock: Clone + Send + Sync + 'static {
    fn now(&self) -> Duration;
    /// Waits `d` (on a virtual clock: advances it).
    fn sleep(&self, d: Duration) -> impl Future<Output = ()> + Send;

    /// Something happened that may lead to more work at this instant (a branch handed the
    /// merger a request): a virtual clock must not let a wait jump past it yet.
    fn touch(&self) {}

    /// Returns once nothing else is about to happen at this instant: on a virtual clock, after
    /// a poll that saw no touch and no move since the one before (every other future of the
    /// task ran and is waiting); on the wall clock at once. The merger waits for it before each
    /// control step, so that every branch whose next row is due has handed it over.
    fn settle(&self) -> impl Future<Output = ()> + Send {
        std::future::ready(())
    }
}

/// The wall clock.
#[derive(Debug, Clone)]
pub struct WallClock(tokio::time::Instant);

impl Default for WallClock {
    fn default() -> Self {
        WallClock(tokio::time::Instant::now())
    }
}

impl WallClock {
    /// The instant `now()` counts from.
    pub fn origin(&self) -> tokio::time::Instant {
        self.0
    }
}

impl Clock for WallClock {
    fn now(&self) -> Duration {
        self.0.elapsed()
    }

    async fn sleep(&self, d: Duration) {
        tokio::time::sleep(d).await;
    }
}

/// Why a run should stop early, sent by whoever owns the process (Ctrl-C, e-stop).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StopRequest {
    /// Stop, go home, finish as `interrupted` (the reason: `SIGINT`, `SIGTERM`).
    Interrupt(String),
    /// Emergency stop: stop at once, do not go home, finish as `aborted` with reason `estop`.
    /// The text says who sent it, if they said.
    Estop(String),
    /// One branch of a parallel region is stopped (its `join` was met, a sibling failed): its
    /// arm stops and goes home, and the branch ends `halted` with this reason.
    Halt(String),
    /// An operator's action, accepted (and acknowledged) where the stage loop read it.
    Operator(Operated),
}

/// What the trace's `run_started` says about the run besides the task.
#[derive(Debug, Clone, Default)]
pub struct RunInfo {
    pub file: String,
    pub file_hash: String,
    pub vla: String,
    pub robot: String,
    pub seed: Option<u64>,
    pub sim: Option<serde_json::Value>,
    /// Continues an earlier run: where it comes from, as `run_started` records it.
    pub resume: Option<trace::Resumed>,
    /// The earlier run's decisions, replayed up to where it stopped (a resumed run).
    pub replay: Option<super::Replay>,
    /// What the VLA server said of itself (openpi's metadata frame).
    pub vla_metadata: Option<serde_json::Value>,
    /// `--completion` of the run, when the stages complete on a budget rather than on `p`.
    pub completion: Option<String>,
    /// `--clock` of the run, when its time is not the wall clock (`steps`).
    pub clock: Option<String>,
}

#[derive(Debug, thiserror::Error)]
pub enum ExecError {
    /// The trace could not be written: the run was stopped, since it would go unrecorded.
    #[error(transparent)]
    Trace(#[from] TraceError),
}

/// The result of a run that produced a complete trace.
#[derive(Debug, Clone, PartialEq)]
pub struct RunResult {
    pub outcome: RunOutcome,
    pub reason: Option<String>,
    pub completed: usize,
    pub inferences: u64,
}

/// The [`Robot`] methods an adapter hands on to the robot in its field `inner` unchanged, one
/// line in its `impl Robot` instead of a method each: `forward_robot!(inner: stop, home)`.
/// With `through via.f`, each call goes through `self.via.f(future)` (virtual-time steps) and
/// `records_frames`, which makes no request, is named apart.
macro_rules! forward_robot {
    ($inner:ident through $via:ident . $f:ident: $($method:ident),+ $(,)?) => {
        $($crate::exec::forward_robot!(@one $inner [$via $f] $method);)+
    };
    ($inner:ident: $($method:ident),+ $(,)?) => {
        $($crate::exec::forward_robot!(@one $inner [] $method);)+
    };
    (@call [$via:ident $f:ident] $self:ident $call:expr) => { $self.$via.$f($call).await };
    (@call [] $self:ident $call:expr) => { $call.await };
    (@one $inner:ident $via:tt observe) => {
        async fn observe(&mut self) -> Result<$crate::exec::Observation, $crate::exec::RobotError> {
            $crate::exec::forward_robot!(@call $via self self.$inner.observe())
        }
    };
    (@one $inner:ident $via:tt execute) => {
        async fn execute(&mut self, actions: &[f32], dof: usize) -> Result<(), $crate::exec::RobotError> {
            $crate::exec::forward_robot!(@call $via self self.$inner.execute(actions, dof))
        }
    };
    (@one $inner:ident $via:tt stop) => {
        async fn stop(&mut self) -> Result<(), $crate::exec::RobotError> {
            $crate::exec::forward_robot!(@call $via self self.$inner.stop())
        }
    };
    (@one $inner:ident $via:tt home) => {
        async fn home(&mut self, pose: &[f32]) -> Result<(), $crate::exec::RobotError> {
            $crate::exec::forward_robot!(@call $via self self.$inner.home(pose))
        }
    };
    (@one $inner:ident $via:tt home_dims) => {
        async fn home_dims(&mut self, pose: &[f32], dims: &[usize]) -> Result<(), $crate::exec::RobotError> {
            $crate::exec::forward_robot!(@call $via self self.$inner.home_dims(pose, dims))
        }
    };
    (@one $inner:ident [] records_frames) => {
        fn records_frames(&self) -> bool {
            self.$inner.records_frames()
        }
    };
    (@one $inner:ident $via:tt execute_recorded) => {
        async fn execute_recorded(
            &mut self,
            actions: &[f32],
            dof: usize,
            recording: $crate::exec::Recording<'_>,
        ) -> Result<Vec<$crate::exec::Frame>, $crate::exec::RobotError> {
            $crate::exec::forward_robot!(@call $via self self.$inner.execute_recorded(actions, dof, recording))
        }
    };
}
pub(crate) use forward_robot;
