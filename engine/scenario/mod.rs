//! Scenarios: snapshot tests of a task file's execution traces, for the people who write task
//! files (`seqrun test`).
//!
//! Layout: this file holds the scenario file's types (and so its JSON Schema), reads a
//! scenario with the task file's located diagnostics, and runs one case (one seed) on the
//! simulator. [`expect`] checks a case against the scenario's expectations, [`snapshot`]
//! reads and writes snapshot files in insta's format, and [`diff`] says how two traces differ
//! in a task author's terms: stage, inference, transition.
//!
//! Invariants: a case runs on the simulator's virtual time only, so its trace is a function of
//! the task file, the scenario and the seed, and the same inputs give the same snapshot byte
//! for byte. A snapshot is the trace with two fields of `run_started` redacted (`file_hash`
//! and `seqrun`: what the input file and the tool are, not what the run did), so an edit of a
//! comment or an upgrade that changes no behaviour keeps every snapshot. Nothing here writes a
//! file; [`snapshot`] does, and only beside the scenario.

pub mod diff;
pub mod expect;
pub mod snapshot;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::analysis::summary::Summary;
use crate::compile::TaskGraph;
use crate::exec::{Executor, RunInfo, RunResult};
use crate::sim::{Sim, SimConfig, Stall, Truth};
use crate::spec::convert::Cx;
use crate::spec::diag::{Diagnostic, did_you_mean};
use crate::spec::yaml::{self, Node};
use crate::spec::{LoadedTask, Span, TaskFileErrors};
use crate::trace::{Event, Memory, Tracer};

/// How scenario files are named: `candy.scenario.yaml` is a scenario, `candy.yaml` a task.
pub const SUFFIX: &str = ".scenario.yaml";

/// What stands in `run_started` for the redacted fields.
pub const REDACTED: &str = "[redacted]";

/// A scenario file: a task, the seeds to run it with, the simulator's settings and what every
/// run must show.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(title = "seqrun scenario")]
pub struct ScenarioFile {
    /// The task file, relative to this scenario file.
    #[schemars(length(min = 1))]
    pub task: String,
    /// Free text for people reading the file.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
    /// Simulator seeds: one run, and one snapshot, each.
    #[serde(default = "default_seeds")]
    #[schemars(length(min = 1))]
    pub seeds: Vec<u32>,
    /// The simulator's settings, as `seqrun run`'s `--sim-*` options; unset ones keep their
    /// defaults.
    #[serde(default)]
    pub sim: SimSettings,
    /// What every run must show, whatever its snapshot: these survive changes of the noise.
    #[serde(default)]
    pub expect: Expect,
}

fn default_seeds() -> Vec<u32> {
    vec![0]
}

/// The simulator's settings of a scenario.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SimSettings {
    /// Standard deviation of the noise on the simulated p (default 0.03).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(range(min = 0.0))]
    pub noise: Option<f64>,
    /// Probability per inference of a spurious dip of p.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(range(min = 0.0, max = 1.0))]
    pub dip_rate: Option<f64>,
    /// Probability per inference that the VLA does not answer.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(range(min = 0.0, max = 1.0))]
    pub fault_rate: Option<f64>,
    /// Stages that stall: `STAGE` (every attempt) or `STAGE:N` (its first N attempts).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub stalls: Vec<String>,
    /// Probability per attempt that the item slips from the gripper.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(range(min = 0.0, max = 1.0))]
    pub fail_rate: Option<f64>,
    /// Only items under these subtask or group ids slip; none: every item.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub fail_on: Vec<String>,
    /// Probability that an item is blocked at the start.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(range(min = 0.0, max = 1.0))]
    pub block_rate: Option<f64>,
    /// How long a blocked item stays blocked, at most (seconds).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(range(min = 0.0))]
    pub block_s: Option<f64>,
    /// Standard deviation of the noise on named outputs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(range(min = 0.0))]
    pub output_noise: Option<f64>,
    /// A model of p calibrated to a real head: `seqvla-j`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preset: Option<String>,
    /// Camera image size, `HEIGHTxWIDTH` (default 224x224).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(regex(pattern = r"^[0-9]+x[0-9]+$"))]
    pub image: Option<String>,
    /// The VLA also sends `features`, for a completion head in the engine.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub features: bool,
}

