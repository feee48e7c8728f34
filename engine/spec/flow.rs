//! The task's items expanded into instances, and the checks across them.
//!
//! A [`Plan`] is the tree of item *instances*: a subtask or group with `repeat: N` gives N
//! instances (`dish#1`, `dish#2`), each with its stage path, its place in execution order and
//! its recovery's instances under it (`meatball/regrasp`). Rules' `goto` targets are resolved
//! here, once, for both the checks and the compiler, so the two can never disagree.
//!
//! Resolution: a target names an item by id or by a path of ids (`dish#2/spinach`), matched
//! against the end of instance paths. It is looked up in the rule's own group first, then in
//! each enclosing one, out to the task: the innermost scope with a match wins; two matches in
//! one scope are ambiguous. A bare id of a repeated item names its first repetition. A
//! recovery's stages can only be named from inside that recovery.
//!
//! Invariants: knows nothing about graphs; the checks only read the plan and the items.

use super::diag::{Diagnostic, Span, did_you_mean, line_col};
use super::{Item, Order, Rule, Select};

/// Where a rule goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Target {
    End,
    Abort,
    /// An instance of the plan.
    Inst(usize),
}

/// One instance of an item.
#[derive(Debug, Clone)]
pub struct Inst<'a> {
    pub item: &'a Item,
    /// Stage path: `dish#2/spinach`.
    pub path: String,
    /// The repetition, when the item repeats (`Some(2)` for `dish#2`).
    pub rep: Option<u32>,
    /// The enclosing group's instance, or the main part's for a recovery's items.
    pub parent: Option<usize>,
    /// A group's items, in order.
    pub children: Vec<usize>,
    /// The recovery's items, in order.
    pub recovery: Vec<usize>,
    /// Positions of its first and last stage in execution order (recoveries excluded).
    pub first: usize,
    pub last: usize,
    /// Its first and last position as walked: for a recovery's instances, their order inside
    /// the recovery (where `first` and `last` give the main part's place).
    pub own: (usize, usize),
    /// The main part whose recovery this instance is in (the nearest one).
    pub recovery_of: Option<usize>,
    /// The member of an `order: any` group this instance is inside (the nearest one).
    pub member: Option<usize>,
    /// The rules' resolved targets, one per rule of `item.next()`.
    pub targets: Vec<Result<Target, Unresolved>>,
    /// A parallel region's branches: its children, split by branch.
    pub branches: Vec<Vec<usize>>,
    /// The parallel region and the branch (its index) this instance is inside.
    pub branch: Option<(usize, usize)>,
}

/// Why a target could not be resolved.
#[derive(Debug, Clone, PartialEq)]
pub enum Unresolved {
    Unknown { suggestion: Option<String> },
    Ambiguous(Vec<String>),
}

#[derive(Debug, Clone)]
pub struct Plan<'a> {
    pub insts: Vec<Inst<'a>>,
    /// The top-level instances, in order.
    pub roots: Vec<usize>,
    /// The instances of each item id, ascending: where a target's last segment can point, so
    /// that resolving a rule does not scan every instance.
    by_id: std::collections::HashMap<&'a str, Vec<usize>>,
}

