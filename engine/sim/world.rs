//! The simulated scene ([`World`]): one item per stage with hidden progress, its stalls,
//! drops, blocks and lanes, what the robot's motions do to it, and the ground truth a run
//! leaves ([`Truth`]).

use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use bytes::Bytes;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::clock::*;
use super::config::*;
use crate::compile::TaskGraph;
use crate::exec::{Actions, Clock, RobotError};
use crate::trace::{Event, Tracer, ms};

#[derive(Debug, Clone)]
pub(super) struct Item {
    pub(super) stage: String,
    pub(super) prompt: String,
    /// Action dimensions of the stage's arm: the only ones the simulated VLA moves.
    pub(super) dims: Vec<usize>,
    pub(super) steps_needed: u32,
    pub(super) steps_done: u32,
    pub(super) done: bool,
    pub(super) stall: Option<Stall>,
    /// Attempts that ended (the robot went home) while this item was active and not done.
    pub(super) attempts: u32,
    /// When its work was done, until the robot's first stop after that.
    pub(super) done_at: Option<Duration>,
    /// Position in the task's stage order.
    pub(super) index: usize,
    /// The main part (a stage or group path) whose recovery this item is in.
    pub(super) recovers: Option<String>,
    /// Named outputs its replies carry.
    pub(super) outputs: Vec<String>,
    /// The stage path's ids, repetitions stripped (`dish#2/spinach`: `dish`, `spinach`).
    pub(super) names: Vec<String>,
    /// Slipped from the gripper: no progress until a recovery clears it.
    pub(super) dropped: bool,
    /// This attempt drops the item when its progress reaches this point.
    pub(super) drop_at: Option<f64>,
    /// A new attempt starts at the next prompt about it: draw whether it fails.
    pub(super) fresh: bool,
    /// Cannot be done before this time of the scene ([`SimClock::scene_time`]).
    pub(super) blocked_until: Option<Duration>,
    /// Its lane: 0 for the task's sequence, one per branch of a parallel region after that.
    pub(super) lane: usize,
    /// The branch its stage runs in, for its ground truth.
    pub(super) branch: Option<String>,
    /// Its model of `p`, when the configuration gives one.
    pub(super) p_model: Option<PModel>,
    /// Replies after its work was done that still say "in progress" (a late head), once drawn.
    pub(super) lag_left: Option<u32>,
}

impl Item {
    pub(super) fn progress(&self) -> f64 {
        f64::from(self.steps_done) / f64::from(self.steps_needed)
    }

    pub(super) fn stalled(&self) -> bool {
        self.stall.as_ref().is_some_and(|s| {
            s.attempts.is_none_or(|k| self.attempts < k) && self.progress() >= s.at
        })
    }

    pub(super) fn blocked(&self, now: Duration) -> bool {
        self.blocked_until.is_some_and(|t| now < t)
    }
}

/// The subtask and group ids a stage path is under, repetitions stripped: `dish#2/spinach`
/// is under `dish` and `spinach`. What `fail_on` and named outputs match against.
pub fn item_names(stage: &str) -> Vec<String> {
    stage
        .split('/')
        .map(|seg| seg.split('#').next().unwrap_or(seg).to_owned())
        .collect()
}

/// Whether the stage path `stage` is the main part `main` or inside it.
pub(super) fn is_under(stage: &str, main: &str) -> bool {
    stage == main
        || stage
            .strip_prefix(main)
            .is_some_and(|rest| rest.starts_with('/'))
}

/// Ground truth at the end of a run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Truth {
    /// Stages whose work was done, in the order it was.
    pub packed: Vec<String>,
    /// Stages whose prompt was left before the work was done.
    pub left_undone: Vec<String>,
    /// Per stage whose work was done, the virtual time from that moment to the robot's next
    /// stop: how late the engine stopped it.
    pub stop_latency: Vec<(String, Duration)>,
    /// Stages whose item slipped, and stages whose item a recovery put back.
    pub dropped: Vec<String>,
    pub recovered: Vec<String>,
    /// Stages prompted while their item was blocked.
    pub prompted_blocked: Vec<String>,
    /// Actions that moved a dimension no active stage owned (an arm moving in a stage that
    /// did not own it), as the dimensions moved. Checked in tasks with parallel regions.
    pub unowned_moves: Vec<usize>,
}

