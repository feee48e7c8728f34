//! A parallel region's robot: the [`ArmRobot`] each branch's stage loop drives, and the
//! [`Merger`] that owns the real robot for the region.
//!
//! Each control step the merger sends one row: every branch that has rows to execute gives
//! the dimensions it owns, every other dimension holds its last commanded position (an arm
//! whose branch waits for a reply, goes home, finished or was halted stands still). A
//! branch's stop drops its remaining rows; its home sends that arm alone home
//! ([`Robot::home_dims`]), on a robot handle of its own when the robot has them
//! ([`Robot::split`]), so that the other arm keeps working meanwhile.
//!
//! Invariants: the merger is the only code that talks to the robot in a region; a dimension
//! is only ever moved by the branch that owns it; after a stop request (interrupt, e-stop)
//! the robot's first command is the whole-robot stop, the branches' own stops and homes
//! queued behind it; a row sent while an arm goes home holds that arm at its home pose.

use std::collections::VecDeque;
use std::future::Future;
use std::pin::Pin;
use std::task::Poll;

use tokio::sync::{mpsc, oneshot};

use super::{Clock, Observation, Reply, Robot, RobotError, Vla, VlaError};

/// What a branch asks of the robot.
pub(super) enum ArmCall {
    Observe(oneshot::Sender<Result<Observation, RobotError>>),
    Execute {
        rows: Vec<f32>,
        dof: usize,
        done: oneshot::Sender<Result<(), RobotError>>,
    },
    Stop(oneshot::Sender<()>),
    Home(oneshot::Sender<Result<(), RobotError>>),
    /// The run's stop request: the whole robot stops at once.
    StopAll,
    /// Every branch has ended: the merger finishes what it was asked and ends.
    Close,
}

fn merger_gone() -> RobotError {
    RobotError::new("disconnected", "the region's merger has ended")
}

/// Tells the clock that a request or a reply changed hands (see [`Clock::touch`]).
pub(super) type Touch = std::sync::Arc<dyn Fn() + Send + Sync>;

/// A branch's robot: every call goes to the merger.
pub(super) struct ArmRobot {
    lane: usize,
    calls: mpsc::UnboundedSender<(usize, ArmCall)>,
    touch: Touch,
}

impl ArmRobot {
    pub(super) fn new(
        lane: usize,
        calls: mpsc::UnboundedSender<(usize, ArmCall)>,
        touch: Touch,
    ) -> Self {
        ArmRobot { lane, calls, touch }
    }

    async fn ask<T>(&self, call: impl FnOnce(oneshot::Sender<T>) -> ArmCall, gone: T) -> T {
        let (tx, rx) = oneshot::channel();
        if self.calls.send((self.lane, call(tx))).is_err() {
            return gone;
        }
        (self.touch)();
        rx.await.unwrap_or(gone)
    }
}

impl Robot for ArmRobot {
    async fn observe(&mut self) -> Result<Observation, RobotError> {
        self.ask(ArmCall::Observe, Err(merger_gone())).await
    }

    async fn execute(&mut self, actions: &[f32], dof: usize) -> Result<(), RobotError> {
        let rows = actions.to_vec();
        self.ask(
            |done| ArmCall::Execute { rows, dof, done },
            Err(merger_gone()),
        )
        .await
    }

    async fn stop(&mut self) -> Result<(), RobotError> {
        self.ask(ArmCall::Stop, ()).await;
        Ok(())
    }

    /// The merger knows the arm's dimensions and the home pose.
    async fn home(&mut self, _pose: &[f32]) -> Result<(), RobotError> {
        self.ask(ArmCall::Home, Err(merger_gone())).await
    }
}

/// A branch's model: its own handle, or the run's, shared one request at a time.
pub(super) enum BranchVla<'a, V> {
    Own(V),
    Shared(&'a tokio::sync::Mutex<&'a mut V>),
}

impl<V: Vla + Send> Vla for BranchVla<'_, V> {
    async fn infer(&mut self, obs: &Observation, prompt: &str) -> Result<Reply, VlaError> {
        match self {
            BranchVla::Own(v) => v.infer(obs, prompt).await,
            BranchVla::Shared(m) => m.lock().await.infer(obs, prompt).await,
        }
    }
}