impl<'a> Plan<'a> {
    pub fn new(items: &'a [Item]) -> Plan<'a> {
        let mut plan = Plan {
            // At least one instance per item (more for repeats and what is nested).
            insts: Vec::with_capacity(items.len()),
            roots: Vec::new(),
            by_id: Default::default(),
        };
        let mut pos = 0;
        plan.roots = plan.walk(items, None, "", &mut pos, None, None, false, None);
        plan.insts.shrink_to_fit();
        for (i, inst) in plan.insts.iter().enumerate() {
            plan.by_id.entry(inst.item.id()).or_default().push(i);
        }
        for i in 0..plan.insts.len() {
            let rules = plan.insts[i].item.next();
            let targets = rules.iter().map(|r| plan.resolve(i, &r.goto)).collect();
            plan.insts[i].targets = targets;
        }
        plan
    }

    #[allow(clippy::too_many_arguments)]
    fn walk(
        &mut self,
        items: &'a [Item],
        parent: Option<usize>,
        prefix: &str,
        pos: &mut usize,
        recovery_of: Option<usize>,
        member: Option<usize>,
        any: bool,
        branch: Option<(usize, usize)>,
    ) -> Vec<usize> {
        let mut out = Vec::new();
        for item in items {
            let n = item.repeat();
            for k in 1..=n {
                let rep = (n > 1).then_some(k);
                let seg = match rep {
                    Some(k) => format!("{}#{k}", item.id()),
                    None => item.id().to_owned(),
                };
                let path = if prefix.is_empty() {
                    seg
                } else {
                    format!("{prefix}/{seg}")
                };
                let me = self.insts.len();
                self.insts.push(Inst {
                    item,
                    path: path.clone(),
                    rep,
                    parent,
                    children: Vec::new(),
                    recovery: Vec::new(),
                    first: *pos,
                    last: *pos,
                    own: (*pos, *pos),
                    recovery_of,
                    member: if any { Some(me) } else { member },
                    targets: Vec::new(),
                    branches: Vec::new(),
                    branch,
                });
                let member = self.insts[me].member;
                match item {
                    Item::Group(g) => {
                        let kids = self.walk(
                            &g.subtasks,
                            Some(me),
                            &path,
                            pos,
                            recovery_of,
                            member,
                            g.order == Order::Any,
                            branch,
                        );
                        self.insts[me].children = kids;
                    }
                    Item::Parallel(p) => {
                        // A region is no naming scope: its stages keep their own ids.
                        for (b, items) in p.parallel.branches.iter().enumerate() {
                            let kids = self.walk(
                                items,
                                Some(me),
                                prefix,
                                pos,
                                recovery_of,
                                member,
                                false,
                                Some((me, b)),
                            );
                            self.insts[me].children.extend(&kids);
                            self.insts[me].branches.push(kids);
                        }
                    }
                    Item::Subtask(_) => *pos += 1,
                }
                self.insts[me].last = pos.saturating_sub(1).max(self.insts[me].first);
                self.insts[me].own = (self.insts[me].first, self.insts[me].last);
                if let Some(r) = item.recover() {
                    // Recovery stages take no place in the main order.
                    let mut rpos = *pos;
                    let kids = self.walk(
                        &r.with,
                        Some(me),
                        &path,
                        &mut rpos,
                        Some(me),
                        member,
                        false,
                        branch,
                    );
                    for &c in &kids {
                        self.reposition(c, self.insts[me].last);
                    }
                    self.insts[me].recovery = kids;
                }
                out.push(me);
            }
        }
        out
    }

    /// Gives a recovery's instances the main part's last position.
    fn reposition(&mut self, i: usize, at: usize) {
        self.insts[i].first = at;
        self.insts[i].last = at;
        let kids: Vec<usize> = self.insts[i]
            .children
            .iter()
            .chain(&self.insts[i].recovery)
            .copied()
            .collect();
        for c in kids {
            self.reposition(c, at);
        }
    }

    /// Whether `anc` is `i` or encloses it.
    pub fn within(&self, i: usize, anc: usize) -> bool {
        let mut at = Some(i);
        while let Some(x) = at {
            if x == anc {
                return true;
            }
            at = self.insts[x].parent;
        }
        false
    }

    /// Resolves a `goto` written on instance `owner`.
    pub fn resolve(&self, owner: usize, target: &str) -> Result<Target, Unresolved> {
        match target {
            "end" => return Ok(Target::End),
            "abort" => return Ok(Target::Abort),
            _ => {}
        }
        let want: Vec<(&str, Option<u32>)> = target
            .split('/')
            .map(|s| match s.split_once('#') {
                Some((id, k)) => (id, k.parse().ok()),
                None => (s, None),
            })
            .collect();
        let rec = self.insts[owner].recovery_of;
        let matches = |i: usize| {
            let inst = &self.insts[i];
            if inst.recovery_of.is_some() && inst.recovery_of != rec {
                return false;
            }
            let mut at = Some(i);
            for (j, (id, k)) in want.iter().enumerate().rev() {
                let Some(x) = at else { return false };
                let xi = &self.insts[x];
                let last = j + 1 == want.len();
                let rep_ok = match k {
                    Some(k) => xi.rep == Some(*k),
                    // A bare id names the first repetition of the item it ends on.
                    None => !last || xi.rep.is_none_or(|r| r == 1),
                };
                if xi.item.id() != *id || !rep_ok {
                    return false;
                }
                at = xi.parent;
                // A region is no naming scope: paths go through it.
                while let Some(p) = at.filter(|&p| matches!(self.insts[p].item, Item::Parallel(_)))
                {
                    at = self.insts[p].parent;
                }
            }
            true
        };
        // Only an instance of the last segment's id can match.
        let last = want.last().map_or("", |w| w.0);
        let candidates = self.by_id.get(last).map_or(&[][..], Vec::as_slice);
        // Scopes from the owner's enclosing group outwards; `None` is the task.
        let mut scope = self.insts[owner].parent;
        loop {
            let found: Vec<usize> = candidates
                .iter()
                .copied()
                .filter(|&i| scope.is_none_or(|s| i != s && self.within(i, s)))
                .filter(|&i| matches(i))
                .collect();
            match found.len() {
                1 => return Ok(Target::Inst(found[0])),
                0 => {}
                _ => {
                    return Err(Unresolved::Ambiguous(
                        found.iter().map(|&i| self.insts[i].path.clone()).collect(),
                    ));
                }
            }
            match scope {
                None => break,
                Some(s) => scope = self.insts[s].parent,
            }
        }
        let mut names: Vec<&str> = self.insts.iter().map(|i| i.item.id()).collect();
        names.extend(self.insts.iter().map(|i| i.path.as_str()));
        names.sort_unstable();
        names.dedup();
        Err(Unresolved::Unknown {
            suggestion: did_you_mean(target, &names).map(str::to_owned),
        })
    }

    /// The output names a rule of instance `i` may read: its own `outputs`, or for a group
    /// those of every stage inside.
    fn declared(&self, i: usize) -> Vec<&'a str> {
        match self.insts[i].item {
            Item::Subtask(s) => s.outputs.iter().map(String::as_str).collect(),
            Item::Group(_) | Item::Parallel(_) => self.insts[i]
                .children
                .iter()
                .flat_map(|&c| self.declared(c))
                .collect(),
        }
    }
}