pub(super) struct WorldState {
    pub(super) cfg: SimConfig,
    /// The scene's time when this run started: a resumed run's scene goes on from where the
    /// earlier run left it.
    pub(super) scene_from: Duration,
    pub(super) rng: ChaCha8Rng,
    pub(super) normal: Normal<f64>,
    pub(super) items: Vec<Item>,
    pub(super) by_prompt: HashMap<String, Vec<usize>>,
    /// The item each lane works on: one lane for a sequence, one per branch in parallel.
    pub(super) active: Vec<Option<usize>>,
    /// The lane's arm went home after its active item was done: the next inference about that
    /// lane picks a new one.
    pub(super) released: Vec<bool>,
    /// The task has parallel regions: an item progresses only by actions that move its arm.
    pub(super) parallel: bool,
    pub(super) pose: Vec<f32>,
    pub(super) truth: Truth,
    pub(super) tracer: Option<Tracer>,
    pub(super) clock: SimClock,
    pub(super) images: Vec<(u8, Bytes)>,
    /// `sin` and `cos` of `0.05·step` for each step of a chunk.
    pub(super) step_table: Vec<(f32, f32)>,
    /// An item slipped during the chunk being executed: the robot reports it, on the
    /// dimensions of the arm that held it.
    pub(super) slipped: Option<Vec<usize>>,
}

/// The simulated world the VLA and the robot share.
#[derive(Clone)]
pub struct World(Arc<Mutex<WorldState>>);

impl World {
    pub fn new(graph: &TaskGraph, cfg: SimConfig, clock: SimClock, tracer: Option<Tracer>) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let mut by_prompt: HashMap<String, Vec<usize>> = HashMap::new();
        let mut lanes: Vec<Option<String>> = vec![None];
        for s in graph.stage_list() {
            if !lanes.contains(&s.branch) {
                lanes.push(s.branch.clone());
            }
        }
        let items = graph
            .stage_list()
            .enumerate()
            .map(|(i, s)| {
                by_prompt.entry(s.prompt.clone()).or_default().push(i);
                let steps_needed = rng
                    .random_range(cfg.steps_min..=cfg.steps_max.max(cfg.steps_min))
                    .max(1);
                // Drawn only when blocking is on, so other runs keep their draws. Recovery
                // stages are not items of the scene.
                let blocked_until = (s.recovers.is_none() && cfg.block_rate > 0.0)
                    .then(|| {
                        let blocked = rng.random_bool(cfg.block_rate.clamp(0.0, 1.0));
                        let for_s = rng.random_range(0.3..=1.0) * cfg.block_s.max(0.0);
                        blocked.then(|| Duration::from_secs_f64(round6(for_s)))
                    })
                    .flatten();
                Item {
                    stage: s.id.clone(),
                    prompt: s.prompt.clone(),
                    dims: s.dims.clone(),
                    steps_needed,
                    steps_done: 0,
                    done: false,
                    stall: cfg.stalls.iter().find(|st| st.stage == s.id).cloned(),
                    attempts: 0,
                    done_at: None,
                    index: i,
                    recovers: s.recovers.clone(),
                    outputs: s.outputs.clone(),
                    names: item_names(&s.id),
                    dropped: false,
                    drop_at: None,
                    fresh: true,
                    blocked_until,
                    lane: lanes.iter().position(|l| *l == s.branch).unwrap_or(0),
                    branch: s.branch.clone(),
                    p_model: cfg
                        .p_models
                        .get(s.subtask.as_str())
                        .or_else(|| cfg.p_models.get("*"))
                        .copied(),
                    lag_left: None,
                }
            })
            .collect();
        let normal = Normal::new(0.0, cfg.noise.max(0.0)).expect("a non-negative deviation");
        World(Arc::new(Mutex::new(WorldState {
            rng,
            normal,
            items,
            by_prompt,
            active: vec![None; lanes.len()],
            released: vec![false; lanes.len()],
            parallel: !graph.regions.is_empty(),
            pose: graph.robot.home.clone(),
            truth: Truth::default(),
            tracer,
            clock,
            images: Vec::new(),
            step_table: (0..cfg.horizon.max(1))
                .map(|k| (k as f32 * 0.05).sin_cos())
                .collect(),
            slipped: None,
            cfg,
            scene_from: Duration::ZERO,
        })))
    }

    pub(super) fn lock(&self) -> std::sync::MutexGuard<'_, WorldState> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub fn truth(&self) -> Truth {
        self.lock().truth.clone()
    }

    /// The scene as an earlier run left it (a resumed run): the items of the stages it
    /// completed are done, and the scene's clock goes on from where this run takes that
    /// run up (the simulated scene waits while the engine is down).
    pub fn resume(&self, earlier: &crate::exec::Replay) {
        let mut w = self.lock();
        let stages = earlier.completed();
        for item in w.items.iter_mut().filter(|i| stages.contains(&i.stage)) {
            item.steps_done = item.steps_needed;
            item.done = true;
        }
        w.scene_from = earlier.from();
    }

    /// Where the ground truth goes from now on.
    pub fn trace_to(&self, tracer: Option<Tracer>) {
        self.lock().tracer = tracer;
    }
}