/// Expectations of a scenario: each is checked on every seed's run.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Expect {
    /// How the run ends.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub outcome: Option<OutcomeWord>,
    /// The stages that completed, in the order they did (a stage done twice is listed twice).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stages: Option<Vec<String>>,
    /// No stage completed before its work was done (by the simulator's ground truth).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub no_sequence_error: bool,
    /// The work of every stage of the task was done, by ground truth (recovery stages aside).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub truly_done: bool,
    /// Stages that must start at least once: a branch, a recovery, a retry taken.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub visits: Vec<String>,
    /// Stages that must never start.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub never_visits: Vec<String>,
    /// Transitions that must be taken at least once, as `FROM -> TO` (`TO` may be `end`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub transitions: Vec<String>,
    /// At most this many inferences in one attempt of a stage (`"*"`: of every stage).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub max_inferences: BTreeMap<String, u32>,
}

/// A run's outcome, as a scenario names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum OutcomeWord {
    Success,
    Aborted,
    Failed,
    Interrupted,
}

impl OutcomeWord {
    pub fn as_str(self) -> &'static str {
        match self {
            OutcomeWord::Success => "success",
            OutcomeWord::Aborted => "aborted",
            OutcomeWord::Failed => "failed",
            OutcomeWord::Interrupted => "interrupted",
        }
    }
}

/// The JSON Schema of scenario files, as `schema/scenario.schema.json` holds it.
pub fn json_schema_text() -> String {
    let schema = schemars::schema_for!(ScenarioFile);
    let mut s = serde_json::to_string_pretty(&schema).expect("a schema is JSON");
    s.push('\n');
    s
}

/// Why a scenario cannot run.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// The scenario file, or the task file it names, has errors: located, all of them.
    #[error(transparent)]
    Invalid(Box<TaskFileErrors>),
    #[error("{path}: {message}")]
    Compile { path: String, message: String },
}

/// A scenario, read and checked, with its task compiled.
pub struct Scenario {
    /// The scenario file, as it was found.
    pub path: PathBuf,
    /// Its name: the file name without `.scenario.yaml`.
    pub name: String,
    pub file: ScenarioFile,
    /// The task file, as the scenario names it: what a snapshot's `run_started` says.
    pub task_path: String,
    pub task: LoadedTask,
    pub graph: TaskGraph,
    heads: crate::signal::Signals,
}

impl Scenario {
    /// Where snapshots of this scenario live: `snapshots/` beside it.
    pub fn snapshot_dir(&self) -> PathBuf {
        self.path
            .parent()
            .unwrap_or_else(|| Path::new("."))
            .join("snapshots")
    }

    /// The snapshot file of one seed: `snapshots/NAME@seed-N.snap`.
    pub fn snapshot_path(&self, seed: u32) -> PathBuf {
        self.snapshot_dir()
            .join(format!("{}@seed-{seed}.snap", self.name))
    }

    /// The simulator's configuration for one seed.
    pub fn sim_config(&self, seed: u32) -> SimConfig {
        let s = &self.file.sim;
        let d = SimConfig::default();
        let (image_height, image_width) = s
            .image
            .as_deref()
            .and_then(|i| crate::sim::parse_image_size(i).ok())
            .unwrap_or((d.image_height, d.image_width));
        let mut cfg = SimConfig {
            seed: u64::from(seed),
            noise: s.noise.unwrap_or(d.noise),
            dip_rate: s.dip_rate.unwrap_or(d.dip_rate),
            fault_rate: s.fault_rate.unwrap_or(d.fault_rate),
            stalls: s.stalls.iter().filter_map(|t| t.parse().ok()).collect(),
            fail_rate: s.fail_rate.unwrap_or(d.fail_rate),
            fail_on: s.fail_on.clone(),
            block_rate: s.block_rate.unwrap_or(d.block_rate),
            block_s: s.block_s.unwrap_or(d.block_s),
            output_noise: s.output_noise.unwrap_or(d.output_noise),
            image_height,
            image_width,
            features: s.features,
            ..d
        };
        if let Some(name) = &s.preset {
            cfg.p_models = crate::sim::preset(name).unwrap_or_default();
            cfg.preset = Some(name.clone());
        }
        cfg
    }

