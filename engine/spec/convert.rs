//! From the spanned YAML tree to a checked [`TaskFile`], collecting every error on the way.
//!
//! Each reader returns `None` after recording a diagnostic, and the caller carries on with the
//! next field, so one pass reports all problems of a file. Checks that span several fields
//! (arm geometry, home pose against limits, duplicate ids, unknown arms) run once the fields
//! they need were read without error, so a typo is not reported twice.

use std::collections::{BTreeMap, HashMap};

use super::diag::{At, Diagnostic, did_you_mean, line_col};
use super::yaml::{self, Node, NodeKind, Value};
use super::{
    AllCond, AnyCond, ArmSpec, AttemptCond, BOTH, BranchFailure, Compare, Completion, Cond,
    ConfirmBy, Defaults, EvidenceGate, FORMAT_VERSION, Faults, FileRef, FinalPolicy, GateSpec,
    Group, IfNoOperator, Inference, Item, Join, JoinWord, NotCond, OnLimit, Order, OutcomeCond,
    OutcomeName, OutputCond, Parallel, Policy, Recover, Region, RetryPolicy, RobotSpec, Rule,
    Select, Settings, Subtask, TaskFile, fields,
};

/// Converts task-file text. Returns the task only when there is no diagnostic, and the files
/// the task names (checked later by whoever knows where the task file lives).
pub fn convert(text: &str) -> (Option<TaskFile>, Vec<Diagnostic>, Vec<FileRef>) {
    let root = match yaml::parse(text) {
        Err(d) => return (None, vec![d], Vec::new()),
        Ok(None) => {
            let d = Diagnostic::new(
                "empty-file",
                "the task file is empty".into(),
                super::Span::new(0, 0),
                "nothing here",
            )
            .with_help("a task file needs at least `task`, `robot` and `subtasks`");
            return (None, vec![d], Vec::new());
        }
        Ok(Some(root)) => root,
    };
    let mut cx = Cx {
        text,
        diags: Vec::new(),
        files: Vec::new(),
    };
    let task = cx.task(&root);
    cx.diags.sort_by_key(|d| d.span.start);
    if cx.diags.is_empty() {
        (task, cx.diags, cx.files)
    } else {
        (None, cx.diags, cx.files)
    }
}

pub(crate) struct Cx<'t> {
    text: &'t str,
    pub(crate) diags: Vec<Diagnostic>,
    files: Vec<FileRef>,
}

impl<'t> Cx<'t> {
    /// A reader of another file kind built on the same spanned tree (scenarios).
    pub(crate) fn new(text: &'t str) -> Self {
        Cx {
            text,
            diags: Vec::new(),
            files: Vec::new(),
        }
    }
}

/// The entries of a mapping whose keys were checked against the allowed field names.
pub(crate) struct Fields<'a> {
    node: &'a Node,
    what: &'static str,
    entries: Vec<(&'a str, &'a Node)>,
    /// Field names suggested for misspelt keys: not reported again as missing.
    suggested: Vec<&'static str>,
}

impl<'a> Fields<'a> {
    pub(crate) fn get(&self, name: &str) -> Option<&'a Node> {
        self.entries
            .iter()
            .find(|(k, _)| *k == name)
            .map(|(_, v)| *v)
    }

    pub(crate) fn require(&self, cx: &mut Cx<'_>, name: &str) -> Option<&'a Node> {
        let found = self.get(name);
        if found.is_none() && !self.suggested.contains(&name) {
            cx.diags.push(
                Diagnostic::new(
                    "missing-field",
                    format!("{} is missing the required field `{name}`", self.what),
                    self.node.head_span(),
                    &format!("this {} has no `{name}`", short_what(self.what)),
                )
                .with_help(format!("add `{name}: ...` to it")),
            );
        }
        found
    }
}

fn short_what(what: &str) -> &str {
    what.rsplit(' ').next().unwrap_or(what)
}

