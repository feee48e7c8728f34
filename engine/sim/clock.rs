//! The simulator's clock: virtual time that jumps only when nothing else can happen at this
//! instant, or paced by the wall clock beside a real peer (see the module docs above).

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use crate::exec::Clock;

/// How fast the simulator runs beside a real peer (a VLA server, a robot driver, an engine).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pace {
    /// As fast as it is asked: simulated time jumps (stage times then mean nothing).
    Virtual,
    /// Actions at the control rate, homing and inferences as long as configured, on the wall
    /// clock, this many times faster than real time (1: real time).
    Speed(f64),
}

impl std::fmt::Display for Pace {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Pace::Virtual => f.write_str("virtual"),
            Pace::Speed(x) if *x == 1.0 => f.write_str("realtime"),
            Pace::Speed(x) => write!(f, "{x}x"),
        }
    }
}

impl std::str::FromStr for Pace {
    type Err = String;
    /// `realtime`, `virtual`, or a speed-up such as `10x`.
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "realtime" => Ok(Pace::Speed(1.0)),
            "virtual" => Ok(Pace::Virtual),
            _ => match s.strip_suffix('x').map(str::parse::<f64>) {
                Some(Ok(x)) if x.is_finite() && x > 0.0 && x <= 1e6 => Ok(Pace::Speed(x)),
                _ => Err(format!(
                    "`{s}`: expected realtime, virtual or a speed-up such as 10x"
                )),
            },
        }
    }
}

/// Virtual time shared by the simulated VLA and robot.
///
/// Executing an action moves it forward by one control period. A wait (an inference's
/// latency, a timer) lets time pass only when nothing else does: it jumps to its deadline
/// once it has been polled twice in a row without the clock moving in between. Everything that
/// runs concurrently in one task is polled between two polls of the wait, so an inference in
/// flight while the robot executes finishes when the robot's actions have taken it to its
/// deadline, and an inference alone finishes at once, `inference_ms` later.
///
/// A *paced* clock ([`SimClock::paced`]) is for a simulator that runs beside real peers (a
/// VLA server, a robot driver), whose time is the wall clock: it reads the wall clock, and the
/// simulator's actions, homing and inferences take their time for real, `speed` times faster
/// than on a robot.
#[derive(Debug, Clone, Default)]
pub struct SimClock(pub(super) Arc<ClockState>);

#[derive(Debug, Default)]
pub(super) struct ClockState {
    pub(super) nanos: AtomicU64,
    /// Counts every move of the clock.
    pub(super) epoch: AtomicU64,
    pub(super) paced: Option<Pacing>,
    /// The deadlines being waited for, by wait: when nothing moves the clock it jumps to the
    /// earliest, so that concurrent waits (two branches' inferences, an arm homing) each end
    /// at their own time.
    pub(super) waits: std::sync::Mutex<Vec<(u64, Duration)>>,
    pub(super) next_wait: AtomicU64,
    /// Parties waiting for the instant to settle ([`Clock::settle`]): no wait jumps meanwhile.
    pub(super) settling: AtomicU64,
    /// Requests to real peers in flight ([`SimClock::hold`]): until they are answered no wait
    /// jumps and no instant settles, whatever the wall clock says.
    pub(super) holds: AtomicU64,
    /// The waits and settles parked while a request is in flight, woken when the last ends.
    pub(super) parked: std::sync::Mutex<Vec<std::task::Waker>>,
}

#[derive(Debug, Clone, Copy)]
pub(super) struct Pacing {
    pub(super) origin: tokio::time::Instant,
    pub(super) speed: f64,
}

impl SimClock {
    /// A clock that follows the wall clock from `origin` (the executor's own clock's origin, so
    /// that the simulator's ground truth and the executor's events share one time line).
    /// `speed` > 1 runs the simulated robot and VLA faster than real time.
    pub fn paced(origin: tokio::time::Instant, speed: f64) -> SimClock {
        SimClock(Arc::new(ClockState {
            paced: Some(Pacing {
                origin,
                speed: if speed.is_finite() && speed > 0.0 {
                    speed
                } else {
                    1.0
                },
            }),
            ..Default::default()
        }))
    }

    /// The clock for a pace: virtual, or paced from `origin` at its speed.
    pub fn for_pace(pace: Pace, origin: tokio::time::Instant) -> SimClock {
        match pace {
            Pace::Speed(speed) => SimClock::paced(origin, speed),
            Pace::Virtual => SimClock::default(),
        }
    }

    /// Simulated time since the start: what the scene's own clock reads (when a blocked item
    /// frees). On a paced clock that is the wall clock times the speed-up.
    pub fn scene_time(&self) -> Duration {
        match self.0.paced {
            Some(p) => self.now().mul_f64(p.speed),
            None => self.now(),
        }
    }