/// One branch as the merger sees it.
struct Lane {
    dims: Vec<usize>,
    rows: Vec<f32>,
    next: usize,
    done: Option<oneshot::Sender<Result<(), RobotError>>>,
}

impl Lane {
    fn pending(&self, dof: usize) -> bool {
        self.next * dof < self.rows.len()
    }
}

type Homing<'a, R> = Pin<Box<dyn Future<Output = (R, Result<(), RobotError>)> + Send + 'a>>;

/// An arm going home on a handle of its own ([`Robot::split`]).
struct HomeJob<'a, R> {
    lane: usize,
    pose: Vec<f32>,
    done: oneshot::Sender<Result<(), RobotError>>,
    fut: Homing<'a, R>,
    /// Its result, once it came while the robot did something else.
    out: Option<(R, Result<(), RobotError>)>,
}

impl<R> HomeJob<'_, R> {
    fn poll(&mut self, cx: &mut std::task::Context<'_>) -> bool {
        if self.out.is_none() {
            if let Poll::Ready(out) = self.fut.as_mut().poll(cx) {
                self.out = Some(out);
            }
        }
        self.out.is_some()
    }
}

/// Owns the robot for the region: merges the branches' rows by dimension, one control step
/// per `execute`, and homes arms one at a time (beside the others' rows when it can).
pub(super) struct Merger<'r, R: Robot, C> {
    robot: &'r mut R,
    clock: C,
    home: Vec<f32>,
    dof: usize,
    lanes: Vec<Lane>,
    /// The last commanded position of every dimension.
    command: Vec<f32>,
    /// The buffer the next row is built in (no allocation per control step).
    scratch: Vec<f32>,
    calls: mpsc::UnboundedReceiver<(usize, ArmCall)>,
    observers: Vec<oneshot::Sender<Result<Observation, RobotError>>>,
    homes: VecDeque<(usize, oneshot::Sender<Result<(), RobotError>>)>,
    stop_all: bool,
    open: bool,
    touch: Touch,
}

