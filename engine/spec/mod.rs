//! Task files: their types, their JSON Schema and their located diagnostics.
//!
//! Layout: [`yaml`] turns text into a spanned tree, [`convert`] turns the tree into a
//! [`TaskFile`] while collecting every error it can find, [`diag`] holds the diagnostics.
//!
//! Invariants: [`load_path`] and [`load_bytes`] never panic and never hang on any input; a
//! `TaskFile` they return has passed every check (ranges, references, arm geometry), so the
//! compiler only has to check the graph. The types here derive `JsonSchema` and `Deserialize`
//! so that the schema in `schema/` describes exactly these types; a test checks that serde and
//! the converter agree.

pub mod convert;
pub mod diag;
pub mod flow;
mod rules;
mod settings;
pub mod yaml;

use std::collections::BTreeMap;
use std::sync::Arc;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

pub use diag::{At, Diagnostic, Span, TaskFileErrors};
pub use rules::*;
pub use settings::*;

/// The task-file format this build reads.
pub const FORMAT_VERSION: u32 = 1;

/// A long-horizon manipulation task: an ordered list of subtasks run by a VLA.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
#[schemars(title = "seqrun task file")]
pub struct TaskFile {
    /// Task-file format version; 1 is the only one so far.
    #[serde(default = "default_version")]
    #[schemars(range(min = 1, max = 1))]
    pub version: u32,
    /// Name of the task, used in traces and run file names.
    #[schemars(length(min = 1))]
    pub task: String,
    /// Free text for people reading the file.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
    /// Settings every subtask inherits unless it overrides them.
    #[serde(default)]
    pub defaults: Defaults,
    /// The robot: which action dimensions each arm owns, joint limits, home pose.
    pub robot: RobotSpec,
    /// The subtasks and groups, in execution order.
    #[schemars(length(min = 1))]
    pub subtasks: Vec<Item>,
    /// What the robot does after the task's last stage, so that finishing does not undo the
    /// work: `home` (it goes home, as after every stage), `stay` (it stops where the last
    /// stage left it), or `{pose: [...]}` (it goes to a last pose of its own) [default: `home`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub end: Option<End>,
}

/// What the robot does after the task's last stage (`end:`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(untagged)]
pub enum End {
    Motion(EndMotion),
    Pose(EndPose),
}

/// `end: home` or `end: stay`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum EndMotion {
    /// The robot goes home after the last stage, as after every stage.
    Home,
    /// The robot stops where the last stage left it (holding an assembly together, say).
    Stay,
}

/// `end: {pose: [...]}`: a last pose of the task's own.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct EndPose {
    /// One value per dimension, within the arms' limits, reached as a home pose is.
    pub pose: Vec<f64>,
}

/// An entry of a `subtasks` list: a subtask, or a group of them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(untagged)]
pub enum Item {
    Parallel(Parallel),
    Group(Group),
    Subtask(Subtask),
}

impl Item {
    /// The id (`id` of a subtask, `group` of a group).
    pub fn id(&self) -> &str {
        match self {
            Item::Parallel(p) => &p.parallel.id,
            Item::Group(g) => &g.group,
            Item::Subtask(s) => &s.id,
        }
    }

    pub fn repeat(&self) -> u32 {
        match self {
            Item::Parallel(_) => 1,
            Item::Group(g) => g.repeat,
            Item::Subtask(s) => s.repeat,
        }
    }

    pub fn next(&self) -> &[Rule] {
        match self {
            Item::Parallel(_) => &[],
            Item::Group(g) => &g.next,
            Item::Subtask(s) => &s.next,
        }
    }

    pub fn recover(&self) -> Option<&Recover> {
        match self {
            Item::Parallel(_) => None,
            Item::Group(g) => g.recover.as_ref(),
            Item::Subtask(s) => s.recover.as_ref(),
        }
    }

    /// Where the item is written (its id).
    pub fn at(&self) -> Span {
        match self {
            Item::Parallel(p) => p.at.0,
            Item::Group(g) => g.at.0,
            Item::Subtask(s) => s.at.0,
        }
    }