impl WorldState {
    /// What the scene's own clock reads.
    pub(super) fn scene_time(&self) -> Duration {
        self.clock.scene_time() + self.scene_from
    }

    pub(super) fn truth_event(&self, i: usize, what: &str) {
        if let Some(t) = &self.tracer {
            let item = &self.items[i];
            // Ground truth is best effort: a failing trace is reported by the executor.
            let _ = t.emit(Event::Truth {
                branch: item.branch.clone(),
                t_ms: ms(self.clock.now()),
                stage: item.stage.clone(),
                what: what.into(),
                progress: round6(item.progress()),
                detail: None,
            });
        }
    }

    /// The robot moves to one action's pose, and the active item progresses by a step.
    pub(super) fn apply(&mut self, row: &[f32]) {
        if !self.parallel {
            self.pose.copy_from_slice(row);
            if let Some(i) = self.active[0] {
                self.progress(i, 1);
            }
            return;
        }
        // With parallel arms, an item progresses by the actions that move its arm, and a
        // dimension that moves must belong to an item being worked on.
        let moved: Vec<usize> = (0..row.len().min(self.pose.len()))
            .filter(|&d| row[d] != self.pose[d])
            .collect();
        self.pose.copy_from_slice(row);
        let working: Vec<usize> = (0..self.active.len())
            .filter(|&l| !self.released[l])
            .filter_map(|l| self.active[l])
            .collect();
        for d in &moved {
            if !working.iter().any(|&i| self.items[i].dims.contains(d)) {
                self.truth.unowned_moves.push(*d);
            }
        }
        for i in working {
            if self.items[i].dims.iter().any(|d| moved.contains(d)) {
                self.progress(i, 1);
            }
        }
    }

    /// Advances an item by `steps` control steps, unless it is done, stalled, dropped or
    /// blocked.
    pub(super) fn progress(&mut self, i: usize, steps: u32) {
        let now = self.clock.now();
        let scene = self.scene_time();
        for _ in 0..steps {
            let item = &mut self.items[i];
            if item.done || item.stalled() || item.dropped || item.blocked(scene) {
                return;
            }
            item.steps_done += 1;
            if item.drop_at.is_some_and(|x| item.progress() >= x) {
                // It slipped: the work is lost, and only a recovery puts it back.
                item.drop_at = None;
                item.dropped = true;
                item.steps_done = 0;
                self.slipped = Some(item.dims.clone());
                let stage = item.stage.clone();
                self.truth.dropped.push(stage);
                self.truth_event(i, "dropped");
                return;
            }
            if item.steps_done >= item.steps_needed {
                item.done = true;
                item.done_at = Some(now);
                let stage = item.stage.clone();
                self.truth.packed.push(stage);
                self.truth_event(i, "complete");
                self.recovery_done(i);
            }
        }
    }

    /// A recovery stage's work is done: the items of its main part that slipped are back.
    pub(super) fn recovery_done(&mut self, i: usize) {
        let Some(main) = self.items[i].recovers.clone() else {
            return;
        };
        for k in 0..self.items.len() {
            if self.items[k].dropped
                && is_under(&self.items[k].stage, &main)
                && self.items[k].recovers.is_none()
            {
                self.items[k].dropped = false;
                let stage = self.items[k].stage.clone();
                self.truth.recovered.push(stage);
                self.truth_event(k, "recovered");
            }
        }
    }

    /// The start of an attempt at item `i`: whether it will slip (drawn only when failures
    /// are on), and ground truth when it is blocked.
    pub(super) fn attempt_starts(&mut self, i: usize) {
        if !std::mem::take(&mut self.items[i].fresh) {
            return;
        }
        let item = &self.items[i];
        if item.blocked(self.scene_time()) {
            let stage = item.stage.clone();
            self.truth.prompted_blocked.push(stage);
            self.truth_event(i, "blocked");
        }
        let item = &self.items[i];
        let may_fail = self.cfg.fail_on.is_empty()
            || self.cfg.fail_on.iter().any(|id| item.names.contains(id));
        let eligible = self.cfg.fail_rate > 0.0
            && may_fail
            && item.recovers.is_none()
            && !item.done
            && !item.dropped;
        // Drawn only when failures are on, so other runs keep their draws.
        if eligible && self.rng.random_bool(self.cfg.fail_rate.clamp(0.0, 1.0)) {
            let at = self.rng.random_range(0.2..0.8);
            self.items[i].drop_at = Some(at);
            // Its recoveries start over when it slips again.
            let stage = self.items[i].stage.clone();
            for r in self.items.iter_mut() {
                if r.recovers.as_ref().is_some_and(|m| is_under(&stage, m)) {
                    r.steps_done = 0;
                    r.done = false;
                    r.fresh = true;
                }
            }
        }
    }

