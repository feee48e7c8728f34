//! Where a stage's `p` comes from besides the VLA's reply: the completion head over the reply's
//! `features` ([`crate::signal::head`]), or the completion [`detector`] over the observation the
//! engine sent the VLA. [`fit`] fits detectors from LeRobot datasets.
//!
//! The executor asks "which signal gates this stage" once, when the stage starts ([`Signals`],
//! by stage id), and hands the detector the observation it already sends the VLA; the reply
//! check then takes `p` from the signal and keeps the reply's own as `p_reply`.
//!
//! Invariants: every file a task names is loaded once; a file that is missing or malformed, a
//! detector that does not know a stage's prompt, reads a camera the robot does not list or
//! more state than the robot has, is a diagnostic at the `head:` or `detector:` that names it,
//! every one reported at once. Where a stage inherits both a head and a detector, the detector
//! gates (it needs nothing from the VLA).

pub mod detector;
pub mod fit;
pub mod head;

use std::collections::HashMap;
use std::sync::Arc;

use crate::compile::TaskGraph;
use crate::signal::head::{Head, HeadError};
use crate::spec::{Diagnostic, FileRef, LoadedTask, TaskFileErrors};
pub use detector::{Detector, DetectorError, Scored};

/// What gates a stage, when not the reply's `p`.
#[derive(Debug, Clone)]
pub enum Signal {
    /// `p` (and named outputs) from the reply's `features`.
    Head(Arc<Head>),
    /// `p` (and named outputs) from the observation the VLA was asked with.
    Detector(Arc<Detector>),
}

impl Signal {
    pub fn detector(&self) -> Option<&Detector> {
        match self {
            Signal::Detector(d) => Some(d),
            Signal::Head(_) => None,
        }
    }

    pub fn head(&self) -> Option<&Head> {
        match self {
            Signal::Head(h) => Some(h),
            Signal::Detector(_) => None,
        }
    }
}

/// The signal of each stage that has one, by stage id.
pub type Signals = HashMap<String, Signal>;

