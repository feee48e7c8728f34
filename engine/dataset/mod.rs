//! Recording runs as LeRobot datasets (format v3.0), for training.
//!
//! Layout, as LeRobot v3.0 has it: `meta/info.json` (features, fps, counts, paths),
//! `meta/tasks.parquet` (`task_index`, indexed by `task` as pandas reads it, as LeRobot does), `meta/episodes/chunk-000/file-000.parquet`
//! (one row per episode: `episode_index`, `tasks`, `length`, where its rows are), and the
//! frames under `data/chunk-NNN/file-MMM.parquet`. One episode is one stage attempt, its prompt
//! the task. Each executed step is one frame: `observation.state`, `observation.images.<camera>`
//! (an `image` feature: `{bytes: PNG, path: null}`, height × width × 3), `action` (the command
//! after the safety rules), `timestamp` (`frame_index / fps`), `frame_index`, `episode_index`,
//! `index`, `task_index`, `subtask.in_progress` (1 while the subtask is in progress, 0 once it
//! is done: the paper's 1…1 0…0) and `subtask.label_source`: `truth` where the simulator says
//! when the work was done, `operator` where the operator said how the attempt ended (`done`,
//! or the answer to a confirmation), else `transition` (every executed frame of an attempt was
//! in progress: the stage had not completed when it was executed). With `features` in the replies,
//! `observation.vla_features` holds them (the reply whose chunk the frame executes), which
//! `seqrun head fit` reads.
//!
//! `meta/stats.json` holds each feature's normalisation statistics (`stats.rs`). With
//! [`Recorder::per_run`] the run is one episode instead, its stage attempts LeRobot's subtask
//! annotations (`meta/subtasks.parquet`, a per-frame `subtask_index`, per-episode
//! `subtask_names`, `subtask_start_frames`, `subtask_end_frames` and their times).
//!
//! In a parallel region several stage attempts run at once, each its own episode: a control
//! step's frame goes to every attempt that is running (started and not yet stopped), labelled
//! for each, so the frame of a merged step appears once per branch, with that branch's prompt.
//!
//! Durability: each episode is its own data file, written whole when the attempt ends (its
//! `transition`, or the end of the run: to a hidden temporary name, then renamed), and the
//! `meta/` files are rewritten the same way after it. A run stopped by SIGINT or SIGTERM closes
//! its last episode; after `kill -9` the dataset holds every episode whose attempt had ended,
//! and nothing of the one running (the attempt of the trace's last `transition` may be missing
//! too, if the kill fell between the two writes). A write error is a trace error: the run
//! stops, the robot is sent home.
//!
//! Invariants: the recorder only writes what the run did (frames are what the robot executed,
//! labels what ground truth or the transitions say); it never decides anything about the run.

mod adapters;
mod read;
mod stats;

use std::collections::BTreeMap;
use std::io;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use arrow_array::builder::{ListBuilder, StringBuilder};
use arrow_array::{
    ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, Int64Array, RecordBatch, StringArray,
    StructArray,
};
use arrow_schema::{DataType, Field, Schema};

use crate::exec::{Observation, Reply, Robot, RobotError, Vla, VlaError};
use crate::trace::{Event, TraceSink};
pub use adapters::{RecordingRobot, RecordingVla};
pub use read::*;

/// Frames per data file directory, as LeRobot's `chunks_size`.
const CHUNK: usize = 1000;

/// A recording in progress; cheap to clone (the sink, the robot and the VLA wrappers share it).
#[derive(Clone)]
pub struct Recorder(Arc<Mutex<State>>);