    /// The named outputs of a reply about item `i`: what a perfect observer would say (1 or
    /// 0), and what the model says: 0.8 or 0.2, with noise. Names that are ids of items say
    /// whether the first of them not yet done can be done now; `missing` whether an item
    /// before this one is not done; of any other name the simulator knows nothing (0.5).
    pub(super) fn outputs(&mut self, i: usize) -> (BTreeMap<String, f64>, BTreeMap<String, f64>) {
        let now = self.scene_time();
        let mut truth = BTreeMap::new();
        let mut seen = BTreeMap::new();
        for name in self.items[i].outputs.clone() {
            let of_name = self
                .items
                .iter()
                .filter(|it| it.recovers.is_none() && it.names.contains(&name))
                .find(|it| !it.done);
            let v = if name == "missing" {
                let before = self.items[i].index;
                let missing = self
                    .items
                    .iter()
                    .any(|it| it.index < before && it.recovers.is_none() && !it.done);
                f64::from(u8::from(missing))
            } else if self.items.iter().any(|it| it.names.contains(&name)) {
                of_name.map_or(0.0, |it| {
                    f64::from(u8::from(!it.blocked(now) && !it.dropped))
                })
            } else {
                0.5
            };
            let noise = Normal::new(0.0, self.cfg.output_noise.max(0.0))
                .expect("a non-negative deviation")
                .sample(&mut self.rng);
            let level = if v == 0.5 { 0.5 } else { 0.2 + 0.6 * v };
            truth.insert(name.clone(), v);
            seen.insert(name, round6((level + noise).clamp(0.0, 1.0)));
        }
        (truth, seen)
    }

    /// Makes the item the prompt is about the active one, noting an item left undone. The
    /// active item stays while the prompt does and the robot has not gone home after it was
    /// done: a repeated prompt (`kinder#1`, `kinder#2`) moves on to the next item only then.
    pub(super) fn select(&mut self, prompt: &str) -> Option<usize> {
        // The lane the prompt is about: a branch's prompts are its own (a prompt used in two
        // branches goes to the first).
        let lane = self
            .by_prompt
            .get(prompt)
            .and_then(|c| c.first())
            .map_or(0, |&i| self.items[i].lane);
        if let Some(a) = self.active[lane] {
            if self.items[a].prompt == prompt && !self.released[lane] {
                self.attempt_starts(a);
                return Some(a);
            }
        }
        self.released[lane] = false;
        let next = self.by_prompt.get(prompt).map(|candidates| {
            candidates
                .iter()
                .copied()
                .find(|&i| !self.items[i].done)
                .unwrap_or(*candidates.last().expect("non-empty"))
        });
        if let Some(prev) = self.active[lane] {
            if next != Some(prev) && !self.items[prev].done {
                self.truth.left_undone.push(self.items[prev].stage.clone());
                self.truth_event(prev, "left_undone");
            }
        }
        self.active[lane] = next;
        if let Some(i) = next {
            self.attempt_starts(i);
        }
        next
    }

    pub(super) fn p_for(&mut self, i: Option<usize>) -> f64 {
        let noise = self.normal.sample(&mut self.rng);
        let dip = self.rng.random_bool(self.cfg.dip_rate.clamp(0.0, 1.0));
        let Some(i) = i else {
            // A prompt about nothing in the scene: the model keeps trying.
            return (0.9 + noise).clamp(0.0, 1.0);
        };
        let model = self.items[i].p_model;
        if let (Some(m), true) = (model, self.items[i].done) {
            // A late head: each reply after done says "in progress" with probability `lag`
            // (drawn once per item, when the first reply after done comes).
            if self.items[i].lag_left.is_none() {
                let mut k = 0u32;
                while k < 1000 && self.rng.random_bool(m.lag.clamp(0.0, 0.999)) {
                    k += 1;
                }
                self.items[i].lag_left = Some(k);
            }
            if let Some(left) = self.items[i].lag_left.filter(|&l| l > 0) {
                self.items[i].lag_left = Some(left - 1);
                return (0.97 + noise).clamp(0.0, 1.0);
            }
        }
        let item = &self.items[i];
        let base = if item.done {
            0.03
        } else if dip {
            self.cfg.dip_p
        } else {
            // Confident while working, less so near the end, but above 0.35 until done.
            let x = item.progress();
            let (start, len) = match model {
                Some(m) => (1.0 - m.ramp, m.ramp.max(1e-9)),
                None => (0.85, 0.15),
            };
            if x < start {
                0.97
            } else {
                0.97 - (x - start) / len * 0.6
            }
        };
        (base + noise).clamp(0.0, 1.0)
    }