impl Cx<'_> {
    pub(crate) fn err(&mut self, code: &'static str, message: String, node: &Node, label: &str) {
        self.diags
            .push(Diagnostic::new(code, message, node.span, label));
    }

    pub(crate) fn err_help(
        &mut self,
        code: &'static str,
        message: String,
        node: &Node,
        label: &str,
        help: String,
    ) {
        self.diags
            .push(Diagnostic::new(code, message, node.span, label).with_help(help));
    }

    pub(crate) fn wrong_type(&mut self, node: &Node, field: &str, expected: &str) {
        self.err(
            "wrong-type",
            format!("`{field}` must be {expected}, found {}", node.type_name()),
            node,
            &format!("expected {expected}"),
        );
    }

    pub(crate) fn fields<'a>(
        &mut self,
        node: &'a Node,
        what: &'static str,
        allowed: &[&'static str],
    ) -> Option<Fields<'a>> {
        let NodeKind::Map(entries) = &node.kind else {
            self.err(
                "wrong-type",
                format!("{what} must be a mapping, found {}", node.type_name()),
                node,
                "expected a mapping of fields",
            );
            return None;
        };
        let mut out = Fields {
            node,
            what,
            entries: Vec::new(),
            suggested: Vec::new(),
        };
        let mut seen: HashMap<&str, &Node> = HashMap::new();
        for (k, v) in entries {
            let NodeKind::Scalar(s) = &k.kind else {
                self.err(
                    "wrong-type",
                    format!("keys of {what} must be field names"),
                    k,
                    "not a field name",
                );
                continue;
            };
            let name = s.text.as_str();
            if !allowed.contains(&name) {
                let mut d = Diagnostic::new(
                    "unknown-field",
                    format!("unknown field `{name}` in {what}"),
                    k.span,
                    "unknown field",
                );
                d = match did_you_mean(name, allowed) {
                    Some(s) => {
                        out.suggested.push(s);
                        d.with_help(format!("did you mean `{s}`?"))
                    }
                    None => {
                        d.with_help(format!("the fields of {what} are: {}", allowed.join(", ")))
                    }
                };
                self.diags.push(d);
                continue;
            }
            if seen.contains_key(name) {
                self.err(
                    "duplicate-field",
                    format!("field `{name}` appears twice in {what}"),
                    k,
                    "second occurrence",
                );
                continue;
            }
            seen.insert(name, k);
            out.entries.push((name, v));
        }
        Some(out)
    }

    pub(crate) fn string(&mut self, node: &Node, field: &str) -> Option<String> {
        match &node.kind {
            NodeKind::Scalar(s) => match s.resolve() {
                Value::Str(t) if t.trim().is_empty() => {
                    self.err(
                        "empty-string",
                        format!("`{field}` must not be empty"),
                        node,
                        "empty",
                    );
                    None
                }
                Value::Str(t) => Some(t.to_owned()),
                _ => {
                    self.err_help(
                        "wrong-type",
                        format!("`{field}` must be a string, found {}", node.type_name()),
                        node,
                        "expected a string",
                        "put it in quotes to make it a string".into(),
                    );
                    None
                }
            },
            _ => {
                self.wrong_type(node, field, "a string");
                None
            }
        }
    }

    pub(crate) fn number(&mut self, node: &Node, field: &str) -> Option<f64> {
        if let NodeKind::Scalar(s) = &node.kind {
            match s.resolve() {
                Value::Int(i) => return Some(i as f64),
                Value::Float(f) if f.is_finite() => return Some(f),
                Value::Float(_) => {
                    self.err(
                        "out-of-range",
                        format!("`{field}` must be a finite number"),
                        node,
                        "not finite",
                    );
                    return None;
                }
                _ => {}
            }
        }
        self.wrong_type(node, field, "a number");
        None
    }

    pub(crate) fn number_in(
        &mut self,
        node: &Node,
        field: &str,
        min: f64,
        max: Option<f64>,
    ) -> Option<f64> {
        let v = self.number(node, field)?;
        let ok = v >= min && max.is_none_or(|m| v <= m);
        if !ok {
            let range = match max {
                Some(m) => format!("between {min} and {m}"),
                None => format!("at least {min}"),
            };
            self.err(
                "out-of-range",
                format!("`{field}` must be {range}, found {v}"),
                node,
                &format!("must be {range}"),
            );
            return None;
        }
        Some(v)
    }

    pub(crate) fn integer_in(
        &mut self,
        node: &Node,
        field: &str,
        min: i64,
        max: i64,
    ) -> Option<u32> {
        let i = match &node.kind {
            NodeKind::Scalar(s) => match s.resolve() {
                Value::Int(i) => Some(i),
                _ => None,
            },
            _ => None,
        };
        let Some(i) = i else {
            self.wrong_type(node, field, "a whole number");
            return None;
        };
        if i < min || i > max {
            self.err(
                "out-of-range",
                format!("`{field}` must be between {min} and {max}, found {i}"),
                node,
                &format!("must be between {min} and {max}"),
            );
            return None;
        }
        u32::try_from(i).ok()
    }

    pub(crate) fn seq<'a>(&mut self, node: &'a Node, field: &str) -> Option<&'a [Node]> {
        match &node.kind {
            NodeKind::Seq(items) => Some(items),
            _ => {
                self.wrong_type(node, field, "a list");
                None
            }
        }
    }

    fn stage_id(&mut self, node: &Node, field: &str) -> Option<String> {
        let id = self.string(node, field)?;
        let mut chars = id.chars();
        let valid = chars.next().is_some_and(|c| c.is_ascii_alphabetic())
            && chars.all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
        if !valid {
            self.err_help(
                "invalid-id",
                format!("`{id}` is not a valid {field}"),
                node,
                "invalid id",
                "ids start with a letter and hold only letters, digits, `_` and `-` \
                 (`#` is reserved for repeats: `kinder` with `repeat: 2` becomes `kinder#1`, `kinder#2`)"
                    .into(),
            );
            return None;
        }
        Some(id)
    }

    fn policy(&mut self, node: &Node, field: &str) -> Option<Policy> {
        if let NodeKind::Scalar(s) = &node.kind {
            return match s.resolve() {
                Value::Str("abort") => Some(Policy::Final(FinalPolicy::Abort)),
                Value::Str("skip") => Some(Policy::Final(FinalPolicy::Skip)),
                Value::Str("retry") => {
                    self.err_help(
                        "wrong-type",
                        format!("`{field}: retry` needs a count"),
                        node,
                        "how many retries?",
                        format!(
                            "write `{field}: {{retry: 2}}` or `{field}: {{retry: 2, then: skip}}`"
                        ),
                    );
                    None
                }
                _ => {
                    let found = s.text.as_str();
                    let mut d = Diagnostic::new(
                        "unknown-policy",
                        format!(
                            "`{field}` must be `abort`, `skip` or `{{retry: N}}`, found `{found}`"
                        ),
                        node.span,
                        "unknown policy",
                    );
                    if let Some(s) = did_you_mean(found, &["abort", "skip"]) {
                        d = d.with_help(format!("did you mean `{s}`?"));
                    }
                    self.diags.push(d);
                    None
                }
            };
        }
        let f = self.fields(node, "a retry policy", fields::RETRY)?;
        let retry = f
            .require(self, "retry")
            .and_then(|n| self.integer_in(n, "retry", 1, 100));
        let then = match f.get("then") {
            None => Some(FinalPolicy::Abort),
            Some(n) => self.final_policy(n),
        };
        Some(Policy::Retry(RetryPolicy {
            retry: retry?,
            then: then?,
        }))
    }

    fn faults(&mut self, node: &Node) -> Option<Faults> {
        let f = self.fields(node, "`faults`", fields::FAULTS)?;
        let num = |cx: &mut Self, name: &str, min: f64| match f.get(name) {
            None => Some(None),
            Some(n) => cx.number_in(n, name, min, None).map(Some),
        };
        let reply_timeout_s = num(self, "reply_timeout_s", 0.001);
        let backoff_s = num(self, "backoff_s", 0.0);
        let backoff_max_s = num(self, "backoff_max_s", 0.0);
        let max_consecutive = match f.get("max_consecutive") {
            None => Some(None),
            Some(n) => self.integer_in(n, "max_consecutive", 1, 1000).map(Some),
        };
        let on_limit = match f.get("on_limit") {
            None => Some(None),
            Some(n) => match &n.kind {
                NodeKind::Scalar(s) if s.text == "abort" => Some(Some(OnLimit::Abort)),
                NodeKind::Scalar(s) if s.text == "hold" => Some(Some(OnLimit::Hold)),
                _ => {
                    self.err_help(
                        "unknown-policy",
                        format!("`on_limit` must be `abort` or `hold`, found {}", n.type_name()),
                        n,
                        "expected abort or hold",
                        "`abort` fails the stage; `hold` keeps the robot still and waits for the VLA".into(),
                    );
                    None
                }
            },
        };
        Some(Faults {
            reply_timeout_s: reply_timeout_s?,
            max_consecutive: max_consecutive?,
            backoff_s: backoff_s?,
            backoff_max_s: backoff_max_s?,
            on_limit: on_limit?,
        })
    }

    /// `confirm: operator`, `confirm_timeout_s`, `if_no_operator`.
    fn confirmation(&mut self, f: &Fields<'_>) -> Confirmation {
        let confirm = match f.get("confirm") {
            None => Some(None),
            Some(n) => match &n.kind {
                NodeKind::Scalar(s) if s.text == "operator" => Some(Some(ConfirmBy::Operator)),
                _ => {
                    let found = n.type_name();
                    self.err_help(
                        "unknown-confirm",
                        format!("`confirm` must be `operator`, found {found}"),
                        n,
                        "expected operator",
                        "`confirm: operator` waits at the stage's completion for the operator's \
                         `confirm` or `reject`"
                            .into(),
                    );
                    None
                }
            },
        };
        let timeout = match f.get("confirm_timeout_s") {
            None => Some(None),
            Some(n) => self.number_in(n, "confirm_timeout_s", 0.0, None).map(Some),
        };
        let if_no_operator = match f.get("if_no_operator") {
            None => Some(None),
            Some(n) => {
                let words = ["proceed", "hold", "abort"];
                let text = match &n.kind {
                    NodeKind::Scalar(s) => Some(s.text.as_str()),
                    _ => None,
                };
                match text {
                    Some("proceed") => Some(Some(IfNoOperator::Proceed)),
                    Some("hold") => Some(Some(IfNoOperator::Hold)),
                    Some("abort") => Some(Some(IfNoOperator::Abort)),
                    _ => {
                        let found = n.type_name();
                        let mut d = Diagnostic::new(
                            "unknown-if-no-operator",
                            format!(
                                "`if_no_operator` must be {}, found {found}",
                                or_list(&words)
                            ),
                            n.span,
                            "unknown choice",
                        );
                        if let Some(s) = text.and_then(|t| did_you_mean(t, &words)) {
                            d = d.with_help(format!("did you mean `{s}`?"));
                        }
                        self.diags.push(d);
                        None
                    }
                }
            }
        };
        Confirmation {
            confirm,
            timeout,
            if_no_operator,
        }
    }

    fn inference(&mut self, n: &Node) -> Option<Inference> {
        match &n.kind {
            NodeKind::Scalar(s) if s.text == "synchronous" => Some(Inference::Synchronous),
            NodeKind::Scalar(s) if s.text == "pipelined" => Some(Inference::Pipelined),
            _ => {
                let found = n.type_name();
                self.err_help(
                    "unknown-inference",
                    format!("`inference` must be `synchronous` or `pipelined`, found {found}"),
                    n,
                    "expected synchronous or pipelined",
                    "`pipelined` asks the next inference while a chunk executes".into(),
                );
                None
            }
        }
    }

    fn final_policy(&mut self, node: &Node) -> Option<FinalPolicy> {
        let text = match &node.kind {
            NodeKind::Scalar(s) => Some(s.text.as_str()),
            _ => None,
        };
        match text {
            Some("abort") => Some(FinalPolicy::Abort),
            Some("skip") => Some(FinalPolicy::Skip),
            _ => {
                self.err_help(
                    "unknown-policy",
                    format!(
                        "`then` must be `abort` or `skip`, found {}",
                        node.type_name()
                    ),
                    node,
                    "expected abort or skip",
                    "`then` says what happens once the retries are used up".into(),
                );
                None
            }
        }
    }

    fn task(&mut self, root: &Node) -> Option<TaskFile> {
        let f = self.fields(root, "the task file", fields::TASK)?;
        let version = match f.get("version") {
            None => Some(FORMAT_VERSION),
            Some(n) => {
                let v = self.integer_in(n, "version", 0, i64::from(u32::MAX));
                match v {
                    Some(v) if v != FORMAT_VERSION => {
                        self.err_help(
                            "unsupported-version",
                            format!("task-file version {v} is not supported"),
                            n,
                            "unsupported version",
                            format!("this seqrun reads version {FORMAT_VERSION}"),
                        );
                        None
                    }
                    v => v,
                }
            }
        };
        let name = f.require(self, "task").and_then(|n| self.string(n, "task"));
        let description = f.get("description").map(|n| self.string(n, "description"));
        let defaults = match f.get("defaults") {
            None => Some(Defaults::default()),
            Some(n) => self.defaults(n),
        };
        let robot_node = f.require(self, "robot");
        let robot = robot_node.and_then(|n| self.robot(n));
        // Subtasks are checked against the arm names even when the robot has other errors.
        let arms = robot_node.and_then(arm_names);
        let subtasks = f
            .require(self, "subtasks")
            .and_then(|n| self.subtasks(n, arms.as_deref()));
        Some(TaskFile {
            version: version?,
            task: name?,
            description: match description {
                None => None,
                Some(d) => Some(d?),
            },
            defaults: defaults?,
            robot: robot?,
            subtasks: subtasks?,
        })
    }

    fn defaults(&mut self, node: &Node) -> Option<Defaults> {
        let f = self.fields(node, "`defaults`", fields::DEFAULTS)?;
        let d = Defaults::default();
        let o = self.overrides(&f);
        Some(Defaults {
            threshold: o.threshold?.unwrap_or(d.threshold),
            debounce: o.debounce?.unwrap_or(d.debounce),
            min_stage_time_s: o.min_stage_time_s?.unwrap_or(d.min_stage_time_s),
            timeout_s: o.timeout_s?.unwrap_or(d.timeout_s),
            actions_per_chunk: o.actions_per_chunk?.unwrap_or(d.actions_per_chunk),
            inference: o.inference?.unwrap_or(d.inference),
            on_timeout: o.on_timeout?.unwrap_or(d.on_timeout),
            on_failure: o.on_failure?.unwrap_or(d.on_failure),
            faults: o.faults?.unwrap_or_default(),
            head: o.head?,
            detector: o.detector?,
            completion: o.completion?,
            gate: o.gate?,
            confirm: o.confirm.confirm?,
            confirm_timeout_s: o.confirm.timeout?,
            if_no_operator: o.confirm.if_no_operator?,
        })
    }

    /// The stage settings shared by `defaults` and subtasks. Outer `None`: invalid.
    fn overrides(&mut self, f: &Fields<'_>) -> Overrides {
        fn opt<T>(v: Option<&Node>, read: impl FnOnce(&Node) -> Option<T>) -> Option<Option<T>> {
            match v {
                None => Some(None),
                Some(n) => read(n).map(Some),
            }
        }
        Overrides {
            threshold: opt(f.get("threshold"), |n| {
                self.number_in(n, "threshold", 0.0, Some(1.0))
            }),
            debounce: opt(f.get("debounce"), |n| {
                self.integer_in(n, "debounce", 1, 100)
            }),
            min_stage_time_s: opt(f.get("min_stage_time_s"), |n| {
                self.number_in(n, "min_stage_time_s", 0.0, None)
            }),
            timeout_s: opt(f.get("timeout_s"), |n| {
                self.number_in(n, "timeout_s", 0.001, None)
            }),
            actions_per_chunk: opt(f.get("actions_per_chunk"), |n| {
                self.integer_in(n, "actions_per_chunk", 1, 10_000)
            }),
            inference: opt(f.get("inference"), |n| self.inference(n)),
            on_timeout: opt(f.get("on_timeout"), |n| self.policy(n, "on_timeout")),
            on_failure: opt(f.get("on_failure"), |n| self.policy(n, "on_failure")),
            faults: opt(f.get("faults"), |n| self.faults(n)),
            completion: opt(f.get("completion"), |n| self.completion(n)),
            gate: opt(f.get("gate"), |n| self.gate(n)),
            confirm: self.confirmation(f),
            head: opt(f.get("head"), |n| self.file(n, "head")),
            detector: opt(f.get("detector"), |n| self.file(n, "detector")),
        }
    }

    /// A file the task names (`head:`, `detector:`): recorded with where it is written, so
    /// that a file that cannot be used is reported there.
    fn file(&mut self, n: &Node, field: &'static str) -> Option<String> {
        let name = self.string(n, field)?;
        self.files.push(FileRef {
            field,
            value: name.clone(),
            span: n.span,
        });
        Some(name)
    }

    fn robot(&mut self, node: &Node) -> Option<RobotSpec> {
        let f = self.fields(node, "`robot`", fields::ROBOT)?;
        let name = match f.get("name") {
            None => Some(None),
            Some(n) => self.string(n, "name").map(Some),
        };
        let dof = f
            .require(self, "dof")
            .and_then(|n| self.integer_in(n, "dof", 1, 1024));
        let arms_node = f.require(self, "arms");
        let arms = arms_node.and_then(|n| self.arms(n, dof));
        let home_node = f.require(self, "home");
        let home = home_node.and_then(|n| self.home(n, dof, arms.as_ref()));
        let max_step = self.max_step(&f);
        let cameras = self.cameras(f.get("cameras"));
        Some(RobotSpec {
            name: name?,
            dof: dof?,
            arms: arms?,
            home: home?,
            max_step: max_step?,
            cameras: cameras?,
        })
    }

    fn arms(&mut self, node: &Node, dof: Option<u32>) -> Option<BTreeMap<String, ArmSpec>> {
        let NodeKind::Map(entries) = &node.kind else {
            self.wrong_type(node, "arms", "a mapping from arm names to arms");
            return None;
        };
        if entries.is_empty() {
            self.err(
                "empty-list",
                "`arms` must define at least one arm".into(),
                node,
                "no arms",
            );
            return None;
        }
        let mut arms = BTreeMap::new();
        let mut owner: HashMap<u32, String> = HashMap::new();
        let mut ok = true;
        for (k, v) in entries {
            let Some(name) = self.stage_id(k, "arm name") else {
                ok = false;
                continue;
            };
            if name == BOTH {
                self.err_help(
                    "reserved-name",
                    "`both` is built in and cannot be defined".into(),
                    k,
                    "reserved",
                    "`arm: both` already means every arm the file defines".into(),
                );
                ok = false;
                continue;
            }
            if arms.contains_key(&name) {
                self.err(
                    "duplicate-id",
                    format!("arm `{name}` is defined twice"),
                    k,
                    "second definition",
                );
                ok = false;
                continue;
            }
            let Some(arm) = self.arm(v, &name, dof) else {
                ok = false;
                continue;
            };
            for j in &arm.joints {
                if let Some(other) = owner.insert(*j, name.clone()) {
                    self.err(
                        "overlapping-arms",
                        format!("dimension {j} is owned by both `{other}` and `{name}`"),
                        v,
                        "overlaps another arm",
                    );
                    ok = false;
                }
            }
            arms.insert(name, arm);
        }
        ok.then_some(arms)
    }

    fn arm(&mut self, node: &Node, name: &str, dof: Option<u32>) -> Option<ArmSpec> {
        let f = self.fields(node, "an arm", fields::ARM)?;
        let joints_node = f.require(self, "joints");
        let joints = joints_node.and_then(|n| {
            let items = self.seq(n, "joints")?;
            if items.is_empty() {
                self.err(
                    "empty-list",
                    format!("arm `{name}` owns no joints"),
                    n,
                    "empty",
                );
                return None;
            }
            let max = dof.map_or(1023, |d| i64::from(d) - 1);
            let mut out = Vec::new();
            let mut ok = true;
            for item in items {
                match self.integer_in(item, "joint index", 0, max) {
                    Some(j) if out.contains(&j) => {
                        self.err(
                            "duplicate-id",
                            format!("joint {j} is listed twice"),
                            item,
                            "duplicate",
                        );
                        ok = false;
                    }
                    Some(j) => out.push(j),
                    None => ok = false,
                }
            }
            ok.then_some(out)
        });
        let gripper = match f.get("gripper") {
            None => Some(None),
            Some(n) => {
                let g = self.integer_in(n, "gripper", 0, 1023);
                match (g, &joints) {
                    (Some(g), Some(j)) if !j.contains(&g) => {
                        self.err(
                            "bad-reference",
                            format!("gripper {g} is not one of the joints of arm `{name}`"),
                            n,
                            "not among `joints`",
                        );
                        None
                    }
                    (g, _) => g.map(Some),
                }
            }
        };
        let limits_node = f.require(self, "limits");
        let limits = limits_node.and_then(|n| {
            let items = self.seq(n, "limits")?;
            let mut out = Vec::new();
            let mut ok = true;
            for item in items {
                match self.limit(item) {
                    Some(l) => out.push(l),
                    None => ok = false,
                }
            }
            if let (true, Some(j)) = (ok, &joints) {
                if out.len() != j.len() {
                    self.err(
                        "length-mismatch",
                        format!(
                            "arm `{name}` has {} joints but {} limits",
                            j.len(),
                            out.len()
                        ),
                        n,
                        "one `[lower, upper]` per joint",
                    );
                    ok = false;
                }
            }
            ok.then_some(out)
        });
        let max_step = self.max_step(&f);
        Some(ArmSpec {
            joints: joints?,
            gripper: gripper?,
            limits: limits?,
            max_step: max_step?,
        })
    }

    /// An optional `max_step`; outer `None`: invalid.
    fn max_step(&mut self, f: &Fields<'_>) -> Option<Option<f64>> {
        match f.get("max_step") {
            None => Some(None),
            Some(n) => {
                let v = self.number(n, "max_step")?;
                if v <= 0.0 {
                    self.err(
                        "out-of-range",
                        format!("`max_step` must be greater than 0, found {v}"),
                        n,
                        "must be > 0",
                    );
                    return None;
                }
                Some(Some(v))
            }
        }
    }

    fn limit(&mut self, node: &Node) -> Option<[f64; 2]> {
        let items = self.seq(node, "limits entry")?;
        if items.len() != 2 {
            self.wrong_type(node, "limits entry", "a pair `[lower, upper]`");
            return None;
        }
        let lo = self.number(&items[0], "lower limit");
        let hi = self.number(&items[1], "upper limit");
        let (lo, hi) = (lo?, hi?);
        if lo >= hi {
            self.err(
                "out-of-range",
                format!("lower limit {lo} is not below upper limit {hi}"),
                node,
                "empty range",
            );
            return None;
        }
        Some([lo, hi])
    }

    fn home(
        &mut self,
        node: &Node,
        dof: Option<u32>,
        arms: Option<&BTreeMap<String, ArmSpec>>,
    ) -> Option<Vec<f64>> {
        let items = self.seq(node, "home")?;
        let mut values = Vec::with_capacity(items.len());
        let mut ok = true;
        for item in items {
            match self.number(item, "home") {
                Some(v) => values.push(v),
                None => ok = false,
            }
        }
        if let Some(d) = dof {
            if items.len() != d as usize {
                self.err(
                    "length-mismatch",
                    format!(
                        "`home` has {} values but the robot has {d} dimensions",
                        items.len()
                    ),
                    node,
                    &format!("expected {d} values"),
                );
                return None;
            }
        }
        if !ok {
            return None;
        }
        if let Some(arms) = arms {
            for (name, arm) in arms {
                for (j, [lo, hi]) in arm.joints.iter().zip(&arm.limits) {
                    let v = values[*j as usize];
                    if v < *lo || v > *hi {
                        self.err(
                            "out-of-range",
                            format!(
                                "home value {v} of dimension {j} is outside arm `{name}`'s limits [{lo}, {hi}]"
                            ),
                            &items[*j as usize],
                            "outside the joint limits",
                        );
                        ok = false;
                    }
                }
            }
        }
        ok.then_some(values)
    }

    /// The `subtasks` of the task: its items, then the checks across them (stage count,
    /// references between items: [`super::flow`]).
    fn subtasks(&mut self, node: &Node, arms: Option<&[String]>) -> Option<Vec<Item>> {
        let items = self.items(node, arms, "subtasks", "a task")?;
        let stages: u64 = items.iter().map(stage_count).fold(0, u64::saturating_add);
        if stages > MAX_STAGES {
            self.err(
                "too-large",
                format!("the task expands to {stages} stages, more than {MAX_STAGES}"),
                node,
                "too many stages",
            );
            return None;
        }
        let flow = super::flow::check(self.text, &items);
        if !flow.is_empty() {
            self.diags.extend(flow);
            return None;
        }
        Some(items)
    }

    /// A list of items (subtasks and groups); ids are unique within one list.
    fn items(
        &mut self,
        node: &Node,
        arms: Option<&[String]>,
        field: &str,
        whose: &str,
    ) -> Option<Vec<Item>> {
        let items = self.seq(node, field)?;
        if items.is_empty() {
            self.err_help(
                "empty-list",
                format!("`{field}` is empty: {whose} needs at least one subtask"),
                node,
                "no subtasks",
                "add `- {id: ..., prompt: ..., arm: ...}` entries".into(),
            );
            return None;
        }
        let mut out = Vec::new();
        let mut ok = true;
        let mut ids: HashMap<String, usize> = HashMap::new();
        for item in items {
            // Duplicate ids are checked on the id alone, so they are found even when the rest
            // of the subtask has errors of its own.
            if let Some(id) = id_text(item) {
                if let Some(&first) = ids.get(&id) {
                    // Only located when reported: locating every id would be quadratic.
                    let (line, col) = line_col(self.text, first);
                    self.err_help(
                        "duplicate-id",
                        format!("subtask id `{id}` is used twice"),
                        id_node(item),
                        "second use",
                        format!(
                            "the first is at line {line}, column {col}; to do a subtask several times in a row use `repeat: N`"
                        ),
                    );
                    ok = false;
                } else {
                    ids.insert(id, id_node(item).span.start);
                }
            }
            let read = if has_key(item, "parallel") {
                self.parallel(item, arms).map(Item::Parallel)
            } else if has_key(item, "group") {
                self.group(item, arms).map(Item::Group)
            } else {
                self.subtask(item, arms).map(Item::Subtask)
            };
            match read {
                Some(i) => out.push(i),
                None => ok = false,
            }
        }
        ok.then_some(out)
    }

    fn group(&mut self, node: &Node, arms: Option<&[String]>) -> Option<Group> {
        let f = self.fields(node, "a group", fields::GROUP)?;
        let id_at = f.get("group").map_or(node.span, |n| n.span);
        let id = f
            .require(self, "group")
            .and_then(|n| self.stage_id(n, "group id"));
        let defaults = match f.get("defaults") {
            None => Some(None),
            Some(n) => self.settings(n).map(Some),
        };
        let repeat = match f.get("repeat") {
            None => Some(1),
            Some(n) => self.integer_in(n, "repeat", 1, 1000),
        };
        let order = match f.get("order") {
            None => Some(Order::Listed),
            Some(n) => self.keyword(
                n,
                "order",
                &[("listed", Order::Listed), ("any", Order::Any)],
            ),
        };
        let select = match f.get("select") {
            None => Some(Select::Listed),
            Some(n) => self.keyword(
                n,
                "select",
                &[("listed", Select::Listed), ("state", Select::State)],
            ),
        };
        let next = self.rules(f.get("next"));
        let recover = self.recover(f.get("recover"), arms);
        let subtasks = f
            .require(self, "subtasks")
            .and_then(|n| self.items(n, arms, "subtasks", "a group"));
        Some(Group {
            group: id?,
            defaults: defaults?,
            repeat: repeat?,
            order: order?,
            select: select?,
            next: next?,
            recover: recover?,
            subtasks: subtasks?,
            at: At(id_at),
        })
    }

    /// `{parallel: {branches: [[...], [...]], join, on_failure, id}}`, with the checks that
    /// need the whole region: ids unique across branches, no region inside a branch, and arms
    /// owned by one branch only (checked before anything moves).
    fn parallel(&mut self, node: &Node, arms: Option<&[String]>) -> Option<Parallel> {
        let outer = self.fields(node, "a parallel item", fields::PARALLEL)?;
        let body = outer.require(self, "parallel")?;
        let f = self.fields(body, "`parallel`", fields::REGION)?;
        let id_at = f.get("id").map_or(node.span, |n| n.span);
        let id = match f.get("id") {
            None => Some("parallel".to_owned()),
            Some(n) => self.stage_id(n, "region id"),
        };
        let join = match f.get("join") {
            None => Some(Join::default()),
            Some(n) if matches!(n.kind, NodeKind::Map(_)) => {
                let j = self.fields(n, "`join`", fields::JOIN)?;
                j.require(self, "at_least")
                    .and_then(|k| self.integer_in(k, "at_least", 1, 16))
                    .map(|at_least| Join::AtLeast { at_least })
            }
            Some(n) => self
                .keyword(n, "join", &[("all", JoinWord::All), ("any", JoinWord::Any)])
                .map(Join::Word),
        };
        let on_failure = match f.get("on_failure") {
            None => Some(BranchFailure::Halt),
            Some(n) => self.keyword(
                n,
                "on_failure",
                &[
                    ("halt", BranchFailure::Halt),
                    ("continue", BranchFailure::Continue),
                ],
            ),
        };
        let list = f.require(self, "branches")?;
        let lists = self.seq(list, "branches")?;
        if lists.len() < 2 {
            self.err_help(
                "too-few-branches",
                format!(
                    "a parallel region needs at least two branches, found {}",
                    lists.len()
                ),
                list,
                "one branch",
                "a single branch is a plain sequence: write its items in place of the region"
                    .into(),
            );
            return None;
        }
        let mut branches = Vec::new();
        let mut ok = true;
        for b in lists {
            match self.items(b, arms, "branches", "a branch") {
                Some(items) => branches.push(items),
                None => ok = false,
            }
        }
        if let (Some(Join::AtLeast { at_least }), true) = (join, ok) {
            if at_least as usize > branches.len() {
                let n = f.get("join").unwrap_or(node);
                self.err(
                    "out-of-range",
                    format!(
                        "`at_least: {at_least}` but the region has {} branches",
                        branches.len()
                    ),
                    n,
                    "more than the branches",
                );
                ok = false;
            }
        }
        if ok {
            ok &= self.region_checks(&branches);
        }
        let (id, join, on_failure) = (id?, join?, on_failure?);
        ok.then_some(Parallel {
            parallel: Region {
                id,
                branches,
                join,
                on_failure,
            },
            at: At(id_at),
        })
    }

    /// Ids unique across the branches (their stages keep bare ids), no region nested in a
    /// branch, and each arm used by one branch only; `both` conflicts with every other arm.
    fn region_checks(&mut self, branches: &[Vec<Item>]) -> bool {
        fn walk<'i>(items: &'i [Item], out: &mut Vec<&'i Item>) {
            for i in items {
                out.push(i);
                if let Some(r) = i.recover() {
                    walk(&r.with, out);
                }
                if let Item::Group(g) = i {
                    walk(&g.subtasks, out);
                }
            }
        }
        let mut ok = true;
        let mut ids: HashMap<&str, (usize, usize)> = HashMap::new();
        // Arm → (branch, where it was first used there).
        let mut owner: Vec<(String, usize, usize)> = Vec::new();
        for (b, items) in branches.iter().enumerate() {
            // Only a branch's own top-level ids are paths of their own.
            for i in items {
                if let Some(&(first_b, first_at)) = ids.get(i.id()) {
                    if first_b != b {
                        let (line, col) = line_col(self.text, first_at);
                        self.diags.push(
                            Diagnostic::new(
                                "duplicate-id",
                                format!("`{}` is used in two branches", i.id()),
                                i.at(),
                                "second use",
                            )
                            .with_help(format!(
                                "the first is at line {line}, column {col}; stages of a parallel                                  region keep their own ids, so they must differ across branches"
                            )),
                        );
                        ok = false;
                    }
                } else {
                    ids.insert(i.id(), (b, i.at().start));
                }
            }
            let mut all = Vec::new();
            walk(items, &mut all);
            for i in all {
                match i {
                    Item::Parallel(p) => {
                        self.diags.push(
                            Diagnostic::new(
                                "nested-parallel",
                                "a parallel region inside a branch of another".into(),
                                p.at.0,
                                "nested region",
                            )
                            .with_help(
                                "a branch owns its arms alone; write the inner branches as                                  branches of the outer region",
                            ),
                        );
                        ok = false;
                    }
                    Item::Subtask(s) => {
                        let clash = owner.iter().find(|(arm, ob, _)| {
                            *ob != b && (*arm == s.arm || arm == BOTH || s.arm == BOTH)
                        });
                        if let Some((arm, _, first)) = clash {
                            let (line, col) = line_col(self.text, *first);
                            let what = if s.arm == *arm {
                                format!("arm `{arm}` is already used by another branch")
                            } else if s.arm == BOTH {
                                format!("`both` arms here, but another branch uses arm `{arm}`")
                            } else {
                                format!("arm `{}` here, but another branch uses `both`", s.arm)
                            };
                            self.diags.push(
                                Diagnostic::new("arm-conflict", what, s.arm_at.0, "second use")
                                    .with_help(format!(
                                        "the first use is at line {line}, column {col}; branches                                          of a parallel region run at the same time, so each arm                                          belongs to one branch"
                                    )),
                            );
                            ok = false;
                        } else if !owner.iter().any(|(arm, ob, _)| *ob == b && *arm == s.arm) {
                            owner.push((s.arm.clone(), b, s.arm_at.0.start));
                        }
                    }
                    Item::Group(_) => {}
                }
            }
        }
        ok
    }

    /// A group's `defaults`: the stage settings, each optional.
    fn settings(&mut self, node: &Node) -> Option<Settings> {
        let f = self.fields(node, "a group's `defaults`", fields::SETTINGS)?;
        let o = self.overrides(&f);
        Some(Settings {
            threshold: o.threshold?,
            debounce: o.debounce?,
            min_stage_time_s: o.min_stage_time_s?,
            timeout_s: o.timeout_s?,
            actions_per_chunk: o.actions_per_chunk?,
            inference: o.inference?,
            on_timeout: o.on_timeout?,
            on_failure: o.on_failure?,
            faults: o.faults?,
            head: o.head?,
            detector: o.detector?,
            completion: o.completion?,
            gate: o.gate?,
            confirm: o.confirm.confirm?,
            confirm_timeout_s: o.confirm.timeout?,
            if_no_operator: o.confirm.if_no_operator?,
        })
    }

    /// `gate: {kind: threshold}` or `{kind: evidence, early, horizon, progress, done}`.
    fn gate(&mut self, node: &Node) -> Option<GateSpec> {
        let f = self.fields(node, "`gate`", fields::GATE)?;
        #[derive(Clone, Copy)]
        enum Kind {
            Threshold,
            Evidence,
        }
        let kind = f.require(self, "kind").and_then(|n| {
            self.keyword(
                n,
                "kind",
                &[("threshold", Kind::Threshold), ("evidence", Kind::Evidence)],
            )
        })?;
        if let Kind::Threshold = kind {
            let extra: Vec<&str> = ["early", "horizon", "progress", "done", "onset", "parts"]
                .into_iter()
                .filter(|k| f.get(k).is_some())
                .collect();
            if let Some(k) = extra.first() {
                let n = f.get(k).expect("present");
                self.err_help(
                    "unknown-field",
                    format!("`{k}` is a setting of the evidence gate, not of `kind: threshold`"),
                    n,
                    "not for this gate",
                    "the threshold gate reads `threshold` and `debounce`; write `kind: evidence` \
                     for an evidence gate"
                        .into(),
                );
                return None;
            }
            return Some(GateSpec::Threshold);
        }
        let early = f.require(self, "early").and_then(|n| {
            let v = self.number(n, "early")?;
            if v > 0.0 && v <= 0.5 {
                return Some(v);
            }
            self.err_help(
                "out-of-range",
                format!("`early` must be more than 0 and at most 0.5, found {v}"),
                n,
                "must be in (0, 0.5]",
                "the probability that a stage is left while its work is in progress, such as \
                 0.001"
                    .into(),
            );
            None
        });
        let horizon = match f.get("horizon") {
            None => Some(500),
            Some(n) => self.integer_in(n, "horizon", 1, 1_000_000),
        };
        let progress = f
            .require(self, "progress")
            .and_then(|n| self.histogram(n, "progress"));
        let done = f
            .require(self, "done")
            .and_then(|n| self.histogram(n, "done"));
        let mismatch = matches!((&progress, &done), (Some(p), Some(d)) if p.len() != d.len());
        if let (true, Some(progress), Some(done)) = (mismatch, &progress, &done) {
            let n = f.get("done").expect("required above");
            self.err_help(
                "length-mismatch",
                format!(
                    "`done` has {} bins and `progress` {}: they must be the same bins",
                    done.len(),
                    progress.len()
                ),
                n,
                "other bins",
                "`seqrun sweep --fit-gate TRACE...` writes both from recorded traces".into(),
            );
            return None;
        }
        let onset = match f.get("onset") {
            None => Some(Vec::new()),
            Some(n) => self.weights(n, "onset", 100_000),
        };
        let parts = match (f.get("parts"), &done) {
            (None, _) => Some(Vec::new()),
            (Some(n), done) => self.parts(n, done.as_ref().map(Vec::len)),
        };
        if let (Some(n), None) = (f.get("parts"), f.get("onset")) {
            self.err_help(
                "missing-field",
                "`parts` needs `onset`: it says how `p` looks along the work, `onset` when the \
                 work gets done"
                    .into(),
                n,
                "without `onset`",
                "`seqrun sweep --fit-gate TRACE... --onset` writes both".into(),
            );
            return None;
        }
        let (early, horizon, progress, done) = (early?, horizon?, progress?, done?);
        Some(GateSpec::Evidence(EvidenceGate {
            early,
            horizon,
            progress,
            done,
            onset: onset?,
            parts: parts?,
        }))
    }

    /// `parts`: 1 to 100 histograms, over the bins of `done`.
    fn parts(&mut self, node: &Node, bins: Option<usize>) -> Option<Vec<Vec<f64>>> {
        let items = self.seq(node, "parts")?;
        if !(1..=100).contains(&items.len()) {
            self.err(
                "out-of-range",
                format!(
                    "`parts` must have 1 to 100 histograms, found {}",
                    items.len()
                ),
                node,
                "1 to 100 histograms",
            );
            return None;
        }
        let mut out = Vec::with_capacity(items.len());
        let mut ok = true;
        for item in items {
            let Some(h) = self.histogram(item, "parts") else {
                ok = false;
                continue;
            };
            if let Some(b) = bins.filter(|&b| b != h.len()) {
                self.err_help(
                    "length-mismatch",
                    format!(
                        "this `parts` histogram has {} bins and `done` {b}: they must be the \
                         same bins",
                        h.len()
                    ),
                    item,
                    "other bins",
                    "`seqrun sweep --fit-gate TRACE... --onset` writes them from recorded traces"
                        .into(),
                );
                ok = false;
            }
            out.push(h);
        }
        ok.then_some(out)
    }

    /// A histogram: 2 to 200 weights, none negative, not all zero.
    fn histogram(&mut self, node: &Node, field: &str) -> Option<Vec<f64>> {
        self.weights(node, field, 200)
    }

    /// 2 to `max` weights, none negative, not all zero.
    fn weights(&mut self, node: &Node, field: &str, max: usize) -> Option<Vec<f64>> {
        let items = self.seq(node, field)?;
        if !(2..=max).contains(&items.len()) {
            self.err(
                "out-of-range",
                format!("`{field}` must have 2 to {max} bins, found {}", items.len()),
                node,
                &format!("2 to {max} bins"),
            );
            return None;
        }
        let mut out = Vec::with_capacity(items.len());
        for item in items {
            out.push(self.number_in(item, field, 0.0, None)?);
        }
        if out.iter().sum::<f64>() <= 0.0 {
            self.err(
                "out-of-range",
                format!("`{field}` has no weight: every bin is 0"),
                node,
                "all zero",
            );
            return None;
        }
        Some(out)
    }

    /// `completion: {budget_s: S}`.
    fn completion(&mut self, node: &Node) -> Option<Completion> {
        let f = self.fields(node, "`completion`", fields::COMPLETION)?;
        let budget = f
            .require(self, "budget_s")
            .and_then(|n| self.number_in(n, "budget_s", 0.001, None));
        Some(Completion { budget_s: budget? })
    }

    /// One of a few words.
    pub(crate) fn keyword<T: Copy>(
        &mut self,
        node: &Node,
        field: &str,
        words: &[(&str, T)],
    ) -> Option<T> {
        if let NodeKind::Scalar(s) = &node.kind {
            if let Some((_, v)) = words.iter().find(|(w, _)| *w == s.text) {
                return Some(*v);
            }
        }
        let names: Vec<&str> = words.iter().map(|(w, _)| *w).collect();
        let found = match &node.kind {
            NodeKind::Scalar(s) => format!("`{}`", s.text),
            _ => node.type_name().to_owned(),
        };
        let mut d = Diagnostic::new(
            "unknown-keyword",
            format!("`{field}` must be {}, found {found}", or_list(&names)),
            node.span,
            &format!("expected {}", or_list(&names)),
        );
        if let NodeKind::Scalar(s) = &node.kind {
            if let Some(w) = did_you_mean(&s.text, &names) {
                d = d.with_help(format!("did you mean `{w}`?"));
            }
        }
        self.diags.push(d);
        None
    }

    fn rules(&mut self, node: Option<&Node>) -> Option<Vec<Rule>> {
        let Some(node) = node else {
            return Some(Vec::new());
        };
        let items = self.seq(node, "next")?;
        let mut out = Vec::new();
        let mut ok = true;
        for item in items {
            match self.rule(item) {
                Some(r) => out.push(r),
                None => ok = false,
            }
        }
        ok.then_some(out)
    }

    fn rule(&mut self, node: &Node) -> Option<Rule> {
        let f = self.fields(node, "a `next` rule", fields::RULE)?;
        let when = match f.get("when") {
            None => Some(None),
            Some(n) => self.cond(n, 0).map(Some),
        };
        let goto_node = f.require(self, "goto");
        let goto = goto_node.and_then(|n| self.target(n));
        let max = match f.get("max") {
            None => Some(None),
            Some(n) => self.integer_in(n, "max", 1, 1000).map(Some),
        };
        let c = self.confirmation(&f);
        Some(Rule {
            when: when?,
            goto: goto?,
            max: max?,
            confirm: c.confirm?,
            confirm_timeout_s: c.timeout?,
            if_no_operator: c.if_no_operator?,
            at: At(node.span),
            goto_at: At(goto_node.map_or(node.span, |n| n.span)),
        })
    }

    /// A `goto` target: `end`, `abort`, an id, or a path of ids (`dish#2/spinach`).
    fn target(&mut self, node: &Node) -> Option<String> {
        let t = self.string(node, "goto")?;
        let valid = t.split('/').all(|part| {
            let (id, rep) = match part.split_once('#') {
                Some((id, n)) => (id, Some(n)),
                None => (part, None),
            };
            let mut chars = id.chars();
            chars.next().is_some_and(|c| c.is_ascii_alphabetic())
                && chars.all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
                && rep.is_none_or(|n| n.parse::<u32>().is_ok_and(|k| k >= 1))
        });
        if !valid {
            self.err_help(
                "invalid-id",
                format!("`{t}` is not a valid target"),
                node,
                "invalid target",
                "a target is `end`, `abort`, a stage or group id, or a path such as `dish#2/spinach`"
                    .into(),
            );
            return None;
        }
        Some(t)
    }

    fn cond(&mut self, node: &Node, depth: usize) -> Option<Cond> {
        let f = self.fields(node, "a condition", fields::CONDITION)?;
        let kinds: Vec<&str> = ["outcome", "attempt", "output", "all", "any", "not"]
            .into_iter()
            .filter(|k| f.get(k).is_some())
            .collect();
        if kinds.len() != 1 {
            self.err_help(
                "bad-condition",
                if kinds.is_empty() {
                    "a condition needs one of `outcome`, `attempt`, `output`, `all`, `any`, `not`"
                        .into()
                } else {
                    format!("a condition has one kind, found {}", kinds.join(" and "))
                },
                node,
                "one condition here",
                "combine several with `all: [...]` or `any: [...]`".into(),
            );
            return None;
        }
        if kinds[0] != "output" {
            if let Some(n) = f.get("above").or(f.get("below")) {
                self.err(
                    "bad-condition",
                    "`above` and `below` go with `output`".into(),
                    n,
                    "only for outputs",
                );
                return None;
            }
        }
        let sub = |cx: &mut Self, n: &Node| {
            if depth >= 16 {
                cx.err(
                    "too-deep",
                    "conditions nest at most 16 deep".into(),
                    n,
                    "too deep",
                );
                return None;
            }
            cx.cond(n, depth + 1)
        };
        match kinds[0] {
            "outcome" => {
                let n = f.get("outcome")?;
                self.outcome(n)
                    .map(|outcome| Cond::Outcome(OutcomeCond { outcome }))
            }
            "attempt" => {
                let n = f.get("attempt")?;
                let c = self.fields(n, "an attempt comparison", fields::COMPARE)?;
                let read = |cx: &mut Self, k: &str| match c.get(k) {
                    None => Some(None),
                    Some(v) => cx.integer_in(v, k, 1, 1000).map(Some),
                };
                let cmp = Compare {
                    at_least: read(self, "at_least")?,
                    at_most: read(self, "at_most")?,
                    equals: read(self, "equals")?,
                };
                if cmp == Compare::default() {
                    self.err_help(
                        "bad-condition",
                        "an attempt comparison needs `at_least`, `at_most` or `equals`".into(),
                        n,
                        "no bound",
                        "such as `attempt: {at_least: 2}`".into(),
                    );
                    return None;
                }
                Some(Cond::Attempt(AttemptCond { attempt: cmp }))
            }
            "output" => {
                let n = f.get("output")?;
                let name = self.output_name(n)?;
                let bound = |cx: &mut Self, k: &str| match f.get(k) {
                    None => Some(None),
                    Some(v) => cx.number(v, k).map(Some),
                };
                let (above, below) = (bound(self, "above")?, bound(self, "below")?);
                if above.is_none() == below.is_none() {
                    self.err_help(
                        "bad-condition",
                        format!(
                            "the condition on output `{name}` needs exactly one of `above` and `below`"
                        ),
                        node,
                        "one bound here",
                        "such as `{output: bowl_full, above: 0.5}`".into(),
                    );
                    return None;
                }
                Some(Cond::Output(OutputCond {
                    output: name,
                    above,
                    below,
                    at: At(n.span),
                }))
            }
            kind @ ("all" | "any") => {
                let n = f.get(kind)?;
                let items = self.seq(n, kind)?;
                if items.is_empty() {
                    self.err(
                        "empty-list",
                        format!("`{kind}` needs at least one condition"),
                        n,
                        "empty",
                    );
                    return None;
                }
                let mut out = Vec::new();
                let mut ok = true;
                for i in items {
                    match sub(self, i) {
                        Some(c) => out.push(c),
                        None => ok = false,
                    }
                }
                if !ok {
                    return None;
                }
                Some(if kind == "all" {
                    Cond::All(AllCond { all: out })
                } else {
                    Cond::Any(AnyCond { any: out })
                })
            }
            _ => {
                let n = f.get("not")?;
                sub(self, n).map(|c| Cond::Not(NotCond { not: Box::new(c) }))
            }
        }
    }

    fn outcome(&mut self, node: &Node) -> Option<OutcomeName> {
        self.keyword(
            node,
            "outcome",
            &[
                ("completion", OutcomeName::Completion),
                ("timeout", OutcomeName::Timeout),
                ("failure", OutcomeName::Failure),
            ],
        )
    }

    /// An output name: an id (letters, digits, `_`, `-`), not `p`.
    fn output_name(&mut self, node: &Node) -> Option<String> {
        let name = self.string(node, "output")?;
        let mut chars = name.chars();
        let valid = chars.next().is_some_and(|c| c.is_ascii_alphabetic())
            && chars.all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
        if !valid || name == "p" {
            self.err_help(
                "invalid-id",
                format!("`{name}` is not a valid output name"),
                node,
                "invalid output name",
                "output names start with a letter and hold letters, digits, `_` and `-`; \
                 `p` is the completion probability itself"
                    .into(),
            );
            return None;
        }
        Some(name)
    }

    /// `robot.cameras`: names, each once.
    fn cameras(&mut self, node: Option<&Node>) -> Option<Vec<String>> {
        self.unique(
            node,
            "cameras",
            ("camera", "listed", "second listing"),
            |cx, n| cx.string(n, "camera"),
        )
    }

    /// A list of names, each once (`outputs`, `robot.cameras`); absent is empty. `said`: what
    /// a name is, how it was given, the label of a second one.
    fn unique(
        &mut self,
        node: Option<&Node>,
        field: &str,
        (what, verb, label): (&str, &str, &str),
        mut read: impl FnMut(&mut Self, &Node) -> Option<String>,
    ) -> Option<Vec<String>> {
        let Some(node) = node else {
            return Some(Vec::new());
        };
        let items = self.seq(node, field)?;
        let mut out: Vec<String> = Vec::new();
        let mut ok = true;
        for i in items {
            match read(self, i) {
                Some(n) if out.contains(&n) => {
                    self.err(
                        "duplicate-id",
                        format!("{what} `{n}` is {verb} twice"),
                        i,
                        label,
                    );
                    ok = false;
                }
                Some(n) => out.push(n),
                None => ok = false,
            }
        }
        ok.then_some(out)
    }

    fn outputs(&mut self, node: Option<&Node>) -> Option<Vec<String>> {
        self.unique(
            node,
            "outputs",
            ("output", "declared", "second declaration"),
            |cx, n| cx.output_name(n),
        )
    }

    fn recover(&mut self, node: Option<&Node>, arms: Option<&[String]>) -> Option<Option<Recover>> {
        let Some(node) = node else {
            return Some(None);
        };
        let f = self.fields(node, "`recover`", fields::RECOVER)?;
        let on = match f.get("on") {
            None => Some(vec![OutcomeName::Timeout, OutcomeName::Failure]),
            Some(n) => self.recover_on(n),
        };
        let retries = match f.get("retries") {
            None => Some(1),
            Some(n) => self.integer_in(n, "retries", 1, 100),
        };
        let with = f
            .require(self, "with")
            .and_then(|n| self.items(n, arms, "with", "a recovery"));
        Some(Some(Recover {
            on: on?,
            retries: retries?,
            with: with?,
            at: At(f.get("with").map_or(node.span, |n| n.span)),
        }))
    }

    /// `on: [timeout, failure]`: the outcomes a recovery starts on.
    fn recover_on(&mut self, node: &Node) -> Option<Vec<OutcomeName>> {
        let items = self.seq(node, "on")?;
        let mut out: Vec<OutcomeName> = Vec::new();
        let mut ok = true;
        for i in items {
            match self.outcome(i) {
                Some(OutcomeName::Completion) => {
                    self.err_help(
                        "bad-condition",
                        "a recovery starts on `timeout` or `failure`, not on `completion`".into(),
                        i,
                        "not a failure",
                        "a completed stage needs no recovery; use `next` to branch on completion"
                            .into(),
                    );
                    ok = false;
                }
                Some(o) if !out.contains(&o) => out.push(o),
                Some(_) => {}
                None => ok = false,
            }
        }
        if ok && out.is_empty() {
            self.err(
                "empty-list",
                "`on` needs `timeout`, `failure` or both".into(),
                node,
                "empty",
            );
            ok = false;
        }
        ok.then_some(out)
    }

    fn subtask(&mut self, node: &Node, arms: Option<&[String]>) -> Option<Subtask> {
        let f = self.fields(node, "a subtask", fields::SUBTASK)?;
        let id_at = f.get("id").map_or(node.span, |n| n.span);
        let id = f.require(self, "id").and_then(|n| self.stage_id(n, "id"));
        let prompt = f
            .require(self, "prompt")
            .and_then(|n| self.string(n, "prompt"));
        let arm_at = f.get("arm").map_or(node.span, |n| n.span);
        let arm = f.require(self, "arm").and_then(|n| {
            let arm = self.string(n, "arm")?;
            let arms = arms?;
            if arm == BOTH || arms.contains(&arm) {
                return Some(arm);
            }
            let mut known: Vec<&str> = arms.iter().map(String::as_str).collect();
            known.push(BOTH);
            let help = match did_you_mean(&arm, &known) {
                Some(s) => format!("did you mean `{s}`?"),
                None => format!("the arms are: {}", known.join(", ")),
            };
            self.err_help(
                "unknown-arm",
                format!("unknown arm `{arm}`"),
                n,
                "not an arm of this robot",
                help,
            );
            None
        });
        let repeat = match f.get("repeat") {
            None => Some(1),
            Some(n) => self.integer_in(n, "repeat", 1, 1000),
        };
        let o = self.overrides(&f);
        let outputs = self.outputs(f.get("outputs"));
        let next = self.rules(f.get("next"));
        let recover = self.recover(f.get("recover"), arms);
        Some(Subtask {
            id: id?,
            prompt: prompt?,
            arm: arm?,
            repeat: repeat?,
            threshold: o.threshold?,
            debounce: o.debounce?,
            min_stage_time_s: o.min_stage_time_s?,
            timeout_s: o.timeout_s?,
            actions_per_chunk: o.actions_per_chunk?,
            inference: o.inference?,
            on_timeout: o.on_timeout?,
            on_failure: o.on_failure?,
            faults: o.faults?,
            head: o.head?,
            detector: o.detector?,
            completion: o.completion?,
            gate: o.gate?,
            confirm: o.confirm.confirm?,
            confirm_timeout_s: o.confirm.timeout?,
            if_no_operator: o.confirm.if_no_operator?,
            outputs: outputs?,
            next: next?,
            recover: recover?,
            at: At(id_at),
            arm_at: At(arm_at),
        })
    }
}