/// Every check across items, each located; empty when the items are consistent.
pub fn check(text: &str, items: &[Item]) -> Vec<Diagnostic> {
    let plan = Plan::new(items);
    let mut out: Vec<Diagnostic> = Vec::new();
    let mut push = |d: Diagnostic| {
        if !out.iter().any(|o| o.span == d.span && o.code == d.code) {
            out.push(d);
        }
    };
    for (i, inst) in plan.insts.iter().enumerate() {
        let rules = inst.item.next();
        for (r, target) in rules.iter().zip(&inst.targets) {
            match target {
                Err(Unresolved::Unknown { suggestion }) => {
                    let mut d = Diagnostic::at(
                        "unknown-target",
                        format!("no stage or group `{}` to go to", r.goto),
                        r.goto_at,
                        "unknown target",
                    );
                    d = match suggestion {
                        Some(s) => d.with_help(format!("did you mean `{s}`?")),
                        None => d.with_help(
                            "a target is a stage or group id, a path such as `dish#2/spinach`, \
                             `end` or `abort`",
                        ),
                    };
                    push(d);
                }
                Err(Unresolved::Ambiguous(paths)) => push(
                    Diagnostic::at(
                        "ambiguous-target",
                        format!("`{}` names {} stages or groups here", r.goto, paths.len()),
                        r.goto_at,
                        "ambiguous target",
                    )
                    .with_help(format!(
                        "it is inside a repeat; name one with its path: {}",
                        list(paths)
                    )),
                ),
                Ok(Target::Inst(t)) => {
                    let t = *t;
                    let ti = &plan.insts[t];
                    // Backwards in the main order, or inside one recovery, in its own order.
                    let back = match ti.recovery_of {
                        None => ti.first <= inst.last,
                        Some(m) => inst.recovery_of == Some(m) && ti.own.0 <= inst.own.1,
                    };
                    if r.max.is_none() && back {
                        push(
                            Diagnostic::at(
                                "unbounded-jump",
                                format!(
                                    "this rule can jump back to `{}` and has no `max`",
                                    ti.path
                                ),
                                r.goto_at,
                                "jumps back without a bound",
                            )
                            .with_help(
                                "add `max: N`: the rule is taken at most N times per run, so the \
                                 run always ends",
                            ),
                        );
                    }
                    if let Some(m) = inst.member {
                        if !plan.within(t, m) {
                            push(
                                Diagnostic::at(
                                    "not-independent",
                                    format!(
                                        "`{}` is a member of an any-order group, and this rule leaves it for `{}`",
                                        plan.insts[m].path, ti.path
                                    ),
                                    r.goto_at,
                                    "leaves the member",
                                )
                                .with_help(
                                    "members of `order: any` run each exactly once, in an order \
                                     chosen at run time: their rules stay inside the member (or \
                                     go to `end` or `abort`)",
                                ),
                            );
                        }
                    }
                    if inst.branch != ti.branch
                        && !matches!(ti.item, Item::Parallel(_) if Some(t) == inst.branch.map(|b| b.0))
                    {
                        let (code, what, help) = match inst.branch {
                            Some(_) => (
                                "leaves-branch",
                                format!("this rule leaves its branch for `{}`", ti.path),
                                "a branch of a parallel region runs beside the others: its rules \
                                 stay inside it (or go to `end`, the branch's end, or `abort`)",
                            ),
                            None => (
                                "enters-branch",
                                format!(
                                    "this rule goes into a branch of a parallel region: `{}`",
                                    ti.path
                                ),
                                "a region starts all its branches together: go to the region \
                                 (its `id`) instead",
                            ),
                        };
                        push(
                            Diagnostic::at(code, what, r.goto_at, "crosses a branch")
                                .with_help(help),
                        );
                    }
                    if let Some(main) = inst.recovery_of {
                        if plan.within(t, main) && !within_recovery(&plan, t, main) {
                            push(
                                Diagnostic::at(
                                    "recovery-contains-main",
                                    format!(
                                        "a rule in the recovery of `{}` goes back into it",
                                        plan.insts[main].path
                                    ),
                                    r.goto_at,
                                    "goes to the main part",
                                )
                                .with_help(
                                    "a recovery returns to its main part by itself once its last \
                                     item completes",
                                ),
                            );
                        }
                    }
                }
                Ok(_) => {}
            }
            let declared = plan.declared(i);
            for (name, at) in outputs_read(r) {
                if !declared.contains(&name) {
                    let mut d = Diagnostic::new(
                        "undeclared-output",
                        format!("output `{name}` is not declared by `{}`", inst.path),
                        at,
                        "not declared",
                    );
                    d = match did_you_mean(name, &declared) {
                        Some(s) => d.with_help(format!("did you mean `{s}`?")),
                        None => {
                            d.with_help(format!("declare it on the stage: `outputs: [{name}]`"))
                        }
                    };
                    push(d);
                }
            }
        }
        // A rule after one that always holds is never tried.
        if let Some(k) = rules.iter().position(|r| r.when.is_none()) {
            for r in &rules[k + 1..] {
                push(
                    Diagnostic::at(
                        "unreachable-rule",
                        "this rule is never tried: the rule before it always holds".into(),
                        r.goto_at,
                        "never tried",
                    )
                    .with_help("give the earlier rule a `when`, or move this one before it"),
                );
            }
        }
        if let Some(rec) = inst.item.recover() {
            for id_at in same_id(&rec.with, inst.item.id()) {
                push(
                    Diagnostic::new(
                        "recovery-contains-main",
                        format!(
                            "the recovery of `{}` contains `{}` itself",
                            inst.path,
                            inst.item.id()
                        ),
                        id_at,
                        "the main part again",
                    )
                    .with_help(
                        "the main part runs again by itself after a successful recovery; the \
                         recovery holds only what clears the failure",
                    ),
                );
            }
        }
        if let Item::Group(g) = inst.item {
            if g.select == Select::State && g.order != Order::Any {
                push(
                    Diagnostic::at(
                        "select-without-any",
                        format!(
                            "group `{}` has `select: state` but runs in listed order",
                            g.group
                        ),
                        g.at,
                        "select has no effect",
                    )
                    .with_help("add `order: any`, or remove `select`"),
                );
            }
        }
    }
    unreachable(text, &plan, &mut push);
    out
}