    /// Runs one seed on the simulator, on virtual time.
    pub fn run(&self, seed: u32) -> Result<Case, crate::exec::ExecError> {
        let memory = Memory::default();
        let tracer = Tracer::new().with(memory.clone());
        let cfg = self.sim_config(seed);
        let info = RunInfo {
            file: self.task_path.clone(),
            file_hash: REDACTED.into(),
            vla: "sim".into(),
            robot: "sim".into(),
            seed: Some(cfg.seed),
            sim: Some(serde_json::to_value(&cfg).expect("the config is JSON")),
            ..RunInfo::default()
        };
        let rt = tokio::runtime::Builder::new_current_thread()
            .build()
            .expect("a current-thread runtime needs no resources");
        let sim = Sim::new(&self.graph, cfg, Some(tracer.clone()));
        let world = sim.world.clone();
        let mut ex = Executor::new(&self.graph, sim.vla, sim.robot, sim.clock, tracer)
            .with_signals(self.heads.clone());
        let result = rt.block_on(ex.run(info))?;
        let events = memory.events();
        Ok(Case {
            seed,
            snapshot: redact(&memory.jsonl()),
            summary: Summary::from_events(&events),
            events,
            truth: world.truth(),
            result,
        })
    }
}

/// One seed's run of a scenario.
pub struct Case {
    pub seed: u32,
    /// The trace as a snapshot holds it (redacted, without the last newline).
    pub snapshot: String,
    pub events: Vec<Event>,
    pub summary: Summary,
    pub truth: Truth,
    pub result: RunResult,
}

/// The trace as a snapshot holds it: `run_started`'s `seqrun` version redacted (its
/// `file_hash` is redacted by the run itself), without the last newline.
fn redact(jsonl: &str) -> String {
    let version = format!("\"seqrun\":\"{}\"", env!("CARGO_PKG_VERSION"));
    let redacted = format!("\"seqrun\":\"{REDACTED}\"");
    let text = jsonl.trim_end_matches('\n');
    match text.split_once('\n') {
        Some((first, rest)) => format!("{}\n{rest}", first.replacen(&version, &redacted, 1)),
        None => text.replacen(&version, &redacted, 1),
    }
}

/// Reads a scenario file, checks it and the task it names, and compiles the task.
pub fn load(path: &Path) -> Result<Scenario, ScenarioError> {
    let shown = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| ScenarioError::Io {
        path: shown.clone(),
        source,
    })?;
    let invalid = |text: Arc<str>, diagnostics| {
        ScenarioError::Invalid(Box::new(TaskFileErrors {
            path: shown.clone(),
            text,
            diagnostics,
        }))
    };
    let text: Arc<str> = match std::str::from_utf8(&bytes) {
        Ok(t) => t.into(),
        Err(e) => {
            let at = e.valid_up_to();
            let d = Diagnostic::new(
                "not-utf8",
                "the scenario file is not valid UTF-8".into(),
                Span::new(at, at + 1),
                "invalid byte here",
            );
            return Err(invalid(String::from_utf8_lossy(&bytes).into(), vec![d]));
        }
    };
    let (file, refs) = match convert(&text) {
        Ok(x) => x,
        Err(diags) => return Err(invalid(text, diags)),
    };
    let dir = path.parent().unwrap_or_else(|| Path::new(""));
    let task_file = dir.join(&file.task);
    let task = match crate::spec::load_path(&task_file) {
        Ok(t) => t,
        Err(crate::spec::LoadError::Invalid(errs)) => return Err(ScenarioError::Invalid(errs)),
        Err(crate::spec::LoadError::Io { source, .. }) => {
            let d = Diagnostic::new(
                "task-unreadable",
                format!(
                    "cannot read the task file {}: {source}",
                    task_file.display()
                ),
                refs.task,
                "this task file",
            )
            .with_help("`task:` is the task file's path, relative to the scenario file");
            return Err(invalid(text, vec![d]));
        }
    };
    let graph = crate::compile::compile(&task.task).map_err(|e| ScenarioError::Compile {
        path: task.path.clone(),
        message: e.to_string(),
    })?;
    let heads = crate::signal::by_stage(&task, &graph).map_err(ScenarioError::Invalid)?;
    let diags = refs.check(&graph);
    if !diags.is_empty() {
        return Err(invalid(text, diags));
    }
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy())
        .map(|n| n.strip_suffix(SUFFIX).unwrap_or(&n).to_owned())
        .unwrap_or_default();
    Ok(Scenario {
        path: path.to_path_buf(),
        name,
        task_path: file.task.clone(),
        file,
        task,
        graph,
        heads,
    })
}