    /// Every subtask inside, depth first, recoveries included.
    pub fn for_each_subtask_mut(&mut self, f: &mut dyn FnMut(&mut Subtask)) {
        match self {
            Item::Subtask(s) => {
                if let Some(r) = &mut s.recover {
                    r.with.iter_mut().for_each(|i| i.for_each_subtask_mut(f));
                }
                f(s);
            }
            Item::Group(g) => {
                if let Some(r) = &mut g.recover {
                    r.with.iter_mut().for_each(|i| i.for_each_subtask_mut(f));
                }
                g.subtasks
                    .iter_mut()
                    .for_each(|i| i.for_each_subtask_mut(f));
            }
            Item::Parallel(p) => p
                .parallel
                .branches
                .iter_mut()
                .flatten()
                .for_each(|i| i.for_each_subtask_mut(f)),
        }
    }

    /// The items directly inside: a group's, or every branch's in order.
    pub fn children(&self) -> Vec<&Item> {
        match self {
            Item::Subtask(_) => Vec::new(),
            Item::Group(g) => g.subtasks.iter().collect(),
            Item::Parallel(p) => p.parallel.branches.iter().flatten().collect(),
        }
    }
}

impl TaskFile {
    /// Every subtask of the task, depth first, recoveries included.
    pub fn for_each_subtask_mut(&mut self, mut f: impl FnMut(&mut Subtask)) {
        for i in &mut self.subtasks {
            i.for_each_subtask_mut(&mut f);
        }
    }

    /// Every place stage settings are written but the task's `defaults`: each subtask's own,
    /// and each group's `defaults` (where it has them), recoveries included.
    pub fn for_each_settings_mut(&mut self, mut f: impl FnMut(&mut Settings)) {
        self.for_each_subtask_mut(|s| f(&mut s.settings));
        self.for_each_group_defaults_mut(f);
    }

    /// Every group's `defaults` (where it has them), recoveries included.
    pub fn for_each_group_defaults_mut(&mut self, mut f: impl FnMut(&mut Settings)) {
        fn walk(items: &mut [Item], f: &mut dyn FnMut(&mut Settings)) {
            for i in items {
                match i {
                    Item::Group(g) => {
                        if let Some(d) = &mut g.defaults {
                            f(d);
                        }
                        walk(&mut g.subtasks, f);
                        if let Some(r) = &mut g.recover {
                            walk(&mut r.with, f);
                        }
                    }
                    Item::Subtask(s) => {
                        if let Some(r) = &mut s.recover {
                            walk(&mut r.with, f);
                        }
                    }
                    Item::Parallel(p) => {
                        for b in &mut p.parallel.branches {
                            walk(b, f);
                        }
                    }
                }
            }
        }
        walk(&mut self.subtasks, &mut f);
    }
}

/// A group of items: a naming scope (stage ids become paths such as `dish#2/spinach`), a
/// defaults scope, and a unit that can be repeated, branched to and recovered.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Group {
    /// Group id: letters, digits, `_` and `-`, starting with a letter.
    #[schemars(regex(pattern = r"^[A-Za-z][A-Za-z0-9_-]*$"))]
    pub group: String,
    /// Stage settings the items inside inherit (over the task's `defaults`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub defaults: Option<Box<Settings>>,
    /// How many times the whole group is done in a row: `dish#1`, `dish#2`, ...
    #[serde(default = "one")]
    #[schemars(range(min = 1, max = 1000))]
    pub repeat: u32,
    /// `listed` runs the items in the order written; `any` runs each exactly once, in an order
    /// chosen at run time by `select`.
    #[serde(default)]
    pub order: Order,
    /// With `order: any`: `listed` takes the first member not yet done; `state` the member with
    /// the highest score in the last reply's `outputs` under the member's id.
    #[serde(default)]
    pub select: Select,
    /// Rules tried in order when the group ends; the first whose `when` holds is taken.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub next: Vec<Rule>,
    /// What runs when an item inside ends with one of `on` and nothing inside handles it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recover: Option<Recover>,
    /// The group's items.
    #[schemars(length(min = 1))]
    pub subtasks: Vec<Item>,
    #[serde(skip)]
    pub at: At,
}

/// Branches that run at the same time, one per set of arms: `{parallel: {branches: [[...],
/// [...]], join: all}}`. Each branch is a sequence of items; the branches own disjoint arms.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Parallel {
    pub parallel: Region,
    #[serde(skip)]
    pub at: At,
}