impl<'r, R: Robot + Send + 'r, C: Clock> Merger<'r, R, C> {
    /// The merger of branches owning `dims` (one list per branch, in order), starting from the
    /// commanded position `start`.
    pub(super) fn new(
        robot: &'r mut R,
        clock: C,
        home: Vec<f32>,
        dims: Vec<Vec<usize>>,
        start: Vec<f32>,
        calls: mpsc::UnboundedReceiver<(usize, ArmCall)>,
        touch: Touch,
    ) -> Self {
        Merger {
            robot,
            clock,
            dof: home.len(),
            home,
            lanes: dims
                .into_iter()
                .map(|dims| Lane {
                    dims,
                    rows: Vec::new(),
                    next: 0,
                    done: None,
                })
                .collect(),
            command: start,
            scratch: Vec::new(),
            calls,
            observers: Vec::new(),
            homes: VecDeque::new(),
            stop_all: false,
            open: true,
            touch,
        }
    }

    fn take(&mut self, lane: usize, call: ArmCall) {
        (self.touch)();
        match call {
            ArmCall::Observe(tx) => self.observers.push(tx),
            ArmCall::Execute { rows, dof, done } => {
                if dof != self.dof || rows.len() % self.dof != 0 {
                    let _ = done.send(Err(RobotError::new(
                        "bad_command",
                        format!("expected rows of {} values, got {dof}", self.dof),
                    )));
                    return;
                }
                let l = &mut self.lanes[lane];
                l.rows = rows;
                l.next = 0;
                l.done = Some(done);
            }
            ArmCall::Stop(tx) => {
                let l = &mut self.lanes[lane];
                l.rows.clear();
                l.next = 0;
                l.done = None;
                let _ = tx.send(());
            }
            ArmCall::Home(tx) => self.homes.push_back((lane, tx)),
            ArmCall::StopAll => self.stop_all = true,
            ArmCall::Close => self.open = false,
        }
    }

    /// Takes every call already waiting.
    fn drain(&mut self) {
        loop {
            match self.calls.try_recv() {
                Ok((lane, call)) => self.take(lane, call),
                Err(mpsc::error::TryRecvError::Empty) => return,
                Err(mpsc::error::TryRecvError::Disconnected) => {
                    self.open = false;
                    return;
                }
            }
        }
    }

    /// Completes the homes that have ended.
    fn finish_homes(&mut self, jobs: &mut Vec<HomeJob<'r, R>>) {
        let mut k = 0;
        while k < jobs.len() {
            if jobs[k].out.is_none() {
                k += 1;
                continue;
            }
            let j = jobs.remove(k);
            let (_, res) = j.out.expect("its result");
            if res.is_ok() {
                for &d in &self.lanes[j.lane].dims {
                    self.command[d] = j.pose[d];
                }
            }
            let _ = j.done.send(res);
            (self.touch)();
        }
    }

    /// Serves the branches' calls until they are closed: the last commanded position of every
    /// dimension then, unless a step failed (where the robot got to is not known).
    pub(super) async fn run(mut self) -> Option<Vec<f32>> {
        let mut jobs: Vec<HomeJob<'r, R>> = Vec::new();
        let mut known = true;
        loop {
            self.drain();
            if std::mem::take(&mut self.stop_all) {
                // The run is stopping: every arm at once, whatever it was doing.
                for l in &mut self.lanes {
                    l.rows.clear();
                    l.next = 0;
                }
                let _ = alongside(&mut jobs, self.robot.stop()).await;
                self.finish_homes(&mut jobs);
                continue;
            }
            if !self.observers.is_empty() {
                let obs = alongside(&mut jobs, self.robot.observe()).await;
                for tx in self.observers.drain(..) {
                    let _ = tx.send(obs.clone());
                }
                (self.touch)();
                self.finish_homes(&mut jobs);
                continue;
            }
            {
                if let Some((lane, done)) = self.homes.pop_front() {
                    let l = &mut self.lanes[lane];
                    l.rows.clear();
                    l.next = 0;
                    let mut pose = self.command.clone();
                    for &d in &l.dims {
                        pose[d] = self.home[d];
                    }
                    let dims = l.dims.clone();
                    // From now on the rows hold this arm at its home pose, the homing's target:
                    // a row sent while it goes home, or after it got there before the merger
                    // heard, must never drag it back.
                    for &d in &dims {
                        self.command[d] = pose[d];
                    }
                    match self.robot.split() {
                        Some(mut r2) => {
                            let p = pose.clone();
                            jobs.push(HomeJob {
                                lane,
                                pose,
                                done,
                                fut: Box::pin(async move {
                                    let res = r2.home_dims(&p, &dims).await;
                                    (r2, res)
                                }),
                                out: None,
                            });
                            // Started now: its first poll sends the request (on the simulator,
                            // sets the time it will be done).
                            let j = jobs.last_mut().expect("just pushed");
                            std::future::poll_fn(|cx| {
                                j.poll(cx);
                                Poll::Ready(())
                            })
                            .await;
                            // The first poll counts as one quiet look at the clock; the branches
                            // must run before the next one, or the home's wait would jump.
                            (self.touch)();
                            self.finish_homes(&mut jobs);
                        }
                        None => {
                            let res = self.robot.home_dims(&pose, &dims).await;
                            if res.is_ok() {
                                for &d in &dims {
                                    self.command[d] = pose[d];
                                }
                            }
                            let _ = done.send(res);
                            (self.touch)();
                        }
                    }
                    continue;
                }
            }
            let busy = (0..self.lanes.len()).any(|l| self.lanes[l].pending(self.dof));
            if busy {
                // A control step: first every branch whose row is due hands it over.
                self.clock.settle().await;
                self.drain();
                if self.stop_all || !self.observers.is_empty() {
                    continue;
                }
            }
            let busy: Vec<usize> = (0..self.lanes.len())
                .filter(|&l| self.lanes[l].pending(self.dof))
                .collect();
            if !busy.is_empty() {
                let mut row = std::mem::take(&mut self.scratch);
                row.clone_from(&self.command);
                for &l in &busy {
                    let lane = &self.lanes[l];
                    let k = lane.next * self.dof;
                    for &d in &lane.dims {
                        row[d] = lane.rows[k + d];
                    }
                }
                let res = alongside(&mut jobs, self.robot.execute(&row, self.dof)).await;
                // The step moved the clock: an arm whose homing time is up is home now, not at
                // the merger's next idle moment.
                std::future::poll_fn(|cx| {
                    for j in jobs.iter_mut() {
                        j.poll(cx);
                    }
                    Poll::Ready(())
                })
                .await;
                self.finish_homes(&mut jobs);
                // An error about some dimensions (one arm's item slipped) is that arm's: the
                // step moved the robot, and only the branches owning those dimensions fail.
                // One that names no moving branch's dimensions is the whole robot's.
                let owners = |e: &RobotError| -> Vec<usize> {
                    busy.iter()
                        .copied()
                        .filter(|&l| e.concerns(&self.lanes[l].dims))
                        .collect()
                };
                let (res, failed) = match res {
                    Err(e) if e.dims.is_some() && !owners(&e).is_empty() => {
                        let failed = owners(&e);
                        (Ok(()), Some((e, failed)))
                    }
                    other => (other, None),
                };
                match res {
                    Ok(()) => {
                        // The row just sent is the new command; the old one is the next buffer.
                        self.scratch = std::mem::replace(&mut self.command, row);
                        for &l in &busy {
                            let lane = &mut self.lanes[l];
                            if let Some((e, owners)) = &failed {
                                if owners.contains(&l) {
                                    // Its stage fails; its stop and home follow as its own.
                                    lane.rows.clear();
                                    lane.next = 0;
                                    if let Some(done) = lane.done.take() {
                                        let _ = done.send(Err(e.clone()));
                                        (self.touch)();
                                    }
                                    continue;
                                }
                            }
                            lane.next += 1;
                            if !lane.pending(self.dof) {
                                if let Some(done) = lane.done.take() {
                                    let _ = done.send(Ok(()));
                                    (self.touch)();
                                }
                            }
                        }
                    }
                    Err(e) => {
                        self.scratch = row;
                        known = false;
                        // A fault of the whole robot stops every arm at once; the branches
                        // whose rows were in the step hear of it (their stages fail), the
                        // others go on with their next chunk.
                        let _ = self.robot.stop().await;
                        for &l in &busy {
                            let lane = &mut self.lanes[l];
                            lane.rows.clear();
                            lane.next = 0;
                            if let Some(done) = lane.done.take() {
                                let _ = done.send(Err(e.clone()));
                                (self.touch)();
                            }
                        }
                    }
                }
                // On the simulator every row is ready at once: let the branches run between
                // two rows, so that a chunk that arrives joins at the next control step.
                tokio::task::yield_now().await;
                continue;
            }
            if !self.open && jobs.is_empty() && self.homes.is_empty() {
                return known.then_some(self.command);
            }
            // Nothing to do: wait for a call or for the arm going home.
            let open = self.open;
            let call = {
                let calls = &mut self.calls;
                // Calls first: a call already sent is work to do before any time passes (on
                // the simulator, polling the home's wait with nothing else moving lets the
                // clock jump).
                std::future::poll_fn(|cx| {
                    if open {
                        if let Poll::Ready(c) = calls.poll_recv(cx) {
                            return Poll::Ready(Some(c));
                        }
                    }
                    let mut any = false;
                    for j in jobs.iter_mut() {
                        any |= j.poll(cx);
                    }
                    if any {
                        Poll::Ready(None)
                    } else {
                        Poll::Pending
                    }
                })
                .await
            };
            match call {
                None => self.finish_homes(&mut jobs),
                Some(Some((lane, c))) => self.take(lane, c),
                Some(None) => self.open = false,
            }
        }
    }
}

