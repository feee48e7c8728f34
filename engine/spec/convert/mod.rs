//! From the spanned YAML tree to a checked [`TaskFile`], collecting every error on the way.
//!
//! Each reader returns `None` after recording a diagnostic, and the caller carries on with the
//! next field, so one pass reports all problems of a file. Checks that span several fields
//! (arm geometry, home pose against limits, duplicate ids, unknown arms) run once the fields
//! they need were read without error, so a typo is not reported twice.

mod robot;
mod rules;
mod settings;

use std::collections::{BTreeMap, HashMap};

use super::diag::{Diagnostic, did_you_mean, line_col};
use super::yaml::{self, Node, NodeKind, Value};
use super::{
    AllCond, AnyCond, ArmSpec, AttemptCond, BOTH, BranchFailure, Compare, Completion, Cond,
    ConfirmBy, Defaults, End, EndMotion, EndPose, EvidenceGate, FORMAT_VERSION, Faults, FileRef,
    FinalPolicy, GateSpec, Group, IfNoOperator, Inference, Item, Join, JoinWord, NotCond, OnLimit,
    Order, OutcomeCond, OutcomeName, OutputCond, Parallel, Policy, Recover, Region, RetryPolicy,
    RobotSpec, Rule, Select, Settings, StepFrom, Subtask, TaskFile, fields,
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
            .push(Diagnostic::at(code, message, node.at(), label));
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
            .push(Diagnostic::at(code, message, node.at(), label).with_help(help));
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
            let name = &*s.text;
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
        let mut end = self.end(f.get("end"), robot.as_ref());
        // A region's branches go home arm by arm as they finish, so a task that ends with one
        // has no last stage whose home `end` could replace.
        if let (Some(Some(e)), Some(items), Some(n)) = (&end, &subtasks, f.get("end")) {
            let moves = !matches!(e, End::Motion(EndMotion::Home));
            if moves && matches!(items.last(), Some(Item::Parallel(_))) {
                self.err_help(
                    "end-after-region",
                    "a task whose last item is a parallel region cannot set `end`".into(),
                    n,
                    "the region's arms go home as their branches finish",
                    "end the task with a stage (one that moves both arms, say), whose home `end` replaces".into(),
                );
                end = None;
            }
        }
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
            end: end?,
        })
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
        let mut out = Vec::with_capacity(items.len());
        let mut ok = true;
        let mut ids: HashMap<String, (usize, &'static str)> = HashMap::new();
        for item in items {
            // Duplicate ids are checked on the id alone, so they are found even when the rest
            // of the subtask has errors of its own. A subtask's id, a group's name and a
            // region's id are all paths in this list (`sweets`, `sweets/kinder`), so they
            // must all differ.
            if let Some(id) = id_text(item) {
                let kind = item_kind(item);
                if let Some(&(first, first_kind)) = ids.get(&id) {
                    // Only located when reported: locating every id would be quadratic.
                    let (line, col) = line_col(self.text, first);
                    let (message, help) = if (first_kind, kind) == ("subtask", "subtask") {
                        (
                            format!("subtask id `{id}` is used twice"),
                            "to do a subtask several times in a row use `repeat: N`",
                        )
                    } else if first_kind == kind {
                        (
                            format!("{kind} `{id}` is used twice"),
                            "its stages would have the same paths; to do it several times in a row use `repeat: N`",
                        )
                    } else {
                        (
                            format!("{kind} `{id}` has the path of the {first_kind} before it"),
                            "a subtask's id, a group's name and a region's id are paths (`sweets/kinder`), so they must differ within one list",
                        )
                    };
                    self.err_help(
                        "duplicate-id",
                        message,
                        id_node(item),
                        "second use",
                        format!("the first is at line {line}, column {col}; {help}"),
                    );
                    ok = false;
                } else {
                    ids.insert(id, (id_node(item).span.start, kind));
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
        let id_at = f.get("group").unwrap_or(node).at();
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
            defaults: defaults?.map(Box::new),
            repeat: repeat?,
            order: order?,
            select: select?,
            next: next?,
            recover: recover?,
            subtasks: subtasks?,
            at: id_at,
        })
    }

    /// `{parallel: {branches: [[...], [...]], join, on_failure, id}}`, with the checks that
    /// need the whole region: ids unique across branches, no region inside a branch, and arms
    /// owned by one branch only (checked before anything moves).
    fn parallel(&mut self, node: &Node, arms: Option<&[String]>) -> Option<Parallel> {
        let outer = self.fields(node, "a parallel item", fields::PARALLEL)?;
        let body = outer.require(self, "parallel")?;
        let f = self.fields(body, "`parallel`", fields::REGION)?;
        let id_at = f.get("id").unwrap_or(node).at();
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
            at: id_at,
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
                            Diagnostic::at(
                                "nested-parallel",
                                "a parallel region inside a branch of another".into(),
                                p.at,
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
                                Diagnostic::at("arm-conflict", what, s.arm_at, "second use")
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

    fn subtask(&mut self, node: &Node, arms: Option<&[String]>) -> Option<Subtask> {
        let f = self.fields(node, "a subtask", fields::SUBTASK)?;
        let id_at = f.get("id").unwrap_or(node).at();
        let id = f.require(self, "id").and_then(|n| self.stage_id(n, "id"));
        let prompt = f
            .require(self, "prompt")
            .and_then(|n| self.string(n, "prompt"));
        let arm_at = f.get("arm").unwrap_or(node).at();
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
            settings: o?.into(),
            outputs: outputs?,
            next: next?,
            recover: recover?,
            at: id_at,
            arm_at,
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
        if entries.iter().any(|(k, _)| matches!(&k.kind, NodeKind::Scalar(s) if &*s.text == key)))
}

/// Most stages a task may expand to.
pub const MAX_STAGES: u64 = 100_000;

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
        .find(|(k, _)| matches!(&k.kind, NodeKind::Scalar(s) if &*s.text == "arms"))?;
    let NodeKind::Map(arms) = &arms.kind else {
        return None;
    };
    Some(
        arms.iter()
            .filter_map(|(k, _)| match &k.kind {
                NodeKind::Scalar(s) => Some(s.text.to_string()),
                _ => None,
            })
            .collect(),
    )
}

fn id_text(subtask: &Node) -> Option<String> {
    match &id_node(subtask).kind {
        NodeKind::Scalar(s) if !std::ptr::eq(id_node(subtask), subtask) => Some(s.text.to_string()),
        _ => None,
    }
}

/// The node naming an item: a subtask's `id`, a group's `group`, a region's `parallel.id`
/// (the item itself when it has none).
fn id_node(subtask: &Node) -> &Node {
    if let NodeKind::Map(entries) = &subtask.kind {
        for (k, v) in entries {
            match &k.kind {
                NodeKind::Scalar(s) if &*s.text == "id" => return v,
                NodeKind::Scalar(s)
                    if &*s.text == "group" && matches!(v.kind, NodeKind::Scalar(_)) =>
                {
                    return v;
                }
                NodeKind::Scalar(s) if &*s.text == "parallel" => {
                    let id = id_node(v);
                    if !std::ptr::eq(id, v) {
                        return id;
                    }
                }
                _ => {}
            }
        }
    }
    subtask
}

/// What an item of a list is, as diagnostics name it.
fn item_kind(item: &Node) -> &'static str {
    if has_key(item, "parallel") {
        "region"
    } else if has_key(item, "group") {
        "group"
    } else {
        "subtask"
    }
}