struct State {
    dir: PathBuf,
    /// The dataset's frame rate: the control rate over `every`.
    fps: f64,
    /// Every `every`th executed row of an episode is a frame.
    every: usize,
    robot_type: Option<String>,
    dof: usize,
    /// Values of `observation.state`: the robot's `dof` positions and whatever it measures
    /// besides, as its first recorded observation has them (later ones are cut or padded
    /// with NaN to it); `None` until then.
    state_dim: Option<usize>,
    /// The names of the state's values (`robot.state`), written where they fit its width.
    state_names: Vec<String>,
    tasks: Vec<String>,
    episodes: Vec<EpisodeMeta>,
    /// The stage attempts being recorded, in the order they started: one, or in a parallel
    /// region one per branch.
    open: Vec<Episode>,
    /// Numbers the attempts, so a frame finds its episode after others ended.
    started: u64,
    total_frames: usize,
    /// `[height, width]` per camera, from the first frame.
    cameras: Vec<(String, [usize; 2])>,
    /// Width of `observation.vla_features`, once a reply carried features.
    feature_dim: Option<usize>,
    /// The features of the latest reply, by prompt (the reply whose chunk executes).
    features: BTreeMap<String, Vec<f32>>,
    /// Labels come from the simulated robot's ground truth.
    truth: bool,
    /// `meta/stats.json`, over every frame written.
    stats: stats::Stats,
    /// One episode per run, with this task (the task file's description); `tasks` are then
    /// its subtasks. `None`: one episode per stage attempt.
    per_run: Option<String>,
    /// The run's frames so far (one episode per run): each attempt's, by its serial and
    /// prompt, merged into one when the run ends.
    run_frames: Vec<(u64, usize, &'static str, Frame)>,
    /// Rows the robot executed in the run so far.
    run_rows: usize,
}

struct Episode {
    serial: u64,
    stage: String,
    task_index: usize,
    frames: Vec<Frame>,
    /// Rows the robot executed in this attempt so far.
    rows: usize,
    /// The attempt's stop: it takes no more frames (its arm goes home while others work).
    stopped: bool,
    /// The simulator said the work is done.
    done: bool,
    /// Labelled by ground truth (the robot is simulated).
    truth: bool,
    /// The operator said how the attempt ended (`done`, `confirm` or `reject`).
    operator: bool,
}

impl Episode {
    fn label_source(&self) -> &'static str {
        if self.truth {
            "truth"
        } else if self.operator {
            "operator"
        } else {
            "transition"
        }
    }
}

struct Frame {
    /// The run's row it was taken before: one control step, whichever attempts took it.
    step: usize,
    state: Vec<f32>,
    /// PNG, per camera.
    images: Vec<Vec<u8>>,
    /// Each image's pixel statistics, per camera.
    pixels: Vec<stats::Moments>,
    action: Vec<f32>,
    in_progress: bool,
    features: Option<Vec<f32>>,
}

struct EpisodeMeta {
    index: usize,
    task: String,
    length: usize,
    from: usize,
    label_source: &'static str,
    /// One episode per run: each stage attempt's prompt and its first and last frame
    /// (inclusive), in the order the attempts started.
    subtasks: Vec<(String, usize, usize)>,
}

/// What one episode writes: its frames, in order, with each frame's task, label source and
/// (one episode per run) subtask.
struct Written<'a> {
    frames: Vec<&'a Frame>,
    task_index: usize,
    sources: Vec<&'static str>,
    subtasks: Option<Vec<i64>>,
}

impl Recorder {
    /// A recording into `dir` (created; it must not hold a dataset already) of every
    /// `every`th row the robot executes at `control_hz`. `truth`: the robot is the simulator's,
    /// whose ground truth (`truth` events) labels the frames.
    pub fn create(
        dir: &Path,
        control_hz: f64,
        every: usize,
        dof: usize,
        robot_type: Option<String>,
        truth: bool,
    ) -> io::Result<Recorder> {
        if dir.join("meta").join("info.json").exists() {
            return Err(io::Error::new(
                io::ErrorKind::AlreadyExists,
                format!("{} already holds a dataset", dir.display()),
            ));
        }
        std::fs::create_dir_all(dir.join("meta"))?;
        let every = every.max(1);
        Ok(Recorder(Arc::new(Mutex::new(State {
            dir: dir.to_owned(),
            fps: control_hz / every as f64,
            every,
            robot_type,
            dof,
            state_dim: None,
            state_names: Vec::new(),
            tasks: Vec::new(),
            episodes: Vec::new(),
            open: Vec::new(),
            started: 0,
            total_frames: 0,
            cameras: Vec::new(),
            feature_dim: None,
            features: BTreeMap::new(),
            truth,
            stats: stats::Stats::default(),
            per_run: None,
            run_frames: Vec::new(),
            run_rows: 0,
        }))))
    }

    /// Names the state's values in `meta/info.json` (`robot.state`), where the recorded state
    /// has as many, so that a detector fitted on the dataset reads them by name.
    pub fn with_state_names(self, names: &[String]) -> Recorder {
        self.lock().state_names = names.to_vec();
        self
    }