/// The body of a `parallel` item.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Region {
    /// The region's id, for `goto` and drawing; the stages inside keep their own ids (they
    /// are not prefixed with it). Default `parallel`.
    #[serde(default = "parallel_id")]
    #[schemars(regex(pattern = r"^[A-Za-z][A-Za-z0-9_-]*$"))]
    pub id: String,
    /// Two or more branches, each a list of items; a branch is named after the arms it uses
    /// (`left`, `right`, `left+right`).
    #[schemars(length(min = 2, max = 16))]
    pub branches: Vec<Vec<Item>>,
    /// When the region is done: every branch completed (`all`), the first one (`any`: the
    /// others are halted), or `{at_least: N}` of them (then the rest are halted).
    #[serde(default)]
    pub join: Join,
    /// When a branch fails: `halt` the others at once (the region fails), or let them
    /// `continue` (the region succeeds if `join` is still met).
    #[serde(default)]
    pub on_failure: BranchFailure,
}

fn parallel_id() -> String {
    "parallel".into()
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(untagged)]
pub enum Join {
    Word(JoinWord),
    AtLeast {
        #[schemars(range(min = 1))]
        at_least: u32,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum JoinWord {
    All,
    Any,
}

impl Default for Join {
    fn default() -> Self {
        Join::Word(JoinWord::All)
    }
}

impl Join {
    /// Branches that must complete, of `n`.
    pub fn needed(self, n: usize) -> usize {
        match self {
            Join::Word(JoinWord::All) => n,
            Join::Word(JoinWord::Any) => 1,
            Join::AtLeast { at_least } => (at_least as usize).min(n),
        }
    }

    pub fn describe(self) -> String {
        match self {
            Join::Word(JoinWord::All) => "all".into(),
            Join::Word(JoinWord::Any) => "any".into(),
            Join::AtLeast { at_least } => format!("at_least {at_least}"),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum BranchFailure {
    #[default]
    Halt,
    Continue,
}

fn default_version() -> u32 {
    FORMAT_VERSION
}

/// The robot the task runs on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RobotSpec {
    /// Name of the embodiment, for people and traces (such as `aloha`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// Number of action (and state) dimensions; 14 for bimanual ALOHA.
    #[schemars(range(min = 1, max = 1024))]
    pub dof: u32,
    /// Arms by name, each owning some of the action dimensions. `both` is built in: all arms.
    pub arms: BTreeMap<String, ArmSpec>,
    /// Home pose, one value per dimension; the robot returns here between stages.
    pub home: Vec<f64>,
    /// Largest change of any joint from one control step to the next (robot units, such as
    /// radians); larger steps are clamped. Arms may set their own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(range(min = 0.000001))]
    pub max_step: Option<f64>,
    /// The cameras the robot sends (`cam_high`, `cam_left_wrist`, ...): when given, `check`
    /// says at its line that a detector reads a camera the robot does not have.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub cameras: Vec<String>,
    /// Values of the state the robot reports, where it sends more than its `dof` positions:
    /// the positions first (the safety rules measure from them), then what it measures besides
    /// (a gripper's actual opening, forces), which a detector may read. At least `dof`;
    /// `check` says at its line that a detector reads more state values than this [default:
    /// `dof`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(range(min = 1, max = 4096))]
    pub state_dim: Option<u32>,
    /// The names of the state values the robot reports, in order (`left_x`, ...,
    /// `left_gripper`): as many as `state_dim` says, at least `dof`. A detector that reads state
    /// values by name finds them here, and `check` says at its line that a detector reads a
    /// value the robot does not report. A recording names `observation.state`'s values so.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub state: Vec<String>,
    /// Where the safety rules measure the first step of a chunk and a held arm's position
    /// from: `state`, the observation's first `dof` values; or `command`, the last row seqrun
    /// sent (the home pose after a homing), for a robot whose state is measured and lags its
    /// commands (a gripper closed on a part stops short of closed), falling back to the state
    /// where seqrun does not know what the robot last did [default: `state`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub step_from: Option<StepFrom>,
}

/// Where the safety rules measure from (`robot.step_from`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum StepFrom {
    /// The observation's first `dof` state values.
    #[default]
    State,
    /// The last row seqrun commanded, or the home pose it sent.
    Command,
}

/// One arm: the action dimensions it owns and their limits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ArmSpec {
    /// Action dimensions (0-based) this arm owns, gripper included.
    #[schemars(length(min = 1))]
    pub joints: Vec<u32>,
    /// The dimension among `joints` that drives the gripper.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gripper: Option<u32>,
    /// `[lower, upper]` per entry of `joints`, in the robot's units (radians; gripper normalised).
    pub limits: Vec<[f64; 2]>,
    /// This arm's step limit, overriding the robot's `max_step`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(range(min = 0.000001))]
    pub max_step: Option<f64>,
}

/// One subtask. With `repeat: N` it becomes N stages `id#1` … `id#N`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Subtask {
    /// Stage id: letters, digits, `_` and `-`, starting with a letter.
    #[schemars(regex(pattern = r"^[A-Za-z][A-Za-z0-9_-]*$"))]
    pub id: String,
    /// Language prompt sent to the VLA, such as "Pick up the kinder".
    #[schemars(length(min = 1))]
    pub prompt: String,
    /// Arm that performs it: `left`, `right`, `both`, or any arm the file defines.
    pub arm: String,
    /// How many times the subtask is done in a row.
    #[serde(default = "one")]
    #[schemars(range(min = 1, max = 1000))]
    pub repeat: u32,
    /// The stage's own settings, over its groups' `defaults` and the task's.
    #[serde(flatten)]
    pub settings: OwnSettings,
    /// Named outputs the stage's replies carry and its rules read (`outputs: [bowl_full]`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub outputs: Vec<String>,
    /// Rules tried in order when the stage ends; the first whose `when` holds is taken.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub next: Vec<Rule>,
    /// What runs when the stage ends with one of `on`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recover: Option<Recover>,
    #[serde(skip)]
    pub at: At,
    /// Where its `arm` is written.
    #[serde(skip)]
    pub arm_at: At,
}

/// Field names the converter accepts, per object; a test checks them against the schema.
pub mod fields {
    pub const TASK: &[&str] = &[
        "version",
        "task",
        "description",
        "defaults",
        "robot",
        "subtasks",
        "end",
    ];
    /// `parts`, one after the other (a const: the lists below are read where the converter
    /// checks a mapping's fields).
    const fn concat<const N: usize>(parts: &[&[&'static str]]) -> [&'static str; N] {
        let mut out = [""; N];
        let (mut k, mut p) = (0, 0);
        while p < parts.len() {
            let mut i = 0;
            while i < parts[p].len() {
                out[k] = parts[p][i];
                k += 1;
                i += 1;
            }
            p += 1;
        }
        assert!(k == N, "the parts fill the list");
        out
    }
    pub const DEFAULTS: &[&str] = SETTINGS;
    pub const ROBOT: &[&str] = &[
        "name",
        "dof",
        "arms",
        "home",
        "max_step",
        "cameras",
        "state_dim",
        "state",
        "step_from",
    ];
    pub const END_POSE: &[&str] = &["pose"];
    pub const ARM: &[&str] = &["joints", "gripper", "limits", "max_step"];
    const SUBTASK_OWN: [&[&str]; 2] = [
        &["id", "prompt", "arm", "repeat"],
        &["outputs", "next", "recover"],
    ];
    /// A subtask's own fields around the stage settings.
    pub const SUBTASK: &[&str] =
        &concat::<{ 7 + SETTINGS.len() }>(&[SUBTASK_OWN[0], SETTINGS, SUBTASK_OWN[1]]);
    pub const PARALLEL: &[&str] = &["parallel"];
    pub const REGION: &[&str] = &["id", "branches", "join", "on_failure"];
    pub const JOIN: &[&str] = &["at_least"];
    pub const GROUP: &[&str] = &[
        "group", "defaults", "repeat", "order", "select", "next", "recover", "subtasks",
    ];
    pub const SETTINGS: &[&str] = super::Settings::NAMES;
    pub const COMPLETION: &[&str] = &["budget_s"];
    pub const GATE: &[&str] = &[
        "kind", "early", "horizon", "progress", "done", "onset", "parts",
    ];
    pub const RULE: &[&str] = &[
        "when",
        "goto",
        "max",
        "confirm",
        "confirm_timeout_s",
        "if_no_operator",
    ];
    pub const RECOVER: &[&str] = &["on", "retries", "with"];
    pub const CONDITION: &[&str] = &[
        "outcome", "attempt", "output", "above", "below", "all", "any", "not",
    ];
    pub const COMPARE: &[&str] = &["at_least", "at_most", "equals"];
    pub const RETRY: &[&str] = &["retry", "then"];
    pub const FAULTS: &[&str] = &[
        "reply_timeout_s",
        "max_consecutive",
        "backoff_s",
        "backoff_max_s",
        "on_limit",
    ];
}

/// The name of the built-in arm that means "all arms".
pub const BOTH: &str = "both";

/// A task file that has been read and checked.
#[derive(Debug, Clone)]
pub struct LoadedTask {
    pub path: String,
    pub text: Arc<str>,
    /// SHA-256 of the file's bytes, hex; recorded in traces.
    pub hash: String,
    pub task: TaskFile,
    /// The files the task names (`head:`, `detector:`), where it names them.
    pub files: Vec<FileRef>,
}

/// A file named in a task file, relative to the task file's directory.
#[derive(Debug, Clone, PartialEq)]
pub struct FileRef {
    /// The field that names it, such as `head`.
    pub field: &'static str,
    /// The path as written.
    pub value: String,
    /// Where it is written.
    pub span: Span,
}

impl LoadedTask {
    /// Where a file the task names lives: relative paths are relative to the task file.
    pub fn resolve(&self, value: &str) -> std::path::PathBuf {
        let dir = std::path::Path::new(&self.path)
            .parent()
            .unwrap_or(std::path::Path::new("."));
        dir.join(value)
    }

    /// Diagnostics found after loading (such as a named file that cannot be read), located in
    /// this task file.
    pub fn errors(&self, diagnostics: Vec<Diagnostic>) -> TaskFileErrors {
        TaskFileErrors {
            path: self.path.clone(),
            text: self.text.clone(),
            diagnostics,
        }
    }
}

/// Why a task file could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    #[error("cannot read task file {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Invalid(#[from] Box<TaskFileErrors>),
}

/// Reads and checks a task file.
pub fn load_path(path: &std::path::Path) -> Result<LoadedTask, LoadError> {
    let bytes = std::fs::read(path).map_err(|source| LoadError::Io {
        path: path.display().to_string(),
        source,
    })?;
    load_bytes(&path.display().to_string(), &bytes).map_err(LoadError::Invalid)
}

/// Checks a task file's bytes; `path` is only used in diagnostics.
pub fn load_bytes(path: &str, bytes: &[u8]) -> Result<LoadedTask, Box<TaskFileErrors>> {
    let hash = sha256_hex(bytes);
    let (text, diagnostics, task, files) = match std::str::from_utf8(bytes) {
        Ok(text) => {
            let (task, diags, files) = convert::convert(text);
            release_freed(text.len());
            (Arc::<str>::from(text), diags, task, files)
        }
        Err(e) => {
            let at = e.valid_up_to();
            let text: Arc<str> = String::from_utf8_lossy(bytes).into();
            let d = Diagnostic::new(
                "not-utf8",
                "the task file is not valid UTF-8".into(),
                Span::new(at, at + 1),
                "invalid byte here",
            )
            .with_help("task files are UTF-8 text; was a binary file passed by mistake?");
            (text, vec![d], None, Vec::new())
        }
    };
    match task {
        Some(task) if diagnostics.is_empty() => Ok(LoadedTask {
            path: path.to_owned(),
            text,
            hash,
            task,
            files,
        }),
        _ => Err(Box::new(TaskFileErrors {
            path: path.to_owned(),
            // Snippets of a binary file must not send its control bytes to the terminal.
            text: diag::printable(&text).into(),
            diagnostics,
        })),
    }
}

/// Hands the memory of a large file's YAML tree, just dropped, back to the system, so that
/// what is built next (the graph) does not stack on top of it: glibc keeps the freed small
/// blocks of the tree otherwise (a 100,000-stage file's check then holds about 25 MB more).
fn release_freed(text_len: usize) {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    if text_len > 1 << 20 {
        // SAFETY: malloc_trim only gives free memory back; no live allocation is touched.
        unsafe {
            libc::malloc_trim(0);
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    let _ = text_len;
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    let digest = sha2::Sha256::digest(bytes);
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

/// The JSON Schema of task files (draft 2020-12), as checked in under `schema/`.
pub fn json_schema() -> serde_json::Value {
    let schema = schemars::generate::SchemaSettings::draft2020_12()
        .for_deserialize()
        .into_generator()
        .into_root_schema_for::<TaskFile>();
    serde_json::to_value(schema).expect("a schema is JSON")
}

/// The schema as the checked-in file holds it: pretty JSON with a final newline.
pub fn json_schema_text() -> String {
    let mut s = serde_json::to_string_pretty(&json_schema()).expect("a schema is JSON");
    s.push('\n');
    s
}