    /// A synthetic embedding: one direction that flips when the item's work is done, one that
    /// grows with its progress, and Gaussian noise on every dimension.
    pub(super) fn features(&mut self, i: Option<usize>) -> Vec<f32> {
        let (x, done) = i.map_or((0.0, false), |i| {
            (self.items[i].progress(), self.items[i].done)
        });
        let sign = |k: usize, salt: usize| {
            if (k.wrapping_mul(2_654_435_761).wrapping_add(salt) >> 7) & 1 == 0 {
                1.0
            } else {
                -1.0
            }
        };
        let noise =
            Normal::new(0.0, self.cfg.feature_noise.max(0.0)).expect("a non-negative deviation");
        (0..self.cfg.feature_dim)
            .map(|k| {
                let phase = if done { -0.6 } else { 0.6 };
                let v = phase * sign(k, 0) + 0.4 * x * sign(k, 977) + noise.sample(&mut self.rng);
                v as f32
            })
            .collect()
    }

    pub(super) fn chunk(&self, i: Option<usize>) -> Actions {
        let dof = self.pose.len();
        let horizon = self.cfg.horizon.max(1);
        let phase = i.map_or(0.0, |i| self.items[i].progress()) as f32;
        let dims: &[usize] = i.map_or(&[], |i| &self.items[i].dims);
        let mut data = Vec::with_capacity(horizon * dof);
        for _ in 0..horizon {
            data.extend_from_slice(&self.pose);
        }
        // Small, smooth motions of the stage's arm around the current pose:
        // sin(a_d + 0.05·step), expanded so that only a sine and cosine per joint are computed
        // per inference, since this runs for every inference of every simulated episode.
        let start: Vec<(usize, f32, f32)> = dims
            .iter()
            .filter(|&&d| d < dof)
            .map(|&d| {
                let (s, c) = (phase * 6.0 + d as f32).sin_cos();
                (d, 0.002 * s, 0.002 * c)
            })
            .collect();
        for (row, &(s_step, c_step)) in data.chunks_exact_mut(dof).zip(&self.step_table) {
            for &(d, s, c) in &start {
                row[d] += s * c_step + c * s_step;
            }
        }
        Actions { horizon, dof, data }
    }

    pub(super) fn image(&mut self, cam: usize, level: u8) -> Bytes {
        let (h, w) = (self.cfg.image_height, self.cfg.image_width);
        let value = level ^ (cam as u8 * 40);
        if self.images.len() <= cam {
            self.images.resize(cam + 1, (0, Bytes::new()));
        }
        let cached = &self.images[cam];
        if cached.0 == value && cached.1.len() == 3 * h * w {
            return cached.1.clone();
        }
        let data = Bytes::from(vec![value; 3 * h * w]);
        self.images[cam] = (value, data.clone());
        data
    }
}

impl WorldState {
    /// The robot's answer to a chunk during which the item slipped.
    pub(super) fn slip_reported(&mut self) -> Result<(), RobotError> {
        if let Some(dims) = self.slipped.take() {
            return Err(
                RobotError::new("dropped", "the item slipped from the gripper").on_dims(dims),
            );
        }
        Ok(())
    }
}

pub(super) fn round6(x: f64) -> f64 {
    (x * 1e6).round() / 1e6
}

impl WorldState {
    /// The robot stopped lane `l`'s arm: how late, if its item was done.
    pub(super) fn stopped(&mut self, l: usize) {
        if let Some(i) = self.active[l] {
            let now = self.clock.now();
            if let Some(at) = self.items[i].done_at.take() {
                let stage = self.items[i].stage.clone();
                self.truth
                    .stop_latency
                    .push((stage, now.saturating_sub(at)));
            }
        }
    }

    /// Lane `l`'s arm is home: a done item is left behind, an undone one gets a new attempt.
    pub(super) fn homed(&mut self, l: usize) {
        if let Some(i) = self.active[l] {
            if self.items[i].done {
                self.released[l] = true;
            } else {
                self.items[i].attempts += 1;
                self.items[i].fresh = true;
            }
        }
    }
}
