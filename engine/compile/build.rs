//! The builder: from the task file's plan of instances to nodes and edges. Each subtask
//! instance becomes a stage; groups, any-order selections, recoveries and parallel regions
//! become junctions, forks and joins with the guards that choose between them.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use petgraph::graph::{DiGraph, NodeIndex};

use super::error::CompileError;
use super::graph::{
    Arm, Branch, Cluster, Edge, Finish, Junction, Node, Region, RobotModel, TaskGraph,
};
use super::guard::{self, Guard, OnOutcome, Outcome, Retry};
use super::stage::{Confirmation, FaultHandling, Stage};
use crate::spec::flow::{Plan, Target};
use crate::spec::{
    BOTH, End, EndMotion, Faults, FinalPolicy, Group, Item, Order, Policy, Select, Settings,
    Subtask, TaskFile,
};

/// A branch's name: the arms its subtasks use, in order of first use, joined by `+`.
fn branch_name(plan: &Plan<'_>, list: &[usize]) -> String {
    fn walk(item: &Item, out: &mut Vec<String>) {
        if let Item::Subtask(s) = item {
            if !out.contains(&s.arm) {
                out.push(s.arm.clone());
            }
        }
        for c in item.children() {
            walk(c, out);
        }
        if let Some(r) = item.recover() {
            r.with.iter().for_each(|c| walk(c, out));
        }
    }
    let mut arms = Vec::new();
    for &i in list {
        walk(plan.insts[i].item, &mut arms);
    }
    arms.join("+")
}

/// Compiles a checked task file into a validated graph.
pub fn compile(task: &TaskFile) -> Result<TaskGraph, CompileError> {
    let plan = Plan::new(&task.subtasks);
    let robot = robot_model(task);
    // Room for a node per instance and an edge per instance and per rule, as most files need:
    // a large file's graph then does not grow by doubling (each growth holds both copies).
    let edges: usize = plan.insts.iter().map(|i| 1 + i.item.next().len()).sum();
    let stages = plan
        .insts
        .iter()
        .filter(|i| matches!(i.item, Item::Subtask(_)))
        .count();
    let mut b = Builder {
        task,
        plan: &plan,
        robot: &robot,
        graph: DiGraph::with_capacity(plan.insts.len() + 3, edges + 2),
        stages: Vec::with_capacity(stages),
        by_id: HashMap::with_capacity(stages),
        node: vec![None; plan.insts.len()],
        junctions: HashMap::new(),
        clusters: Vec::new(),
        selects: Vec::new(),
        abort: None,
        end: NodeIndex::end(),
        in_recovery: false,
        regions: Vec::new(),
        region_of: HashMap::new(),
        branch: None,
    };
    let start = b.graph.add_node(Node::Start);
    let roots = plan.roots.clone();
    for &r in &roots {
        b.nodes(r);
    }
    b.end = b.graph.add_node(Node::End);
    let entry = b.entry(roots[0]);
    b.graph.add_edge(
        start,
        entry,
        Edge {
            guard: Arc::new(guard::Always),
            priority: 0,
        },
    );
    let end = b.end;
    b.wire(&roots, (end, false), &[]);
    b.finish_selects();
    let Builder {
        graph,
        stages,
        by_id,
        clusters,
        regions,
        ..
    } = b;
    let mut g = TaskGraph {
        task: task.task.clone(),
        robot,
        graph,
        start,
        end,
        stages,
        by_id,
        clusters,
        regions,
        finish: match &task.end {
            None | Some(End::Motion(EndMotion::Home)) => Finish::Home,
            Some(End::Motion(EndMotion::Stay)) => Finish::Stay,
            Some(End::Pose(p)) => Finish::Pose(p.pose.iter().map(|&v| v as f32).collect()),
        },
    };
    g.note_outputs();
    g.validate()?;
    Ok(g)
}

/// A way into a recovery: the outcomes it handles and its junction.
#[derive(Debug, Clone)]
struct Handler {
    on: Vec<Outcome>,
    to: NodeIndex,
}

/// The junctions an instance needs, by role.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Role {
    /// An any-order group's entry and its selection.
    Entry,
    Select,
    /// The end of an any-order member.
    MemberEnd,
    /// A group's exit, where its `next` rules are tried.
    Exit,
    /// Where the outcomes a recovery handles arrive.
    Failed,
    /// Where a failed recovery arrives.
    RecoveryFailed,
}