/// Awaits `fut` while the home in progress, if any, keeps being polled. The home is polled
/// only while `fut` is pending: on the simulator `fut` is ready at once, and a home's wait
/// must only see the clock idle when the merger truly is.
async fn alongside<R, F: Future>(jobs: &mut [HomeJob<'_, R>], fut: F) -> F::Output {
    tokio::pin!(fut);
    std::future::poll_fn(|cx| {
        if let Poll::Ready(out) = fut.as_mut().poll(cx) {
            return Poll::Ready(out);
        }
        for j in jobs.iter_mut() {
            j.poll(cx);
        }
        Poll::Pending
    })
    .await
}

#[cfg(test)]
mod tests {
    use std::sync::{Arc, Mutex};

    use super::*;
    use crate::exec::WallClock;

    /// What the robot was asked, in order.
    #[derive(Debug, Clone, PartialEq)]
    enum Asked {
        Row(Vec<f32>),
        Home(Vec<f32>, Vec<usize>),
        Stop,
    }

    struct Fake(Arc<Mutex<Vec<Asked>>>);

    impl Robot for Fake {
        async fn observe(&mut self) -> Result<Observation, RobotError> {
            Ok(Observation {
                state: vec![0.0; 4],
                images: Vec::new(),
            })
        }
        async fn execute(&mut self, rows: &[f32], _: usize) -> Result<(), RobotError> {
            self.0.lock().unwrap().push(Asked::Row(rows.to_vec()));
            Ok(())
        }
        async fn stop(&mut self) -> Result<(), RobotError> {
            self.0.lock().unwrap().push(Asked::Stop);
            Ok(())
        }
        async fn home(&mut self, pose: &[f32]) -> Result<(), RobotError> {
            self.home_dims(pose, &[0, 1, 2, 3]).await
        }
        async fn home_dims(&mut self, pose: &[f32], dims: &[usize]) -> Result<(), RobotError> {
            let asked = Asked::Home(pose.to_vec(), dims.to_vec());
            self.0.lock().unwrap().push(asked);
            Ok(())
        }
    }

    type Done = oneshot::Receiver<Result<(), RobotError>>;

    fn execute(rows: &[f32]) -> (ArmCall, Done) {
        let (done, rx) = oneshot::channel();
        let rows = rows.to_vec();
        (ArmCall::Execute { rows, dof: 4, done }, rx)
    }

    /// Runs a merger of two arms (dims 0–1 and 2–3, home 9) over these calls, sent before it
    /// starts, and returns what the robot was asked.
    fn merged(calls: Vec<(usize, ArmCall)>) -> Vec<Asked> {
        let asked = Arc::new(Mutex::new(Vec::new()));
        let mut robot = Fake(asked.clone());
        let (tx, rx) = mpsc::unbounded_channel();
        for c in calls {
            tx.send(c).unwrap();
        }
        tx.send((0, ArmCall::Close)).unwrap();
        let touch: Touch = Arc::new(|| {});
        let merger = Merger::new(
            &mut robot,
            WallClock::default(),
            vec![9.0; 4],
            vec![vec![0, 1], vec![2, 3]],
            vec![0.0; 4],
            rx,
            touch,
        );
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(merger.run());
        asked.lock().unwrap().clone()
    }

    #[test]
    fn each_step_takes_each_dimension_from_the_branch_that_owns_it() {
        // The left arm sends two rows, the right one; each row is whole (dof 4), and only the
        // owned dimensions of it count.
        let (left, mut left_done) = execute(&[1.0, 1.0, 7.0, 7.0, 2.0, 2.0, 7.0, 7.0]);
        let (right, mut right_done) = execute(&[8.0, 8.0, 5.0, 5.0]);
        let asked = merged(vec![(0, left), (1, right)]);
        assert_eq!(
            asked,
            [
                Asked::Row(vec![1.0, 1.0, 5.0, 5.0]),
                // The right arm has no rows left: it holds its last command.
                Asked::Row(vec![2.0, 2.0, 5.0, 5.0]),
            ]
        );
        assert_eq!(left_done.try_recv().unwrap(), Ok(()));
        assert_eq!(right_done.try_recv().unwrap(), Ok(()));
    }

    #[test]
    fn an_arm_goes_home_alone_and_is_held_there_by_the_rows_after() {
        let (home_tx, mut home_done) = oneshot::channel();
        let (right, _) = execute(&[0.0, 0.0, 5.0, 5.0]);
        let asked = merged(vec![(0, ArmCall::Home(home_tx)), (1, right)]);
        assert_eq!(
            asked,
            [
                // Only the left arm's dimensions go home; the others keep their command.
                Asked::Home(vec![9.0, 9.0, 0.0, 0.0], vec![0, 1]),
                Asked::Row(vec![9.0, 9.0, 5.0, 5.0]),
            ]
        );
        assert_eq!(home_done.try_recv().unwrap(), Ok(()));
    }

    #[test]
    fn a_stop_of_the_run_stops_every_arm_and_drops_their_rows() {
        let (left, _) = execute(&[1.0, 1.0, 0.0, 0.0, 2.0, 2.0, 0.0, 0.0]);
        let asked = merged(vec![(0, left), (0, ArmCall::StopAll)]);
        assert_eq!(asked, [Asked::Stop]);
    }
}