    /// Records one episode per run instead of one per stage attempt: `task` (the task file's
    /// description) as its task, the stage attempts as its subtasks (LeRobot's subtask
    /// annotations: `meta/subtasks.parquet`, a per-frame `subtask_index`, and per episode
    /// `subtask_names`, `subtask_start_frames`, `subtask_end_frames` and their times). The
    /// episode is written when the run ends.
    pub fn per_run(self, task: String) -> Self {
        self.lock().per_run = Some(task);
        self
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.0.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Episodes written so far.
    pub fn episodes(&self) -> usize {
        self.lock().episodes.len()
    }

    /// Wraps the robot so that every executed step becomes a frame.
    pub fn robot<R: Robot>(&self, inner: R) -> RecordingRobot<R> {
        RecordingRobot {
            inner,
            recorder: self.clone(),
            last: None,
        }
    }

    /// Wraps the VLA so that frames carry the features of the reply they execute.
    pub fn vla<V: Vla>(&self, inner: V) -> RecordingVla<V> {
        RecordingVla {
            inner,
            recorder: self.clone(),
        }
    }

    /// Which of a chunk's `rows` rows each attempt being recorded takes a frame before (every
    /// `every`th of its own), and the union of them, ascending.
    fn plan(&self, rows: usize) -> Plan {
        let s = self.lock();
        let mut plan = Plan::default();
        for ep in s.open.iter().filter(|e| !e.stopped) {
            // One episode per run takes every `every`th row of the run, whoever executes it.
            let done = if s.per_run.is_some() {
                s.run_rows
            } else {
                ep.rows
            };
            let wants: Vec<usize> = (0..rows).filter(|i| (done + i) % s.every == 0).collect();
            plan.rows.extend(&wants);
            plan.stages
                .push((ep.stage.clone(), s.tasks[ep.task_index].clone()));
            plan.takers.push((ep.serial, wants));
        }
        plan.rows.sort_unstable();
        plan.rows.dedup();
        plan
    }

    /// The frames of one action row, executed from `obs`: one per attempt of `plan` that takes
    /// it, labelled by the robot's own ground truth where it gave one (`labels`, by the plan's
    /// stages), else by what is known before it is executed.
    fn frames(
        &self,
        plan: &Plan,
        row: usize,
        obs: &Observation,
        action: &[f32],
        labels: &[Option<bool>],
        out: &mut Vec<(u64, Frame)>,
    ) -> io::Result<()> {
        let takers: Vec<(usize, u64)> = plan
            .takers
            .iter()
            .enumerate()
            .filter(|(_, (_, wants))| wants.contains(&row))
            .map(|(k, (serial, _))| (k, *serial))
            .collect();
        if takers.is_empty() {
            return Ok(());
        }
        let (images, pixels): (Vec<_>, Vec<_>) = obs
            .images
            .iter()
            .map(png_hwc)
            .collect::<io::Result<Vec<_>>>()?
            .into_iter()
            .unzip();
        let mut s = self.lock();
        let s = &mut *s;
        let dof = s.dof;
        s.state_dim.get_or_insert(dof.max(obs.state.len()));
        if s.cameras.is_empty() {
            s.cameras = obs
                .images
                .iter()
                .map(|i| (i.name.clone(), hw(&i.shape)))
                .collect();
        }
        for (k, serial) in takers {
            let Some(ep) = s.open.iter_mut().find(|e| e.serial == serial) else {
                continue;
            };
            let truth = labels.get(k).copied().flatten();
            if truth.is_some() {
                ep.truth = true;
            }
            let prompt = &s.tasks[ep.task_index];
            out.push((
                serial,
                Frame {
                    step: s.run_rows + row,
                    state: obs.state.clone(),
                    images: images.clone(),
                    pixels: pixels.clone(),
                    action: action.to_vec(),
                    in_progress: truth.unwrap_or(!(ep.truth && ep.done)),
                    features: s.features.get(prompt).cloned(),
                },
            ));
        }
        Ok(())
    }

    /// Adds the frames of a chunk of `rows` rows the robot executed whole.
    fn commit(&self, plan: &Plan, frames: Vec<(u64, Frame)>, rows: usize) {
        let mut s = self.lock();
        s.run_rows += rows;
        for ep in s.open.iter_mut() {
            if plan.takers.iter().any(|(serial, _)| *serial == ep.serial) {
                ep.rows += rows;
            }
        }
        for (serial, f) in frames {
            if let Some(ep) = s.open.iter_mut().find(|e| e.serial == serial) {
                ep.frames.push(f);
            }
        }
    }
}

/// What a chunk records: the attempts running as it starts.
#[derive(Default)]
struct Plan {
    /// The rows any attempt takes a frame before.
    rows: Vec<usize>,
    /// Each attempt's stage and prompt, as the robot is told them.
    stages: Vec<(String, String)>,
    /// Each attempt's serial and the rows it takes, in the order of `stages`.
    takers: Vec<(u64, Vec<usize>)>,
}

/// Height and width of a CHW or HWC image.
fn hw(shape: &[usize]) -> [usize; 2] {
    match shape {
        [3, h, w] => [*h, *w],
        [h, w, _] => [*h, *w],
        _ => [0, 0],
    }
}

/// A camera image as PNG, height × width × RGB, and its pixels' statistics.
fn png_hwc(img: &crate::exec::Image) -> io::Result<(Vec<u8>, stats::Moments)> {
    let bad = |m: String| io::Error::new(io::ErrorKind::InvalidData, m);
    let (h, w, hwc) = match img.shape[..] {
        [3, h, w] => (h, w, false),
        [h, w, 3] => (h, w, true),
        _ => return Err(bad(format!("image {} has shape {:?}", img.name, img.shape))),
    };
    let data: Vec<u8> = if hwc {
        img.data.to_vec()
    } else {
        let plane = h * w;
        (0..plane)
            .flat_map(|i| (0..3).map(move |c| (c, i)))
            .map(|(c, i)| img.data[c * plane + i])
            .collect()
    };
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w as u32, h as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header().map_err(|e| bad(e.to_string()))?;
        writer
            .write_image_data(&data)
            .map_err(|e| bad(e.to_string()))?;
    }
    Ok((out, stats::pixels(&data)))
}