struct Builder<'t, 'p> {
    task: &'t TaskFile,
    plan: &'p Plan<'t>,
    robot: &'p RobotModel,
    graph: DiGraph<Node, Edge>,
    stages: Vec<NodeIndex>,
    by_id: HashMap<String, NodeIndex>,
    /// The stage node of each subtask instance.
    node: Vec<Option<NodeIndex>>,
    junctions: HashMap<(usize, Role), NodeIndex>,
    clusters: Vec<Cluster>,
    /// Any-order groups whose selection edges are added last (their bound needs every other).
    /// Each: the selection junction, the members, where the group goes when they are done,
    /// and the entry node of each member.
    selects: Vec<(NodeIndex, Arc<guard::Members>, NodeIndex, Vec<NodeIndex>)>,
    abort: Option<NodeIndex>,
    end: NodeIndex,
    /// Wiring a recovery's items: a `skip` there counts as the recovery failing.
    in_recovery: bool,
    regions: Vec<Region>,
    /// The region of each parallel instance.
    region_of: HashMap<usize, usize>,
    /// The branch whose stages are being added.
    branch: Option<String>,
}

impl Builder<'_, '_> {
    /// Adds the nodes of instance `i` (and inside it) in execution order.
    fn nodes(&mut self, i: usize) {
        let inst = &self.plan.insts[i];
        let first = self.graph.node_count();
        match inst.item {
            Item::Subtask(sub) => {
                let stage = self.stage(i, sub);
                let n = self.graph.add_node(Node::Stage(Box::new(stage)));
                self.by_id.insert(inst.path.clone(), n);
                self.stages.push(n);
                self.node[i] = Some(n);
            }
            Item::Group(g) => {
                if g.order == Order::Any {
                    self.junction(i, Role::Entry, "entry");
                    self.junction(i, Role::Select, "select");
                }
                for c in inst.children.clone() {
                    self.nodes(c);
                    if g.order == Order::Any {
                        self.junction(c, Role::MemberEnd, "done");
                    }
                }
                if !g.next.is_empty() {
                    self.junction(i, Role::Exit, "exit");
                }
            }
            Item::Parallel(p) => {
                let r = self.regions.len();
                let fork = self.graph.add_node(Node::Fork(r));
                let mut branches = Vec::new();
                for list in inst.branches.clone() {
                    let name = branch_name(self.plan, &list);
                    let outer = self.branch.replace(name.clone());
                    let from = self.stages.len();
                    for &c in &list {
                        self.nodes(c);
                    }
                    self.branch = outer;
                    let stages = self.stages[from..].to_vec();
                    let mut dims: Vec<usize> = stages
                        .iter()
                        .flat_map(|&n| match &self.graph[n] {
                            Node::Stage(s) => s.dims.clone(),
                            _ => Vec::new(),
                        })
                        .collect();
                    dims.sort_unstable();
                    dims.dedup();
                    branches.push(Branch {
                        name,
                        entry: NodeIndex::end(),
                        dims,
                        stages,
                    });
                }
                let join = self.graph.add_node(Node::Join(r));
                let n = branches.len();
                self.regions.push(Region {
                    id: inst.path.clone(),
                    fork,
                    join,
                    branches,
                    needed: p.parallel.join.needed(n),
                    join_rule: p.parallel.join,
                    on_failure: p.parallel.on_failure,
                });
                self.region_of.insert(i, r);
                self.clusters.push(Cluster {
                    path: inst.path.clone(),
                    label: format!(
                        "{} (parallel, join {})",
                        inst.path,
                        p.parallel.join.describe()
                    ),
                    recovery: false,
                    nodes: (first..self.graph.node_count())
                        .map(NodeIndex::new)
                        .collect(),
                });
            }
        }
        if inst.item.recover().is_some() {
            self.junction(i, Role::Failed, "failed");
            let rec_first = self.graph.node_count();
            for c in inst.recovery.clone() {
                self.nodes(c);
            }
            self.junction(i, Role::RecoveryFailed, "recovery failed");
            self.clusters.push(Cluster {
                path: format!("{}/recover", inst.path),
                label: format!("recover {}", inst.path),
                recovery: true,
                nodes: (rec_first..self.graph.node_count())
                    .map(NodeIndex::new)
                    .collect(),
            });
        }
        if let Item::Group(g) = inst.item {
            let label = match (g.order, g.select) {
                (Order::Any, Select::State) => format!("{} (any order, by state)", inst.path),
                (Order::Any, Select::Listed) => format!("{} (any order)", inst.path),
                _ => inst.path.clone(),
            };
            self.clusters.push(Cluster {
                path: inst.path.clone(),
                label,
                recovery: false,
                nodes: (first..self.graph.node_count())
                    .map(NodeIndex::new)
                    .collect(),
            });
        }
    }