/// The heads and detectors a task's stages name, by stage id, each file loaded once and
/// checked against the stages that use it (see the module's invariants).
pub fn by_stage(loaded: &LoadedTask, graph: &TaskGraph) -> Result<Signals, Box<TaskFileErrors>> {
    let mut diagnostics = Vec::new();
    let mut heads: HashMap<&str, Arc<Head>> = HashMap::new();
    let mut detectors: HashMap<&str, Arc<Detector>> = HashMap::new();
    // The state values a detector reads by name that the task's robot does not report.
    let mut unbound: HashMap<&str, Vec<String>> = HashMap::new();
    for r in &loaded.files {
        let path = loaded.resolve(&r.value);
        let seen = match r.field {
            "head" => heads.contains_key(r.value.as_str()),
            _ => detectors.contains_key(r.value.as_str()),
        };
        if seen
            || diagnostics
                .iter()
                .any(|d: &(String, Diagnostic)| d.0 == r.value)
        {
            continue;
        }
        let loaded_file = match r.field {
            "head" => Head::load(&path)
                .map(|h| {
                    heads.insert(&r.value, Arc::new(h));
                })
                .map_err(|e| match e {
                    HeadError::Load { message, .. } => message,
                    other => other.to_string(),
                }),
            _ => Detector::load(&path)
                .map(|mut d| {
                    if let Err(missing) = d.bind_state(&loaded.task.robot.state) {
                        unbound.insert(&r.value, missing);
                    }
                    detectors.insert(&r.value, Arc::new(d));
                })
                .map_err(|e| match e {
                    DetectorError::Load { message, .. } => message,
                    other => other.to_string(),
                }),
        };
        if let Err(why) = loaded_file {
            diagnostics.push((r.value.clone(), unreadable(r, &path, &why)));
        }
    }
    let mut diagnostics: Vec<Diagnostic> = diagnostics.into_iter().map(|(_, d)| d).collect();
    let mut signals = Signals::new();
    let mut said: Vec<(String, String)> = Vec::new();
    for s in graph.stage_list() {
        if let Some(name) = &s.detector {
            let Some(d) = detectors.get(name.as_str()) else {
                continue;
            };
            let at = named_at(loaded, "detector", name);
            let mut say = |key: String, diag: Diagnostic| {
                if !said.iter().any(|k| k.0 == *name && k.1 == key) {
                    said.push((name.clone(), key));
                    diagnostics.push(diag);
                }
            };
            let cfg = d.config();
            if !d.knows_prompt(&s.prompt) {
                say(
                    format!("prompt {}", s.prompt),
                    Diagnostic::new(
                        "detector-prompt",
                        format!(
                            "the detector `{name}` does not know the prompt of stage `{}`: `{}`",
                            s.id, s.prompt
                        ),
                        at.span,
                        "fitted on other prompts",
                    )
                    .with_help(format!(
                        "it knows {}; fit it on recordings of this prompt (`seqrun head fit DATASET --detector`)",
                        quoted(&cfg.prompts)
                    )),
                );
            }
            let cameras = &loaded.task.robot.cameras;
            if !cameras.is_empty() {
                for cam in cfg.cameras.iter().filter(|c| !cameras.contains(c)) {
                    say(
                        format!("camera {cam}"),
                        Diagnostic::new(
                            "detector-camera",
                            format!(
                                "the detector `{name}` reads camera `{cam}`, which `robot.cameras` does not list"
                            ),
                            at.span,
                            "reads another camera",
                        )
                        .with_help(format!(
                            "the robot sends {}; the detector reads {}",
                            quoted(cameras),
                            quoted(&cfg.cameras)
                        )),
                    );
                }
            }
            let robot = &loaded.task.robot;
            let values = robot
                .state_dim
                .map_or(graph.robot.dof.max(robot.state.len()), |v| v as usize);
            if let Some(missing) = unbound.get(name.as_str()) {
                let (label, help) = if robot.state.is_empty() {
                    (
                        "reads state values by name",
                        "list the names of what the robot reports in `robot.state`".to_owned(),
                    )
                } else {
                    (
                        "reads values the robot does not report",
                        format!("the robot reports {}", quoted(&robot.state)),
                    )
                };
                say(
                    "state names".into(),
                    Diagnostic::new(
                        "detector-state",
                        format!(
                            "the detector `{name}` reads state values {}, which the task's robot does not report",
                            quoted(missing)
                        ),
                        at.span,
                        label,
                    )
                    .with_help(help),
                );
            } else if cfg.state_values() > values {
                say(
                    "state".into(),
                    Diagnostic::new(
                        "detector-state",
                        format!(
                            "the detector `{name}` reads {} state values, but the robot reports {values}",
                            cfg.state_values()
                        ),
                        at.span,
                        "fitted on another robot",
                    )
                    .with_help(format!(
                        "a robot that reports more than its {} positions says how many values in `robot.state_dim`",
                        graph.robot.dof
                    )),
                );
            }
            signals.insert(s.id.clone(), Signal::Detector(d.clone()));
        } else if let Some(h) = s.head.as_ref().and_then(|n| heads.get(n.as_str())) {
            signals.insert(s.id.clone(), Signal::Head(h.clone()));
        }
    }
    if diagnostics.is_empty() {
        Ok(signals)
    } else {
        Err(Box::new(loaded.errors(diagnostics)))
    }
}

/// The first place the task names this file in this field.
fn named_at<'a>(loaded: &'a LoadedTask, field: &str, value: &str) -> &'a FileRef {
    loaded
        .files
        .iter()
        .find(|r| r.field == field && r.value == value)
        .expect("a stage's file is one the task names")
}

fn unreadable(r: &FileRef, path: &std::path::Path, why: &str) -> Diagnostic {
    let (what, help) = match r.field {
        "head" => (
            "completion head",
            "`head:` is a safetensors file with `weight` and `bias`, relative to the task file; \
             `seqrun head fit` writes one",
        ),
        _ => (
            "completion detector",
            "`detector:` is a safetensors file with the detector's weights and its configuration \
             in the metadata, relative to the task file; `seqrun head fit DATASET --detector` \
             writes one",
        ),
    };
    let (message, label) = if path.exists() {
        (
            format!("cannot load the {what} `{}`: {why}", path.display()),
            if r.field == "head" {
                "not a completion head"
            } else {
                "not a completion detector"
            },
        )
    } else {
        (
            format!("the {what} `{}` does not exist", path.display()),
            "no such file",
        )
    };
    let code = if r.field == "head" {
        "head-unreadable"
    } else {
        "detector-unreadable"
    };
    Diagnostic::new(code, message, r.span, label).with_help(help)
}

fn quoted(names: &[String]) -> String {
    names
        .iter()
        .map(|n| format!("`{n}`"))
        .collect::<Vec<_>>()
        .join(", ")
}