impl TraceSink for Recorder {
    fn needs_line(&self) -> bool {
        false
    }

    fn record(&mut self, event: &Event, _: &str) -> io::Result<()> {
        match event {
            // An attempt is written when it ends (its transition, or the end of the run).
            Event::Transition { from, .. } => self.lock().finish(Some(from))?,
            Event::RunFinished { .. } => {
                let mut s = self.lock();
                s.finish(None)?;
                if s.per_run.is_some() {
                    s.write_run()?;
                }
            }
            Event::StageStarted { stage, prompt, .. } => {
                let mut s = self.lock();
                // An attempt of the same stage that never saw its transition ends here.
                s.finish(Some(stage))?;
                let task_index = match s.tasks.iter().position(|t| t == prompt) {
                    Some(i) => i,
                    None => {
                        s.tasks.push(prompt.clone());
                        s.tasks.len() - 1
                    }
                };
                s.started += 1;
                let (serial, truth) = (s.started, s.truth);
                s.open.push(Episode {
                    serial,
                    stage: stage.clone(),
                    task_index,
                    frames: Vec::new(),
                    rows: 0,
                    stopped: false,
                    done: false,
                    truth,
                    operator: false,
                });
                s.features.remove(prompt);
            }
            // In a parallel region a branch's stop ends its frames: its arm goes home while the
            // other works. (In a sequence nothing executes between a stop and the transition,
            // and a paused attempt goes on when it resumes.)
            Event::Stop {
                stage,
                branch: Some(_),
                reason,
                ..
            } if reason != "pause" => {
                for ep in self.lock().open.iter_mut().filter(|e| &e.stage == stage) {
                    ep.stopped = true;
                }
            }
            Event::Operator {
                action,
                stage: Some(stage),
                accepted: true,
                ..
            } if matches!(action.as_str(), "done" | "confirm" | "reject") => {
                for ep in self.lock().open.iter_mut().filter(|e| &e.stage == stage) {
                    ep.operator = true;
                }
            }
            Event::Truth { stage, what, .. } if what == "complete" => {
                for ep in self.lock().open.iter_mut().filter(|e| &e.stage == stage) {
                    ep.done = true;
                }
            }
            _ => {}
        }
        Ok(())
    }
}

impl State {
    fn state_dim(&self) -> usize {
        self.state_dim.unwrap_or(self.dof)
    }