    fn junction(&mut self, i: usize, role: Role, what: &str) -> NodeIndex {
        let n = self.graph.add_node(Node::Junction(Junction {
            id: format!("{}:{what}", self.plan.insts[i].path),
        }));
        self.junctions.insert((i, role), n);
        n
    }

    fn j(&self, i: usize, role: Role) -> NodeIndex {
        self.junctions[&(i, role)]
    }

    /// The node a run enters instance `i` at.
    fn entry(&self, i: usize) -> NodeIndex {
        let inst = &self.plan.insts[i];
        match inst.item {
            Item::Subtask(_) => self.node[i].expect("every subtask instance has a node"),
            Item::Group(g) if g.order == Order::Any => self.j(i, Role::Entry),
            Item::Group(_) => self.entry(inst.children[0]),
            Item::Parallel(_) => self.regions[self.region_of[&i]].fork,
        }
    }

    fn target(&mut self, t: Target) -> NodeIndex {
        match t {
            Target::End => self.end,
            // Created when first needed, after the end, so that files without an `abort` target
            // keep the graph they always had.
            Target::Abort => *self
                .abort
                .get_or_insert_with(|| self.graph.add_node(Node::Abort)),
            Target::Inst(i) => self.entry(i),
        }
    }

    fn edge(&mut self, from: NodeIndex, to: NodeIndex, guard: Arc<dyn Guard>, priority: i32) {
        self.graph.add_edge(from, to, Edge { guard, priority });
    }

    /// The groups enclosing instance `i`, innermost first (a recovery's items are inside their
    /// main part's groups).
    fn groups(&self, i: usize) -> Vec<&Group> {
        let mut out = Vec::new();
        let mut at = self.plan.insts[i].parent;
        while let Some(x) = at {
            if let Item::Group(g) = self.plan.insts[x].item {
                out.push(g);
            }
            at = self.plan.insts[x].parent;
        }
        out
    }

    /// The stage of subtask instance `i`, its settings resolved: the subtask's own, else the
    /// innermost group's `defaults`, outwards, else the task's.
    fn stage(&self, i: usize, sub: &Subtask) -> Stage {
        let d = &self.task.defaults;
        let groups = self.groups(i);
        // The stage's own settings, then its groups' `defaults`, innermost first; the task's
        // `defaults` last.
        let layers: Vec<&Settings> = std::iter::once(&*sub.settings)
            .chain(groups.iter().filter_map(|g| g.defaults.as_deref()))
            .collect();
        macro_rules! first {
            ($f:ident) => {
                layers.iter().find_map(|s| s.$f.clone())
            };
        }
        macro_rules! pick {
            ($f:ident, $default:expr) => {
                first!($f).unwrap_or($default)
            };
        }
        let faults = layers[1..]
            .iter()
            .filter_map(|s| s.faults)
            .fold(sub.settings.faults.unwrap_or_default(), Faults::or)
            .or(d.faults);
        let inst = &self.plan.insts[i];
        let head = first!(head).or_else(|| d.head.clone());
        let detector = first!(detector).or_else(|| d.detector.clone());
        Stage {
            id: inst.path.clone(),
            subtask: sub.id.clone(),
            index: self.stages.len(),
            prompt: sub.prompt.clone(),
            arm: sub.arm.clone(),
            dims: arm_dims(self.robot, &sub.arm),
            threshold: pick!(threshold, d.threshold),
            debounce: pick!(debounce, d.debounce),
            hold: first!(hold).or(d.hold).unwrap_or_default(),
            min_stage_time: Duration::from_secs_f64(pick!(min_stage_time_s, d.min_stage_time_s)),
            timeout: Duration::from_secs_f64(pick!(timeout_s, d.timeout_s)),
            actions_per_chunk: pick!(actions_per_chunk, d.actions_per_chunk) as usize,
            inference: pick!(inference, d.inference),
            faults: FaultHandling::resolve(faults),
            head,
            detector,
            on_timeout: pick!(on_timeout, d.on_timeout),
            on_failure: pick!(on_failure, d.on_failure),
            outputs: sub.outputs.clone(),
            recovers: inst.recovery_of.map(|m| self.plan.insts[m].path.clone()),
            branch: self.branch.clone(),
            evidence: match first!(gate).or_else(|| d.gate.clone()) {
                Some(crate::spec::GateSpec::Evidence(e)) => Some(Box::new(e)),
                _ => None,
            },
            confirm: Confirmation::resolve(
                first!(confirm).or(d.confirm),
                first!(confirm_timeout_s).or(d.confirm_timeout_s),
                first!(if_no_operator).or(d.if_no_operator),
            ),
            budget: first!(completion)
                .or(d.completion)
                .map(|c| Duration::from_secs_f64(c.budget_s)),
        }
    }