/// Stages an item expands to, recoveries included.
fn stage_count(item: &Item) -> u64 {
    let own = match item {
        Item::Subtask(_) => 1,
        Item::Parallel(p) => p
            .parallel
            .branches
            .iter()
            .flatten()
            .map(stage_count)
            .fold(0, u64::saturating_add),
        Item::Group(g) => g
            .subtasks
            .iter()
            .map(stage_count)
            .fold(0, u64::saturating_add),
    };
    let rec = item.recover().map_or(0, |r| {
        r.with.iter().map(stage_count).fold(0, u64::saturating_add)
    });
    u64::from(item.repeat()).saturating_mul(own.saturating_add(rec))
}

fn or_list(words: &[&str]) -> String {
    match words {
        [] => String::new(),
        [one] => format!("`{one}`"),
        [init @ .., last] => format!(
            "{} or `{last}`",
            init.iter()
                .map(|w| format!("`{w}`"))
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

fn has_key(node: &Node, key: &str) -> bool {
    matches!(&node.kind, NodeKind::Map(entries)
        if entries.iter().any(|(k, _)| matches!(&k.kind, NodeKind::Scalar(s) if s.text == key)))
}

/// Most stages a task may expand to.
pub const MAX_STAGES: u64 = 100_000;

struct Overrides {
    threshold: Option<Option<f64>>,
    debounce: Option<Option<u32>>,
    min_stage_time_s: Option<Option<f64>>,
    timeout_s: Option<Option<f64>>,
    actions_per_chunk: Option<Option<u32>>,
    inference: Option<Option<Inference>>,
    on_timeout: Option<Option<Policy>>,
    on_failure: Option<Option<Policy>>,
    faults: Option<Option<Faults>>,
    head: Option<Option<String>>,
    detector: Option<Option<String>>,
    completion: Option<Option<Completion>>,
    gate: Option<Option<GateSpec>>,
    confirm: Confirmation,
}

/// `confirm`, `confirm_timeout_s` and `if_no_operator`, each optional; outer `None`: invalid.
struct Confirmation {
    confirm: Option<Option<ConfirmBy>>,
    timeout: Option<Option<f64>>,
    if_no_operator: Option<Option<IfNoOperator>>,
}

/// The arm names a `robot` mapping defines, if its `arms` is a mapping at all.
fn arm_names(robot: &Node) -> Option<Vec<String>> {
    let NodeKind::Map(entries) = &robot.kind else {
        return None;
    };
    let (_, arms) = entries
        .iter()
        .find(|(k, _)| matches!(&k.kind, NodeKind::Scalar(s) if s.text == "arms"))?;
    let NodeKind::Map(arms) = &arms.kind else {
        return None;
    };
    Some(
        arms.iter()
            .filter_map(|(k, _)| match &k.kind {
                NodeKind::Scalar(s) => Some(s.text.clone()),
                _ => None,
            })
            .collect(),
    )
}

fn id_text(subtask: &Node) -> Option<String> {
    match &id_node(subtask).kind {
        NodeKind::Scalar(s) if !std::ptr::eq(id_node(subtask), subtask) => Some(s.text.clone()),
        _ => None,
    }
}

fn id_node(subtask: &Node) -> &Node {
    if let NodeKind::Map(entries) = &subtask.kind {
        for (k, v) in entries {
            if matches!(&k.kind, NodeKind::Scalar(s) if s.text == "id") {
                return v;
            }
        }
    }
    subtask
}