    /// Writes the attempts of `stage` (every one, for `None`) that have frames, and the
    /// metadata after them. Episodes are numbered in the order they are written.
    fn finish(&mut self, stage: Option<&str>) -> io::Result<()> {
        let mut k = 0;
        while k < self.open.len() {
            if stage.is_some_and(|s| s != self.open[k].stage) {
                k += 1;
                continue;
            }
            let ep = self.open.remove(k);
            if ep.frames.is_empty() {
                continue;
            }
            if self.per_run.is_some() {
                let source = ep.label_source();
                let (serial, task) = (ep.serial, ep.task_index);
                self.run_frames
                    .extend(ep.frames.into_iter().map(|f| (serial, task, source, f)));
            } else {
                self.write(ep)?;
            }
        }
        Ok(())
    }

    /// Writes the run's one episode: a frame per control step recorded (in a parallel
    /// region, the earliest-started attempt's), each attempt's span its subtask.
    fn write_run(&mut self) -> io::Result<()> {
        let mut frames = std::mem::take(&mut self.run_frames);
        if frames.is_empty() {
            return Ok(());
        }
        frames.sort_by_key(|(serial, _, _, f)| (f.step, *serial));
        // Each attempt's first and last step, in the order the attempts started.
        let mut spans: Vec<(u64, usize, usize, usize)> = Vec::new();
        for (serial, task, _, f) in &frames {
            match spans.iter_mut().find(|s| s.0 == *serial) {
                Some(s) => {
                    s.2 = s.2.min(f.step);
                    s.3 = s.3.max(f.step);
                }
                None => spans.push((*serial, *task, f.step, f.step)),
            }
        }
        spans.sort_by_key(|s| s.0);
        let mut kept: Vec<&(u64, usize, &'static str, Frame)> = Vec::new();
        for f in &frames {
            if kept.last().is_none_or(|k| k.3.step != f.3.step) {
                kept.push(f);
            }
        }
        let at = |step: usize| kept.partition_point(|k| k.3.step < step);
        let subtasks = spans
            .iter()
            .map(|&(_, task, first, last)| (self.tasks[task].clone(), at(first), at(last)))
            .collect();
        let written = Written {
            frames: kept.iter().map(|k| &k.3).collect(),
            task_index: 0,
            sources: kept.iter().map(|k| k.2).collect(),
            subtasks: Some(kept.iter().map(|k| k.1 as i64).collect()),
        };
        let task = self.per_run.clone().unwrap_or_default();
        self.write_episode(&written, task, subtasks)
    }

    fn write(&mut self, ep: Episode) -> io::Result<()> {
        let source = ep.label_source();
        let written = Written {
            frames: ep.frames.iter().collect(),
            task_index: ep.task_index,
            sources: vec![source; ep.frames.len()],
            subtasks: None,
        };
        let task = self.tasks[ep.task_index].clone();
        self.write_episode(&written, task, Vec::new())
    }

    fn write_episode(
        &mut self,
        ep: &Written<'_>,
        task: String,
        subtasks: Vec<(String, usize, usize)>,
    ) -> io::Result<()> {
        let index = self.episodes.len();
        if self.feature_dim.is_none() {
            self.feature_dim = ep
                .frames
                .iter()
                .find_map(|f| f.features.as_ref().map(Vec::len));
        }
        let from = self.total_frames;
        let batch = self.frames_batch(ep, index, from).map_err(arrow_err)?;
        let path = self.dir.join(data_path(index));
        write_parquet(&path, &batch)?;
        self.count(ep, index, from);
        self.total_frames += ep.frames.len();
        let first = ep.sources.first().copied().unwrap_or("transition");
        self.episodes.push(EpisodeMeta {
            index,
            task,
            length: ep.frames.len(),
            from,
            label_source: if ep.sources.iter().all(|s| *s == first) {
                first
            } else {
                "mixed"
            },
            subtasks,
        });
        self.write_meta()
    }

    /// Adds an episode's frames to the dataset's statistics, feature by feature as
    /// `frames_batch` writes them.
    fn count(&mut self, ep: &Written<'_>, index: usize, from: usize) {
        let f64s = |v: &[f32]| v.iter().map(|&x| f64::from(x)).collect::<Vec<_>>();
        let state_dim = self.state_dim();
        let s = &mut self.stats;
        for (i, f) in ep.frames.iter().enumerate() {
            let mut state = f64s(&f.state);
            state.resize(state_dim, f64::NAN);
            s.add("observation.state", &state);
            for (k, (cam, _)) in self.cameras.iter().enumerate() {
                if let Some(px) = f.pixels.get(k) {
                    s.add_image(&format!("observation.images.{cam}"), px);
                }
            }
            let mut action = f64s(&f.action);
            action.resize(self.dof, f64::NAN);
            s.add("action", &action);
            if let Some(dim) = self.feature_dim {
                let mut v = f64s(f.features.as_deref().unwrap_or(&[]));
                v.resize(dim, f64::NAN);
                s.add("observation.vla_features", &v);
            }
            s.add("timestamp", &[f64::from((i as f64 / self.fps) as f32)]);
            s.add("frame_index", &[i as f64]);
            s.add("episode_index", &[index as f64]);
            s.add("index", &[(from + i) as f64]);
            s.add("task_index", &[ep.task_index as f64]);
            if let Some(sub) = &ep.subtasks {
                s.add("subtask_index", &[sub[i] as f64]);
            }
            s.add("subtask.in_progress", &[f64::from(u8::from(f.in_progress))]);
            s.count("subtask.label_source");
        }
    }

    fn frames_batch(
        &self,
        ep: &Written<'_>,
        index: usize,
        from: usize,
    ) -> Result<RecordBatch, arrow_schema::ArrowError> {
        let n = ep.frames.len();
        let dof = self.dof;
        let floats = |get: &dyn Fn(&Frame) -> &[f32],
                      width: usize|
         -> Result<ArrayRef, arrow_schema::ArrowError> {
            let mut values = Vec::with_capacity(n * width);
            for f in &ep.frames {
                let v = get(f);
                values.extend((0..width).map(|k| v.get(k).copied().unwrap_or(f32::NAN)));
            }
            Ok(Arc::new(FixedSizeListArray::try_new(
                Arc::new(Field::new("item", DataType::Float32, true)),
                width as i32,
                Arc::new(Float32Array::from(values)),
                None,
            )?))
        };
        let mut fields = Vec::new();
        let mut columns: Vec<ArrayRef> = Vec::new();
        let mut add = |name: &str, col: ArrayRef| {
            fields.push(Field::new(name, col.data_type().clone(), false));
            columns.push(col);
        };
        add(
            "observation.state",
            floats(&|f| &f.state, self.state_dim())?,
        );
        for (k, (cam, _)) in self.cameras.iter().enumerate() {
            let bytes = BinaryArray::from_iter_values(
                ep.frames
                    .iter()
                    .map(|f| f.images.get(k).map_or(&[][..], Vec::as_slice)),
            );
            let paths = StringArray::from(vec![None::<&str>; n]);
            let image = StructArray::from(vec![
                (
                    Arc::new(Field::new("bytes", DataType::Binary, true)),
                    Arc::new(bytes) as ArrayRef,
                ),
                (
                    Arc::new(Field::new("path", DataType::Utf8, true)),
                    Arc::new(paths) as ArrayRef,
                ),
            ]);
            add(&format!("observation.images.{cam}"), Arc::new(image));
        }
        add("action", floats(&|f| &f.action, dof)?);
        if let Some(dim) = self.feature_dim {
            add(
                "observation.vla_features",
                floats(&|f| f.features.as_deref().unwrap_or(&[]), dim)?,
            );
        }
        let fps = self.fps;
        add(
            "timestamp",
            Arc::new(Float32Array::from_iter_values(
                (0..n).map(|i| (i as f64 / fps) as f32),
            )),
        );
        let ints = |f: &dyn Fn(usize) -> i64| -> ArrayRef {
            Arc::new(Int64Array::from_iter_values((0..n).map(f)))
        };
        add("frame_index", ints(&|i| i as i64));
        add("episode_index", ints(&|_| index as i64));
        add("index", ints(&|i| (from + i) as i64));
        add("task_index", ints(&|_| ep.task_index as i64));
        if let Some(sub) = &ep.subtasks {
            add("subtask_index", ints(&|i| sub[i]));
        }
        add(
            "subtask.in_progress",
            ints(&|i| i64::from(ep.frames[i].in_progress)),
        );
        add(
            "subtask.label_source",
            Arc::new(StringArray::from(ep.sources.clone())),
        );
        RecordBatch::try_new(Arc::new(Schema::new(fields)), columns)
    }

    fn write_meta(&self) -> io::Result<()> {
        // One episode per run: the run's task, its stage attempts' prompts the subtasks.
        let tasks: Vec<String> = match &self.per_run {
            Some(task) => vec![task.clone()],
            None => self.tasks.clone(),
        };
        write_parquet(
            &self.dir.join("meta/tasks.parquet"),
            &indexed("task", &tasks)?,
        )?;
        if self.per_run.is_some() {
            write_parquet(
                &self.dir.join("meta/subtasks.parquet"),
                &indexed("subtask", &self.tasks)?,
            )?;
        }
        // Episodes.
        let e = &self.episodes;
        let mut task_lists = ListBuilder::new(StringBuilder::new());
        for ep in e {
            task_lists.values().append_value(&ep.task);
            task_lists.append(true);
        }
        let col = |f: &dyn Fn(&EpisodeMeta) -> i64| -> ArrayRef {
            Arc::new(Int64Array::from_iter_values(e.iter().map(f)))
        };
        let tasks_col: ArrayRef = Arc::new(task_lists.finish());
        let mut columns: Vec<(&str, ArrayRef)> = vec![
            ("episode_index", col(&|m| m.index as i64)),
            ("tasks", tasks_col),
            ("length", col(&|m| m.length as i64)),
            ("data/chunk_index", col(&|m| (m.index / CHUNK) as i64)),
            ("data/file_index", col(&|m| (m.index % CHUNK) as i64)),
            ("dataset_from_index", col(&|m| m.from as i64)),
            ("dataset_to_index", col(&|m| (m.from + m.length) as i64)),
            ("meta/episodes/chunk_index", col(&|_| 0)),
            ("meta/episodes/file_index", col(&|_| 0)),
            (
                "subtask.label_source",
                Arc::new(StringArray::from_iter_values(
                    e.iter().map(|m| m.label_source),
                )),
            ),
        ];
        if self.per_run.is_some() {
            // LeRobot's subtask annotations, as its stage-aware reward model (SARM) reads them:
            // frames relative to the episode, the end frame inclusive; times in seconds.
            let fps = self.fps;
            let mut names = ListBuilder::new(StringBuilder::new());
            let ints = |f: &dyn Fn(&(String, usize, usize)) -> usize| -> ArrayRef {
                let mut b = ListBuilder::new(arrow_array::builder::Int64Builder::new());
                for ep in e {
                    for s in &ep.subtasks {
                        b.values().append_value(f(s) as i64);
                    }
                    b.append(true);
                }
                Arc::new(b.finish())
            };
            let starts = ints(&|s| s.1);
            let ends = ints(&|s| s.2);
            let times = |f: &dyn Fn(&(String, usize, usize)) -> usize| -> ArrayRef {
                let mut b = ListBuilder::new(arrow_array::builder::Float64Builder::new());
                for ep in e {
                    for s in &ep.subtasks {
                        b.values().append_value(f(s) as f64 / fps);
                    }
                    b.append(true);
                }
                Arc::new(b.finish())
            };
            for ep in e {
                for (name, _, _) in &ep.subtasks {
                    names.values().append_value(name);
                }
                names.append(true);
            }
            columns.push(("subtask_names", Arc::new(names.finish())));
            columns.push(("subtask_start_frames", starts));
            columns.push(("subtask_end_frames", ends));
            columns.push(("subtask_start_times", times(&|s| s.1)));
            columns.push(("subtask_end_times", times(&|s| s.2)));
        }
        let schema = Schema::new(
            columns
                .iter()
                .map(|(n, c)| Field::new(*n, c.data_type().clone(), false))
                .collect::<Vec<_>>(),
        );
        let episodes = RecordBatch::try_new(
            Arc::new(schema),
            columns.into_iter().map(|(_, c)| c).collect(),
        )
        .map_err(arrow_err)?;
        write_parquet(
            &self.dir.join("meta/episodes/chunk-000/file-000.parquet"),
            &episodes,
        )?;
        write_atomic(
            &self.dir.join("meta/stats.json"),
            serde_json::to_string_pretty(&self.stats.json())
                .expect("stats are JSON")
                .as_bytes(),
        )?;
        write_atomic(
            &self.dir.join("meta/info.json"),
            serde_json::to_string_pretty(&self.info())
                .expect("info is JSON")
                .as_bytes(),
        )
    }

    fn info(&self) -> serde_json::Value {
        use serde_json::json;
        let vector = |n: usize| json!({"dtype": "float32", "shape": [n], "names": null});
        let scalar = |dtype: &str| json!({"dtype": dtype, "shape": [1], "names": null});
        let mut features = BTreeMap::new();
        let mut state = vector(self.state_dim());
        if !self.state_names.is_empty() && self.state_names.len() == self.state_dim() {
            state["names"] = json!(self.state_names);
        }
        features.insert("observation.state".to_owned(), state);
        for (cam, [h, w]) in &self.cameras {
            features.insert(
                format!("observation.images.{cam}"),
                json!({"dtype": "image", "shape": [h, w, 3], "names": ["height", "width", "channels"]}),
            );
        }
        features.insert("action".to_owned(), vector(self.dof));
        if let Some(d) = self.feature_dim {
            features.insert("observation.vla_features".to_owned(), vector(d));
        }
        features.insert("timestamp".to_owned(), scalar("float32"));
        for k in [
            "frame_index",
            "episode_index",
            "index",
            "task_index",
            "subtask.in_progress",
        ] {
            features.insert(k.to_owned(), scalar("int64"));
        }
        if self.per_run.is_some() {
            features.insert("subtask_index".to_owned(), scalar("int64"));
        }
        features.insert("subtask.label_source".to_owned(), scalar("string"));
        let n = self.episodes.len();
        json!({
            "codebase_version": "v3.0",
            "robot_type": self.robot_type,
            "total_episodes": n,
            "total_frames": self.total_frames,
            "total_tasks": if self.per_run.is_some() { 1 } else { self.tasks.len() },
            "chunks_size": CHUNK,
            "fps": self.fps,
            "splits": {"train": format!("0:{n}")},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": null,
            "features": features,
        })
    }
}

/// A DataFrame indexed by `name` (the strings), with a `{name}_index` column, as LeRobot
/// writes `meta/tasks.parquet` and `meta/subtasks.parquet` and reads them (`pd.read_parquet`,
/// the string of index `i` being `df.index[i]`): the `pandas` metadata names the index column.
fn indexed(name: &str, values: &[String]) -> io::Result<RecordBatch> {
    let index = format!("{name}_index");
    let pandas = serde_json::json!({
        "index_columns": [name],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": index, "field_name": index, "pandas_type": "int64",
             "numpy_type": "int64", "metadata": null},
            {"name": name, "field_name": name, "pandas_type": "unicode",
             "numpy_type": "object", "metadata": null},
        ],
        "creator": {"library": "seqrun", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.3",
    });
    let schema = Schema::new(vec![
        Field::new(&index, DataType::Int64, false),
        Field::new(name, DataType::Utf8, false),
    ])
    .with_metadata([("pandas".to_owned(), pandas.to_string())].into());
    RecordBatch::try_new(
        Arc::new(schema),
        vec![
            Arc::new(Int64Array::from_iter_values(0..values.len() as i64)),
            Arc::new(StringArray::from_iter_values(values)),
        ],
    )
    .map_err(arrow_err)
}