    /// Adds the edges of a list of instances run in order; `cont` is where the last one goes
    /// on completion (and whether that is a further attempt there), `handlers` the enclosing
    /// recoveries, innermost first.
    fn wire(&mut self, list: &[usize], cont: (NodeIndex, bool), handlers: &[Handler]) {
        for (k, &i) in list.iter().enumerate() {
            let next = match list.get(k + 1) {
                Some(&n) => (self.entry(n), false),
                None => cont,
            };
            self.wire_one(i, next, handlers);
        }
    }

    fn wire_one(&mut self, i: usize, cont: (NodeIndex, bool), handlers: &[Handler]) {
        let inst = &self.plan.insts[i];
        let item = inst.item;
        let recover = item.recover().map(|r| Handler {
            on: r.on.iter().map(|&o| Outcome::from_name(o)).collect(),
            to: self.j(i, Role::Failed),
        });
        match item {
            Item::Subtask(_) => {
                let n = self.node[i].expect("a stage node");
                self.rules(i, n);
                let on_completion: Arc<dyn Guard> = if cont.1 {
                    Arc::new(guard::Recovered)
                } else {
                    Arc::new(OnOutcome(Outcome::Completed))
                };
                self.edge(n, cont.0, on_completion, 0);
                let (on_timeout, on_failure) = match &self.graph[n] {
                    Node::Stage(s) => (s.on_timeout, s.on_failure),
                    _ => unreachable!("a stage node"),
                };
                let mut handled = Vec::new();
                for (outcome, policy, base) in [
                    (Outcome::TimedOut, on_timeout, 10),
                    (Outcome::Failed, on_failure, 20),
                ] {
                    let then = match policy {
                        Policy::Final(p) => p,
                        Policy::Retry(r) => {
                            self.edge(
                                n,
                                n,
                                Arc::new(Retry {
                                    on: outcome,
                                    max: r.retry,
                                }),
                                base,
                            );
                            r.then
                        }
                    };
                    if let Some(h) = recover.as_ref().filter(|h| h.on.contains(&outcome)) {
                        self.edge(n, h.to, Arc::new(guard::OnAny(vec![outcome])), base + 1);
                        handled.push(outcome);
                    } else if then == FinalPolicy::Skip && !self.in_recovery {
                        self.edge(n, cont.0, Arc::new(OnOutcome(outcome)), base + 2);
                        handled.push(outcome);
                    }
                }
                self.handlers(n, handlers, &handled, 30);
                if let Some(h) = recover {
                    // Retries used up: the policy the recovery stood in for, then outwards.
                    let mut handled = Vec::new();
                    for (outcome, policy) in [
                        (Outcome::TimedOut, on_timeout),
                        (Outcome::Failed, on_failure),
                    ] {
                        let skip = match policy {
                            Policy::Final(p) => p == FinalPolicy::Skip,
                            Policy::Retry(r) => r.then == FinalPolicy::Skip,
                        };
                        if h.on.contains(&outcome) && skip {
                            self.edge(h.to, cont.0, Arc::new(OnOutcome(outcome)), 10);
                            handled.push(outcome);
                        }
                    }
                    self.recovery(i, n, &h, handlers, &handled, on_failure, Some(cont.0));
                }
            }
            Item::Group(g) => {
                let exit = if g.next.is_empty() {
                    cont
                } else {
                    (self.j(i, Role::Exit), false)
                };
                let mut inner: Vec<Handler> = recover.iter().cloned().collect();
                inner.extend(handlers.iter().cloned());
                let children = inst.children.clone();
                if g.order == Order::Any {
                    let (entry, select) = (self.j(i, Role::Entry), self.j(i, Role::Select));
                    self.edge(entry, select, Arc::new(guard::Pass), 0);
                    let members = Arc::new(guard::Members {
                        group: inst.path.clone(),
                        entry,
                        members: children
                            .iter()
                            .map(|&c| {
                                (
                                    self.plan.insts[c].item.id().to_owned(),
                                    self.j(c, Role::MemberEnd),
                                )
                            })
                            .collect(),
                        names: children
                            .iter()
                            .map(|&c| {
                                let p = &self.plan.insts[c].path;
                                p.rsplit('/').next().unwrap_or(p).to_owned()
                            })
                            .collect(),
                        by_state: g.select == Select::State,
                    });
                    for &c in &children {
                        let end = self.j(c, Role::MemberEnd);
                        self.wire(&[c], (end, false), &inner);
                        self.edge(end, select, Arc::new(guard::Pass), 0);
                    }
                    let entries = children.iter().map(|&c| self.entry(c)).collect();
                    self.selects.push((select, members, exit.0, entries));
                } else {
                    self.wire(&children, exit, &inner);
                }
                if !g.next.is_empty() {
                    let x = self.j(i, Role::Exit);
                    self.rules(i, x);
                    self.edge(x, cont.0, Arc::new(guard::Pass), 100);
                }
                if let Some(h) = recover {
                    self.recovery(i, self.entry(i), &h, handlers, &[], Policy::default(), None);
                }
            }
            Item::Parallel(_) => {
                let r = self.region_of[&i];
                let (fork, join) = (self.regions[r].fork, self.regions[r].join);
                for (b, list) in inst.branches.clone().into_iter().enumerate() {
                    let entry = self.entry(list[0]);
                    self.regions[r].branches[b].entry = entry;
                    let name = self.regions[r].branches[b].name.clone();
                    self.edge(fork, entry, Arc::new(guard::Fork { branch: name }), 0);
                    // A branch's failures stay in it: an enclosing recovery is for the
                    // region as a whole, which fails at its join.
                    self.wire(&list, (join, false), &[]);
                }
                self.edge(join, cont.0, Arc::new(OnOutcome(Outcome::Completed)), 0);
                self.handlers(join, handlers, &[], 30);
            }
        }
    }