/// Where a scenario names stages: checked against the compiled task once it is loaded.
#[derive(Default)]
struct Refs {
    task: Span,
    stages: Vec<(String, Span, &'static str)>,
    /// `fail_on` names subtask or group ids, not stage paths.
    items: Vec<(String, Span)>,
}

impl Refs {
    fn check(&self, graph: &TaskGraph) -> Vec<Diagnostic> {
        let ids: Vec<&str> = graph.stage_list().map(|s| s.id.as_str()).collect();
        let mut out = Vec::new();
        for (id, span, field) in &self.stages {
            if id == "end" && *field == "transitions" || ids.contains(&id.as_str()) {
                continue;
            }
            let mut d = Diagnostic::new(
                "unknown-stage",
                format!("`{field}` names `{id}`, which is not a stage of the task"),
                *span,
                "no such stage",
            );
            let repeats: Vec<&str> = ids
                .iter()
                .copied()
                .filter(|s| {
                    s.strip_prefix(id.as_str())
                        .is_some_and(|r| r.starts_with('#'))
                })
                .collect();
            d = if !repeats.is_empty() {
                d.with_help(format!(
                    "`{id}` is repeated: name one of its stages, {}",
                    repeats.join(", ")
                ))
            } else {
                match did_you_mean(id, &ids) {
                    Some(s) => d.with_help(format!("did you mean `{s}`?")),
                    None => d.with_help(format!("the task's stages are: {}", ids.join(", "))),
                }
            };
            out.push(d);
        }
        for (id, span) in &self.items {
            // The simulator's own matching, so that an id accepted here is one that slips.
            if !ids.iter().any(|s| crate::sim::item_names(s).contains(id)) {
                out.push(
                    Diagnostic::new(
                        "unknown-item",
                        format!("`fail_on` names `{id}`, which is no subtask or group of the task"),
                        *span,
                        "no such subtask or group",
                    )
                    .with_help("name a subtask's `id` or a group's `group`"),
                );
            }
        }
        out
    }
}

const TOP: &[&str] = &["task", "description", "seeds", "sim", "expect"];
const SIM: &[&str] = &[
    "noise",
    "dip_rate",
    "fault_rate",
    "stalls",
    "fail_rate",
    "fail_on",
    "block_rate",
    "block_s",
    "output_noise",
    "preset",
    "image",
    "features",
];
const EXPECT: &[&str] = &[
    "outcome",
    "stages",
    "no_sequence_error",
    "truly_done",
    "visits",
    "never_visits",
    "transitions",
    "max_inferences",
];

/// The field names of each part of a scenario file, for the test that serde and this reader
/// agree.
pub fn fields() -> [(&'static str, &'static [&'static str]); 3] {
    [("scenario", TOP), ("sim", SIM), ("expect", EXPECT)]
}

/// From text to a checked scenario file, with every error found in one pass.
fn convert(text: &str) -> Result<(ScenarioFile, Refs), Vec<Diagnostic>> {
    let root = match yaml::parse(text) {
        Err(d) => return Err(vec![d]),
        Ok(None) => {
            return Err(vec![
                Diagnostic::new(
                    "empty-file",
                    "the scenario file is empty".into(),
                    Span::new(0, 0),
                    "nothing here",
                )
                .with_help("a scenario needs at least `task: TASK.yaml`"),
            ]);
        }
        Ok(Some(root)) => root,
    };
    let mut cx = Cx::new(text);
    let mut refs = Refs::default();
    let file = read_file(&mut cx, &root, &mut refs);
    let mut diags = std::mem::take(&mut cx.diags);
    diags.sort_by_key(|d| d.span.start);
    match file {
        Some(f) if diags.is_empty() => Ok((f, refs)),
        _ => Err(diags),
    }
}

fn read_file(cx: &mut Cx<'_>, root: &Node, refs: &mut Refs) -> Option<ScenarioFile> {
    let f = cx.fields(root, "the scenario", TOP)?;
    let task = f.require(cx, "task").and_then(|n| {
        refs.task = n.span;
        cx.string(n, "task")
    });
    let description = f
        .get("description")
        .and_then(|n| cx.string(n, "description"));
    let seeds = match f.get("seeds") {
        None => Some(default_seeds()),
        Some(n) => read_seeds(cx, n),
    };
    let sim = match f.get("sim") {
        None => Some(SimSettings::default()),
        Some(n) => read_sim(cx, n, refs),
    };
    let expect = match f.get("expect") {
        None => Some(Expect::default()),
        Some(n) => read_expect(cx, n, refs),
    };
    Some(ScenarioFile {
        task: task?,
        description,
        seeds: seeds?,
        sim: sim?,
        expect: expect?,
    })
}

fn read_seeds(cx: &mut Cx<'_>, node: &Node) -> Option<Vec<u32>> {
    let items = cx.seq(node, "seeds")?;
    if items.is_empty() {
        cx.err(
            "empty-list",
            "`seeds` must name at least one seed".into(),
            node,
            "no seeds",
        );
        return None;
    }
    let mut seeds = Vec::new();
    let mut ok = true;
    for n in items {
        match cx.integer_in(n, "seeds", 0, i64::from(u32::MAX)) {
            Some(s) if seeds.contains(&s) => {
                cx.err(
                    "duplicate-seed",
                    format!("seed {s} is listed twice"),
                    n,
                    "second time",
                );
                ok = false;
            }
            Some(s) => seeds.push(s),
            None => ok = false,
        }
    }
    ok.then_some(seeds)
}

fn strings(cx: &mut Cx<'_>, node: &Node, field: &str) -> Option<Vec<(String, Span)>> {
    let items = cx.seq(node, field)?;
    let mut out = Vec::new();
    let mut ok = true;
    for n in items {
        match cx.string(n, field) {
            Some(s) => out.push((s, n.span)),
            None => ok = false,
        }
    }
    ok.then_some(out)
}

fn read_sim(cx: &mut Cx<'_>, node: &Node, refs: &mut Refs) -> Option<SimSettings> {
    let f = cx.fields(node, "`sim`", SIM)?;
    let mut ok = true;
    let mut num = |cx: &mut Cx<'_>, name: &str, max: Option<f64>| match f.get(name) {
        None => None,
        Some(n) => {
            let v = cx.number_in(n, name, 0.0, max);
            ok &= v.is_some();
            v
        }
    };
    let noise = num(cx, "noise", None);
    let dip_rate = num(cx, "dip_rate", Some(1.0));
    let fault_rate = num(cx, "fault_rate", Some(1.0));
    let fail_rate = num(cx, "fail_rate", Some(1.0));
    let block_rate = num(cx, "block_rate", Some(1.0));
    let block_s = num(cx, "block_s", None);
    let output_noise = num(cx, "output_noise", None);
    let mut stalls = Vec::new();
    if let Some(n) = f.get("stalls") {
        match strings(cx, n, "stalls") {
            Some(list) => {
                for (s, span) in list {
                    match s.parse::<Stall>() {
                        Ok(st) => {
                            refs.stages.push((st.stage.clone(), span, "stalls"));
                            stalls.push(s);
                        }
                        Err(e) => {
                            cx.diags.push(Diagnostic::new(
                                "bad-stall",
                                e,
                                span,
                                "expected STAGE or STAGE:N",
                            ));
                            ok = false;
                        }
                    }
                }
            }
            None => ok = false,
        }
    }
    let mut fail_on = Vec::new();
    if let Some(n) = f.get("fail_on") {
        match strings(cx, n, "fail_on") {
            Some(list) => {
                for (s, span) in list {
                    refs.items.push((s.clone(), span));
                    fail_on.push(s);
                }
            }
            None => ok = false,
        }
    }
    let preset = match f.get("preset") {
        None => None,
        Some(n) => {
            let p = cx.keyword(n, "preset", &[("seqvla-j", "seqvla-j")]);
            ok &= p.is_some();
            p.map(str::to_owned)
        }
    };
    let image = match f.get("image") {
        None => None,
        Some(n) => {
            let s = cx.string(n, "image");
            match s.as_deref().map(crate::sim::parse_image_size) {
                Some(Ok((h, w))) if h > 0 && w > 0 => s,
                Some(_) => {
                    cx.err_help(
                        "bad-image-size",
                        "`image` must be HEIGHTxWIDTH, both at least 1".into(),
                        n,
                        "expected HEIGHTxWIDTH",
                        "such as 224x224, or 8x8 for fast runs".into(),
                    );
                    ok = false;
                    None
                }
                None => {
                    ok = false;
                    None
                }
            }
        }
    };
    let features = flag(cx, f.get("features"), "features", &mut ok);
    ok.then_some(SimSettings {
        noise,
        dip_rate,
        fault_rate,
        stalls,
        fail_rate,
        fail_on,
        block_rate,
        block_s,
        output_noise,
        preset,
        image,
        features,
    })
}

fn flag(cx: &mut Cx<'_>, node: Option<&Node>, field: &str, ok: &mut bool) -> bool {
    let Some(n) = node else { return false };
    match cx.keyword(n, field, &[("true", true), ("false", false)]) {
        Some(b) => b,
        None => {
            *ok = false;
            false
        }
    }
}

fn read_expect(cx: &mut Cx<'_>, node: &Node, refs: &mut Refs) -> Option<Expect> {
    let f = cx.fields(node, "`expect`", EXPECT)?;
    let mut ok = true;
    let outcome = match f.get("outcome") {
        None => None,
        Some(n) => {
            let o = cx.keyword(
                n,
                "outcome",
                &[
                    ("success", OutcomeWord::Success),
                    ("aborted", OutcomeWord::Aborted),
                    ("failed", OutcomeWord::Failed),
                    ("interrupted", OutcomeWord::Interrupted),
                ],
            );
            ok &= o.is_some();
            o
        }
    };
    let mut stage_list = |cx: &mut Cx<'_>, field: &'static str, refs: &mut Refs| {
        let n = f.get(field)?;
        let list = strings(cx, n, field);
        ok &= list.is_some();
        let list = list?;
        for (s, span) in &list {
            refs.stages.push((s.clone(), *span, field));
        }
        Some(list.into_iter().map(|(s, _)| s).collect::<Vec<_>>())
    };
    let stages = stage_list(cx, "stages", refs);
    let visits = stage_list(cx, "visits", refs).unwrap_or_default();
    let never_visits = stage_list(cx, "never_visits", refs).unwrap_or_default();
    let mut transitions = Vec::new();
    if let Some(n) = f.get("transitions") {
        match strings(cx, n, "transitions") {
            Some(list) => {
                for (s, span) in list {
                    match s.split_once("->") {
                        Some((from, to)) if !from.trim().is_empty() && !to.trim().is_empty() => {
                            refs.stages
                                .push((from.trim().to_owned(), span, "transitions"));
                            refs.stages
                                .push((to.trim().to_owned(), span, "transitions"));
                            transitions.push(format!("{} -> {}", from.trim(), to.trim()));
                        }
                        _ => {
                            cx.diags.push(
                                Diagnostic::new(
                                    "bad-transition",
                                    format!("`{s}` is not a transition"),
                                    span,
                                    "expected FROM -> TO",
                                )
                                .with_help(
                                    "such as `check -> right_items/meatball`, or `lollipop -> end`",
                                ),
                            );
                            ok = false;
                        }
                    }
                }
            }
            None => ok = false,
        }
    }
    let mut max_inferences = BTreeMap::new();
    if let Some(n) = f.get("max_inferences") {
        match &n.kind {
            yaml::NodeKind::Map(entries) => {
                for (k, v) in entries {
                    let key = cx.string(k, "max_inferences");
                    let value = cx.integer_in(v, "max_inferences", 1, i64::from(u32::MAX));
                    match (key, value) {
                        (Some(k_), Some(v)) => {
                            if k_ != "*" {
                                refs.stages.push((k_.clone(), k.span, "max_inferences"));
                            }
                            max_inferences.insert(k_, v);
                        }
                        _ => ok = false,
                    }
                }
            }
            _ => {
                cx.wrong_type(n, "max_inferences", "a mapping of stage ids to numbers");
                ok = false;
            }
        }
    }
    let no_sequence_error = flag(cx, f.get("no_sequence_error"), "no_sequence_error", &mut ok);
    let truly_done = flag(cx, f.get("truly_done"), "truly_done", &mut ok);
    ok.then_some(Expect {
        outcome,
        stages,
        no_sequence_error,
        truly_done,
        visits,
        never_visits,
        transitions,
        max_inferences,
    })
}

/// The scenario files under `path`: the file itself, or every `*.scenario.yaml` below a
/// directory (hidden directories and `target/` skipped), sorted.
pub fn discover(path: &Path) -> std::io::Result<Vec<PathBuf>> {
    if !path.is_dir() {
        // A missing file is the caller's error to report, with its name.
        std::fs::metadata(path)?;
        return Ok(vec![path.to_path_buf()]);
    }
    let mut out = Vec::new();
    let mut dirs = vec![path.to_path_buf()];
    while let Some(dir) = dirs.pop() {
        for entry in std::fs::read_dir(&dir)? {
            let entry = entry?;
            let p = entry.path();
            let name = entry.file_name().to_string_lossy().into_owned();
            if entry.file_type()?.is_dir() {
                if !name.starts_with('.') && name != "target" && name != "node_modules" {
                    dirs.push(p);
                }
            } else if name.ends_with(SUFFIX) {
                // `seqrun test` in the scenario's folder names it `x.scenario.yaml`, not `./x...`.
                out.push(p.strip_prefix(".").map_or(p.clone(), Path::to_path_buf));
            }
        }
    }
    out.sort();
    Ok(out)
}