/// Whether instance `t` is inside the recovery of `main`.
fn within_recovery(plan: &Plan<'_>, t: usize, main: usize) -> bool {
    plan.insts[main].recovery.iter().any(|&r| plan.within(t, r))
}

/// Items after one that always jumps elsewhere, and that no rule goes to.
fn unreachable(text: &str, plan: &Plan<'_>, push: &mut impl FnMut(Diagnostic)) {
    let targeted: Vec<usize> = plan
        .insts
        .iter()
        .flat_map(|i| i.targets.iter())
        .filter_map(|t| match t {
            Ok(Target::Inst(t)) => Some(*t),
            _ => None,
        })
        .collect();
    let lists: Vec<(Vec<usize>, bool)> = std::iter::once((plan.roots.clone(), false))
        .chain(plan.insts.iter().flat_map(|i| {
            let any = matches!(i.item, Item::Group(g) if g.order == Order::Any);
            let mut lists = vec![(i.recovery.clone(), false)];
            if i.branches.is_empty() {
                lists.push((i.children.clone(), any));
            } else {
                lists.extend(i.branches.iter().map(|b| (b.clone(), false)));
            }
            lists
        }))
        .collect();
    for (list, any) in lists {
        if any {
            continue;
        }
        for w in list.windows(2) {
            let (prev, this) = (w[0], w[1]);
            let p = &plan.insts[prev];
            let jumps = p
                .item
                .next()
                .iter()
                .zip(&p.targets)
                .find(|(r, _)| r.when.is_none());
            let Some((rule, Ok(t))) = jumps else { continue };
            if *t == Target::Inst(this) || targeted.iter().any(|&x| plan.within(x, this)) {
                continue;
            }
            let (line, _) = line_col(text, rule.at.0.start);
            push(
                Diagnostic::new(
                    "unreachable",
                    format!("`{}` can never run", plan.insts[this].path),
                    plan.insts[this].item.at(),
                    "unreachable",
                )
                .with_help(format!(
                    "`{}` always goes to `{}` (the rule at line {line}) and no rule goes here",
                    p.path,
                    match t {
                        Target::End => "end".to_owned(),
                        Target::Abort => "abort".to_owned(),
                        Target::Inst(x) => plan.insts[*x].path.clone(),
                    }
                )),
            );
        }
    }
}

/// Items (at any depth) with the given id, by where their id is written.
fn same_id(items: &[Item], id: &str) -> Vec<Span> {
    let mut out = Vec::new();
    for i in items {
        if i.id() == id {
            out.push(i.at());
        }
        if let Item::Group(g) = i {
            out.extend(same_id(&g.subtasks, id));
        }
        if let Item::Parallel(p) = i {
            for b in &p.parallel.branches {
                out.extend(same_id(b, id));
            }
        }
        // A recovery inside the recovery runs in its place too.
        if let Some(r) = i.recover() {
            out.extend(same_id(&r.with, id));
        }
    }
    out
}

/// The outputs a rule's condition reads, with where each is written.
pub fn outputs_read(r: &Rule) -> Vec<(&str, Span)> {
    r.when.as_ref().map_or_else(Vec::new, |c| {
        c.outputs()
            .into_iter()
            .map(|o| (o.output.as_str(), o.at.0))
            .collect()
    })
}

fn list(paths: &[String]) -> String {
    let shown: Vec<String> = paths.iter().take(4).map(|p| format!("`{p}`")).collect();
    if paths.len() > 4 {
        format!("{}, ...", shown.join(", "))
    } else {
        shown.join(", ")
    }
}