    /// Edges to the enclosing recoveries for the outcomes not handled yet.
    fn handlers(&mut self, from: NodeIndex, handlers: &[Handler], handled: &[Outcome], base: i32) {
        let mut handled = handled.to_vec();
        for (k, h) in handlers.iter().enumerate() {
            let on: Vec<Outcome> =
                h.on.iter()
                    .copied()
                    .filter(|o| !handled.contains(o))
                    .collect();
            if on.is_empty() {
                continue;
            }
            handled.extend(&on);
            self.edge(from, h.to, Arc::new(guard::OnAny(on)), base + k as i32);
        }
    }

    /// The recovery of instance `i`: from its `failed` junction into the recovery (bounded),
    /// otherwise on outwards; the recovery's items return to `main` when they complete, and a
    /// recovery that fails fails the main part (skipping to `cont` when its `on_failure` says
    /// skip and it has one: a stage's continuation).
    #[allow(clippy::too_many_arguments)]
    fn recovery(
        &mut self,
        i: usize,
        main: NodeIndex,
        h: &Handler,
        handlers: &[Handler],
        handled: &[Outcome],
        on_failure: Policy,
        cont: Option<NodeIndex>,
    ) {
        let inst = &self.plan.insts[i];
        let rec = inst.item.recover().expect("an instance with a recovery");
        let list = inst.recovery.clone();
        let into = self.entry(list[0]);
        self.edge(
            h.to,
            into,
            Arc::new(guard::Recover {
                name: format!("{}.recover", inst.path),
                on: h.on.clone(),
                max: rec.retries,
            }),
            0,
        );
        self.handlers(h.to, handlers, handled, 30);
        let failed = self.j(i, Role::RecoveryFailed);
        let again = matches!(inst.item, Item::Subtask(_));
        let outer = std::mem::replace(&mut self.in_recovery, true);
        self.wire(
            &list,
            (main, again),
            &[Handler {
                on: vec![Outcome::TimedOut, Outcome::Failed],
                to: failed,
            }],
        );
        self.in_recovery = outer;
        // A failed recovery fails the main part: its `on_failure` skip, else outwards.
        let skip = match on_failure {
            Policy::Final(p) => p == FinalPolicy::Skip,
            Policy::Retry(r) => r.then == FinalPolicy::Skip,
        };
        match (skip, cont) {
            (true, Some(c)) => self.edge(failed, c, Arc::new(guard::Pass), 0),
            _ => {
                if let Some(h) = handlers.iter().find(|h| h.on.contains(&Outcome::Failed)) {
                    self.edge(failed, h.to, Arc::new(guard::Pass), 0);
                }
            }
        }
    }