fn data_path(episode: usize) -> String {
    format!(
        "data/chunk-{:03}/file-{:03}.parquet",
        episode / CHUNK,
        episode % CHUNK
    )
}

fn arrow_err(e: arrow_schema::ArrowError) -> io::Error {
    io::Error::other(e.to_string())
}

/// Writes `bytes` to a hidden temporary file beside `path`, then renames it over `path`, so a
/// reader sees the old file or the new one, never half of one.
fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let tmp = temp_beside(path)?;
    std::fs::write(&tmp, bytes)?;
    std::fs::rename(&tmp, path)
}

fn temp_beside(path: &Path) -> io::Result<PathBuf> {
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir)?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    // A leading dot: pyarrow and LeRobot skip such files when they list a directory.
    Ok(dir.join(format!(".{name}.tmp")))
}

fn write_parquet(path: &Path, batch: &RecordBatch) -> io::Result<()> {
    let tmp = temp_beside(path)?;
    let file = std::fs::File::create(&tmp)?;
    let mut w = parquet::arrow::ArrowWriter::try_new(file, batch.schema(), None)
        .map_err(|e| io::Error::other(e.to_string()))?;
    w.write(batch)
        .map_err(|e| io::Error::other(e.to_string()))?;
    let file = w
        .into_inner()
        .map_err(|e| io::Error::other(e.to_string()))?;
    file.sync_all()?;
    drop(file);
    std::fs::rename(&tmp, path)
}