    /// Sets virtual time back to zero (a scene brought forward, then a run of its own begins).
    pub fn rebase(&self) {
        if self.0.paced.is_none() {
            self.0.nanos.store(0, Ordering::Relaxed);
            self.0.epoch.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Whether simulated durations take their time on the wall clock.
    pub fn is_paced(&self) -> bool {
        self.0.paced.is_some()
    }

    /// Moves virtual time forward, as a robot's action does. A paced clock moves by itself.
    pub fn advance(&self, d: Duration) {
        if self.0.paced.is_some() {
            return;
        }
        self.0
            .nanos
            .fetch_add(d.as_nanos() as u64, Ordering::Relaxed);
        self.0.epoch.fetch_add(1, Ordering::Relaxed);
    }

    /// Waits until virtual time reaches `deadline`.
    pub fn until(&self, deadline: Duration) -> Until {
        Until {
            clock: self.clone(),
            deadline,
            seen: None,
            sleep: None,
            id: None,
        }
    }

    pub(super) fn waits(&self) -> std::sync::MutexGuard<'_, Vec<(u64, Duration)>> {
        self.0.waits.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Holds virtual time where it is until the returned guard is dropped: for a request to a
    /// real peer (a VLA server, a robot driver), which takes no virtual time but must be
    /// answered before anything else happens on it ([`Stepped`](super::Stepped)). On a paced
    /// clock it does nothing.
    pub fn hold(&self) -> Hold {
        if self.0.paced.is_none() {
            self.0.holds.fetch_add(1, Ordering::SeqCst);
        }
        Hold(self.clone())
    }

    /// Waits until a poll sees the clock's epoch unchanged since the one before, whatever is
    /// held: for an answer that has come, to be handed over only once everything else in the
    /// task has gone as far as it can without it ([`Steps`]).
    pub(super) fn quiet(&self) -> Quiet {
        Quiet {
            clock: self.clone(),
            seen: None,
        }
    }

    /// Whether a request is in flight; if so, `cx` is woken when the last one ends (and the
    /// caller returns `Pending` without waking itself: no busy wait on a peer).
    fn parked(&self, cx: &std::task::Context<'_>) -> bool {
        if self.0.holds.load(Ordering::SeqCst) == 0 {
            return false;
        }
        let mut parked = self.0.parked.lock().unwrap_or_else(|p| p.into_inner());
        // Once per waker: a task polled many times while a request is out parks once.
        if !parked.iter().any(|w| w.will_wake(cx.waker())) {
            parked.push(cx.waker().clone());
        }
        drop(parked);
        // Checked again: the last hold may have ended before the waker was parked.
        self.0.holds.load(Ordering::SeqCst) > 0
    }

    /// Lets a simulated duration pass: on virtual time at once (by [`SimClock::advance`]), on a
    /// paced clock by sleeping until `from + d / speed`, `from` being when the simulated
    /// activity started (so that per-action overheads do not add up).
    pub(super) async fn take(&self, from: tokio::time::Instant, d: Duration) {
        match self.0.paced {
            Some(p) => tokio::time::sleep_until(from + d.div_f64(p.speed)).await,
            None => self.advance(d),
        }
    }

    /// Lets a simulated duration pass that other activity may overlap (an arm going home while
    /// the other one works): on virtual time a wait that the other activity's moves count
    /// towards.
    pub(super) async fn pass(&self, from: tokio::time::Instant, d: Duration) {
        match self.0.paced {
            Some(p) => tokio::time::sleep_until(from + d.div_f64(p.speed)).await,
            None => self.until(self.now() + d).await,
        }
    }
}

impl Clock for SimClock {
    fn now(&self) -> Duration {
        match self.0.paced {
            Some(p) => p.origin.elapsed(),
            None => Duration::from_nanos(self.0.nanos.load(Ordering::Relaxed)),
        }
    }

    async fn sleep(&self, d: Duration) {
        self.until(self.now() + d).await;
    }

    fn touch(&self) {
        if self.0.paced.is_none() {
            self.0.epoch.fetch_add(1, Ordering::Relaxed);
        }
    }

    async fn settle(&self) {
        if self.0.paced.is_some() {
            return;
        }
        Settle {
            clock: self.clone(),
            seen: None,
        }
        .await;
    }
}

/// A request in flight on a virtual clock ([`SimClock::hold`]); dropping it ends the hold.
#[derive(Debug)]
pub struct Hold(SimClock);

impl Drop for Hold {
    fn drop(&mut self) {
        let state = &self.0.0;
        if state.paced.is_some() || state.holds.fetch_sub(1, Ordering::SeqCst) != 1 {
            return;
        }
        // The answer may lead to more work at this instant: no wait jumps before it is seen.
        state.epoch.fetch_add(1, Ordering::SeqCst);
        let parked = std::mem::take(&mut *state.parked.lock().unwrap_or_else(|p| p.into_inner()));
        for w in parked {
            w.wake();
        }
    }
}

/// Waits until a poll sees the clock's epoch unchanged since the one before; meanwhile no
/// wait may jump the clock (the settling party is about to move it).
pub(super) struct Settle {
    pub(super) clock: SimClock,
    pub(super) seen: Option<u64>,
}

impl std::future::Future for Settle {
    type Output = ();

    fn poll(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<()> {
        if self.clock.parked(cx) {
            // A request is in flight: its answer may hand over more work at this instant.
            if self.seen.take().is_some() {
                self.clock.0.settling.fetch_sub(1, Ordering::Relaxed);
            }
            return std::task::Poll::Pending;
        }
        let epoch = self.clock.0.epoch.load(Ordering::Relaxed);
        match self.seen {
            Some(seen) if seen == epoch => {
                self.seen = None;
                self.clock.0.settling.fetch_sub(1, Ordering::Relaxed);
                return std::task::Poll::Ready(());
            }
            Some(_) => {}
            None => {
                self.clock.0.settling.fetch_add(1, Ordering::Relaxed);
            }
        }
        self.seen = Some(epoch);
        cx.waker().wake_by_ref();
        std::task::Poll::Pending
    }
}

impl Drop for Settle {
    fn drop(&mut self) {
        if self.seen.is_some() {
            self.clock.0.settling.fetch_sub(1, Ordering::Relaxed);
        }
    }
}

/// See [`SimClock::quiet`].
pub(super) struct Quiet {
    clock: SimClock,
    seen: Option<u64>,
}

impl std::future::Future for Quiet {
    type Output = ();

    fn poll(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<()> {
        let epoch = self.clock.0.epoch.load(Ordering::SeqCst);
        if self.seen == Some(epoch) {
            return std::task::Poll::Ready(());
        }
        self.seen = Some(epoch);
        cx.waker().wake_by_ref();
        std::task::Poll::Pending
    }
}

/// A wait for a virtual deadline: see [`SimClock`]. On a paced clock, a wait of `d` from now
/// takes `d / speed` on the wall clock.
#[derive(Debug)]
pub struct Until {
    pub(super) clock: SimClock,
    pub(super) deadline: Duration,
    /// The clock's epoch when last polled.
    pub(super) seen: Option<u64>,
    /// The wall-clock wait of a paced clock, made at the first poll.
    pub(super) sleep: Option<std::pin::Pin<Box<tokio::time::Sleep>>>,
    /// Its entry among the clock's waits, once polled.
    pub(super) id: Option<u64>,
}

impl Until {
    pub(super) fn finish(&mut self) -> std::task::Poll<()> {
        if let Some(id) = self.id.take() {
            self.clock.waits().retain(|(w, _)| *w != id);
        }
        std::task::Poll::Ready(())
    }
}

impl Drop for Until {
    fn drop(&mut self) {
        if let Some(id) = self.id.take() {
            self.clock.waits().retain(|(w, _)| *w != id);
        }
    }
}

impl std::future::Future for Until {
    type Output = ();

    fn poll(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<()> {
        let now = self.clock.now();
        if let Some(p) = self.clock.0.paced {
            let left = self.deadline.saturating_sub(now).div_f64(p.speed);
            let sleep = self
                .sleep
                .get_or_insert_with(|| Box::pin(tokio::time::sleep(left)));
            return sleep.as_mut().poll(cx);
        }
        if now >= self.deadline {
            return self.finish();
        }
        if self.id.is_none() {
            let id = self.clock.0.next_wait.fetch_add(1, Ordering::Relaxed);
            let deadline = self.deadline;
            self.clock.waits().push((id, deadline));
            self.id = Some(id);
        }
        if self.clock.parked(cx) {
            // Time passes by waiting only once every request in flight has been answered.
            self.seen = None;
            return std::task::Poll::Pending;
        }
        let epoch = self.clock.0.epoch.load(Ordering::Relaxed);
        let settling = self.clock.0.settling.load(Ordering::Relaxed) > 0;
        if self.seen == Some(epoch) && !settling {
            // Nothing moved the clock since the last poll: time passes by waiting, to the
            // earliest deadline anyone waits for.
            let first = self
                .clock
                .waits()
                .iter()
                .map(|(_, d)| *d)
                .filter(|d| *d > now)
                .min()
                .unwrap_or(self.deadline)
                .min(self.deadline);
            self.clock.advance(first - now);
            if first >= self.deadline {
                return self.finish();
            }
        }
        self.seen = Some(self.clock.0.epoch.load(Ordering::Relaxed));
        cx.waker().wake_by_ref();
        std::task::Poll::Pending
    }
}