    /// The `next` rules of instance `i`, as edges from `from` tried before everything else.
    fn rules(&mut self, i: usize, from: NodeIndex) {
        let inst = &self.plan.insts[i];
        let path = inst.path.clone();
        let rules: Vec<(crate::spec::Rule, Target)> = inst
            .item
            .next()
            .iter()
            .cloned()
            .zip(
                inst.targets
                    .iter()
                    .map(|t| t.clone().expect("targets resolved at load")),
            )
            .collect();
        for (k, (r, t)) in rules.into_iter().enumerate() {
            let to = self.target(t);
            self.edge(
                from,
                to,
                Arc::new(guard::Rule {
                    name: format!("{path}.next[{k}]"),
                    when: r.when,
                    max: r.max,
                    goto: r.goto,
                    confirm: Confirmation::resolve(
                        r.confirm,
                        r.confirm_timeout_s,
                        r.if_no_operator,
                    ),
                }),
                -1000 + k as i32,
            );
        }
    }

    /// Adds the selection edges of every any-order group, bounded by how often a group can be
    /// entered: once, plus once per time any bounded edge is taken.
    fn finish_selects(&mut self) {
        let reentries: u32 = self
            .graph
            .edge_weights()
            .filter_map(|e| e.guard.bound())
            .fold(1u32, |a, b| a.saturating_add(b));
        for (select, members, exit, entries) in std::mem::take(&mut self.selects) {
            for (k, entry) in entries.into_iter().enumerate() {
                self.edge(
                    select,
                    entry,
                    Arc::new(guard::Select {
                        members: members.clone(),
                        k,
                        max: reentries,
                    }),
                    k as i32,
                );
            }
            self.edge(
                select,
                exit,
                Arc::new(guard::AllDone(members.clone())),
                1000,
            );
        }
    }
}

fn robot_model(task: &TaskFile) -> RobotModel {
    let r = &task.robot;
    RobotModel {
        name: r.name.clone(),
        dof: r.dof as usize,
        arms: r
            .arms
            .iter()
            .map(|(name, a)| Arm {
                name: name.clone(),
                joints: a.joints.iter().map(|&j| j as usize).collect(),
                gripper: a.gripper.map(|g| g as usize),
                limits: a
                    .limits
                    .iter()
                    .map(|[l, h]| [*l as f32, *h as f32])
                    .collect(),
                max_step: a.max_step.or(r.max_step).map(|m| m as f32),
            })
            .collect(),
        home: r.home.iter().map(|&v| v as f32).collect(),
        state_names: r.state.clone(),
        step_from: r.step_from.unwrap_or_default(),
    }
}

fn arm_dims(robot: &RobotModel, arm: &str) -> Vec<usize> {
    let mut dims: Vec<usize> = robot
        .arms
        .iter()
        .filter(|a| arm == BOTH || a.name == arm)
        .flat_map(|a| a.joints.iter().copied())
        .collect();
    dims.sort_unstable();
    dims
}
