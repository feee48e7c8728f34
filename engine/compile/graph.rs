//! The compiled graph: its nodes, edges, regions and clusters, the robot model, and
//! what the executor and the renderers ask of it (stages by id, edges in the order they are
//! tried, the next node for an ended stage, names), and [`TaskGraph::validate`].

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use petgraph::Direction;
use petgraph::graph::{DiGraph, EdgeIndex, NodeIndex};
use petgraph::visit::{Dfs, EdgeRef, Reversed};

use super::error::CompileError;
use super::guard::{self, Guard, GuardContext};
use super::stage::Stage;

#[derive(Debug, Clone)]
pub enum Node {
    Start,
    Stage(Box<Stage>),
    /// A point the run passes through without running anything (a group's entry, exit or
    /// selection, a recovery's way in): its edges are tried at once, on the context of the
    /// stage that ended last.
    Junction(Junction),
    End,
    /// Reached by a `goto: abort` rule: the run ends aborted.
    Abort,
    /// A parallel region starts here: every branch at once ([`TaskGraph::regions`]).
    Fork(usize),
    /// Where a region's branches end; its edges are tried once the region is done, on the
    /// region's outcome.
    Join(usize),
}

/// A parallel region: its fork and join nodes and its branches.
#[derive(Debug, Clone, PartialEq)]
pub struct Region {
    /// The region's path (`parallel`, `pack/parallel`).
    pub id: String,
    pub fork: NodeIndex,
    pub join: NodeIndex,
    pub branches: Vec<Branch>,
    /// Branches that must complete for the region to succeed.
    pub needed: usize,
    pub join_rule: crate::spec::Join,
    pub on_failure: crate::spec::BranchFailure,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Branch {
    /// Named after the arms its stages use, in order of first use: `left`, `right+wrist`.
    pub name: String,
    pub entry: NodeIndex,
    /// The action dimensions its stages own, ascending: no other branch's stages touch them.
    pub dims: Vec<usize>,
    /// Its stages, in order.
    pub stages: Vec<NodeIndex>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Junction {
    /// `sweets:select`: the instance path and the junction's role.
    pub id: String,
}

/// A decision consulted when choosing an edge.
#[derive(Debug, Clone, PartialEq)]
pub struct Consulted {
    pub explained: guard::Explained,
    pub held: bool,
    /// Held, but its bound was used up.
    pub exhausted: bool,
    /// Where it leads, when taken.
    pub to: Option<String>,
}

/// A group or a recovery, for drawing: the nodes inside it.
#[derive(Debug, Clone, PartialEq)]
pub struct Cluster {
    pub path: String,
    pub label: String,
    pub recovery: bool,
    pub nodes: Vec<NodeIndex>,
}

#[derive(Debug, Clone)]
pub struct Edge {
    pub guard: Arc<dyn Guard>,
    /// Lower fires first.
    pub priority: i32,
}

/// An arm of the robot model, with limits as `f32` like the actions it bounds.
#[derive(Debug, Clone, PartialEq)]
pub struct Arm {
    pub name: String,
    pub joints: Vec<usize>,
    pub gripper: Option<usize>,
    pub limits: Vec<[f32; 2]>,
    /// Largest change per control step of each joint, if limited.
    pub max_step: Option<f32>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct RobotModel {
    pub name: Option<String>,
    pub dof: usize,
    pub arms: Vec<Arm>,
    pub home: Vec<f32>,
    /// The names of the state values it reports (`robot.state`), if the file gives them.
    pub state_names: Vec<String>,
    /// Where the safety rules measure from (`robot.step_from`).
    pub step_from: crate::spec::StepFrom,
}

/// What the robot does after the task's last stage (`end:`), in place of that stage's home.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum Finish {
    /// It goes home, as after every stage.
    #[default]
    Home,
    /// It stops where the last stage left it.
    Stay,
    /// It goes to this pose, as it goes home.
    Pose(Vec<f32>),
}

#[derive(Debug, Clone)]
pub struct TaskGraph {
    pub task: String,
    pub robot: RobotModel,
    pub graph: DiGraph<Node, Edge>,
    pub start: NodeIndex,
    pub end: NodeIndex,
    /// Stage nodes in execution order (a recovery's after its main part).
    pub stages: Vec<NodeIndex>,
    pub(super) by_id: HashMap<String, NodeIndex>,
    /// Groups and recoveries, innermost first.
    pub clusters: Vec<Cluster>,
    /// Parallel regions, by the index in their `Fork`/`Join` nodes.
    pub regions: Vec<Region>,
    /// What the robot does after the last stage: the motion of the walk's last `leave`.
    pub finish: Finish,
}

impl TaskGraph {
    pub fn stage(&self, n: NodeIndex) -> Option<&Stage> {
        match &self.graph[n] {
            Node::Stage(s) => Some(s),
            _ => None,
        }
    }

    pub fn node_by_id(&self, id: &str) -> Option<NodeIndex> {
        self.by_id.get(id).copied()
    }

    /// The task's own stages: all but those of recoveries (which a run may never need).
    pub fn main_stages(&self) -> usize {
        self.stage_list().filter(|s| s.recovers.is_none()).count()
    }

    /// The stages in execution order.
    pub fn stage_list(&self) -> impl Iterator<Item = &Stage> {
        self.stages.iter().filter_map(|&n| self.stage(n))
    }

    /// Makes every stage complete on a time budget (`--completion budget[=S]`): `S` for all,
    /// or with `None` each stage's own `completion.budget_s`, else its timeout.
    pub fn complete_on_budget(&mut self, all: Option<Duration>) {
        for &n in &self.stages {
            if let Node::Stage(s) = &mut self.graph[n] {
                s.budget = Some(all.or(s.budget).unwrap_or(s.timeout));
            }
        }
    }

    /// The context a run's first decision reads when the task starts with a junction (an
    /// any-order group): a stage named `start`, no reply yet.
    pub fn origin(&self) -> Stage {
        let first = self.stage_list().next().expect("a task has a stage");
        Stage {
            id: "start".into(),
            subtask: "start".into(),
            index: 0,
            prompt: String::new(),
            arm: String::new(),
            dims: Vec::new(),
            outputs: Vec::new(),
            recovers: None,
            budget: None,
            ..first.clone()
        }
    }

    /// The context the decisions after a parallel region read: a stage named after the
    /// region, no reply.
    pub fn region_stage(&self, r: usize) -> Stage {
        Stage {
            id: self.regions[r].id.clone(),
            subtask: self.regions[r].id.clone(),
            ..self.origin()
        }
    }

    /// The region whose branch holds stage node `n`.
    pub fn region_of(&self, n: NodeIndex) -> Option<usize> {
        self.regions
            .iter()
            .position(|r| r.branches.iter().any(|b| b.stages.contains(&n)))
    }

    /// The first stage: the target of the start's only edge.
    pub fn entry(&self) -> NodeIndex {
        self.graph
            .edges_directed(self.start, Direction::Outgoing)
            .next()
            .map(|e| e.target())
            .expect("validated graphs have a start edge")
    }

    /// Edges leaving `n`, in the order they are tried.
    pub fn edges_in_order(&self, n: NodeIndex) -> Vec<(EdgeIndex, NodeIndex, &Edge)> {
        let mut edges: Vec<_> = self
            .graph
            .edges_directed(n, Direction::Outgoing)
            .map(|e| (e.id(), e.target(), e.weight()))
            .collect();
        // petgraph lists edges newest first; sort by priority, then insertion order.
        edges.sort_by_key(|(id, _, e)| (e.priority, id.index()));
        edges
    }

    /// The edge to follow after a stage ended, if any fires. `taken` counts how often each
    /// edge was taken so far in the run: a bounded edge whose bound is used up does not fire.
    pub fn next(
        &self,
        n: NodeIndex,
        ctx: &GuardContext<'_>,
        taken: &dyn Fn(EdgeIndex) -> u32,
    ) -> Option<(EdgeIndex, NodeIndex, &Edge)> {
        self.edges_in_order(n)
            .into_iter()
            .find(|(id, _, e)| e.guard.bound().is_none_or(|b| taken(*id) < b) && e.guard.fires(ctx))
    }

    /// Like [`TaskGraph::next`], and also every decision it consulted on the way (the edges
    /// whose guards [explain](Guard::explain) themselves), for the trace.
    pub fn next_explained(
        &self,
        n: NodeIndex,
        ctx: &GuardContext<'_>,
        taken: &dyn Fn(EdgeIndex) -> u32,
    ) -> (Option<(EdgeIndex, NodeIndex, &Edge)>, Vec<Consulted>) {
        let mut consulted = Vec::new();
        for (id, to, e) in self.edges_in_order(n) {
            let held = e.guard.fires(ctx);
            let exhausted = e.guard.bound().is_some_and(|b| taken(id) >= b);
            let fired = held && !exhausted;
            if let Some(x) = e.guard.explain(ctx, fired) {
                consulted.push(Consulted {
                    explained: x,
                    held,
                    exhausted: held && exhausted,
                    to: fired.then(|| self.name(to)),
                });
            }
            if fired {
                return (Some((id, to, e)), consulted);
            }
        }
        (None, consulted)
    }

    /// Adds a conditional edge between two stages (or to the end with `to = "end"`), then
    /// re-validates the graph.
    pub fn add_edge(
        &mut self,
        from: &str,
        to: &str,
        guard: Arc<dyn Guard>,
        priority: i32,
    ) -> Result<(), CompileError> {
        let a = self
            .node_by_id(from)
            .ok_or_else(|| CompileError::UnknownStage(from.into()))?;
        let b = if to == "end" {
            self.end
        } else {
            self.node_by_id(to)
                .ok_or_else(|| CompileError::UnknownStage(to.into()))?
        };
        let e = self.graph.add_edge(a, b, Edge { guard, priority });
        if let Err(err) = self.validate() {
            self.graph.remove_edge(e);
            return Err(err);
        }
        Ok(())
    }

    pub fn name(&self, n: NodeIndex) -> String {
        match &self.graph[n] {
            Node::Start => "start".into(),
            Node::End => "end".into(),
            Node::Abort => "abort".into(),
            Node::Fork(r) => format!("{}:fork", self.regions[*r].id),
            Node::Join(r) => format!("{}:join", self.regions[*r].id),
            Node::Junction(j) => j.id.clone(),
            Node::Stage(s) => s.id.clone(),
        }
    }

    /// Adds to each stage's `outputs` the names read by the decisions right after it: the
    /// guards of its edges and of the junctions it reaches without running another stage.
    pub(super) fn note_outputs(&mut self) {
        for &n in &self.stages.clone() {
            let mut names: Vec<String> = Vec::new();
            let mut seen = vec![n];
            let mut todo = vec![n];
            while let Some(m) = todo.pop() {
                for e in self.graph.edges_directed(m, Direction::Outgoing) {
                    names.extend(e.weight().guard.reads());
                    let t = e.target();
                    if matches!(self.graph[t], Node::Junction(_)) && !seen.contains(&t) {
                        seen.push(t);
                        todo.push(t);
                    }
                }
            }
            if let Node::Stage(s) = &mut self.graph[n] {
                for name in names {
                    if !s.outputs.contains(&name) {
                        s.outputs.push(name);
                    }
                }
            }
        }
    }

    /// Checks reachability and that every cycle is bounded.
    pub fn validate(&self) -> Result<(), CompileError> {
        let starts = self
            .graph
            .edges_directed(self.start, Direction::Outgoing)
            .count();
        if starts != 1 {
            return Err(CompileError::BadStart(starts));
        }
        let mut seen = vec![false; self.graph.node_count()];
        let mut dfs = Dfs::new(&self.graph, self.start);
        while let Some(n) = dfs.next(&self.graph) {
            seen[n.index()] = true;
        }
        if let Some(&n) = self.stages.iter().find(|n| !seen[n.index()]) {
            return Err(CompileError::Unreachable(self.name(n)));
        }
        let reversed = Reversed(&self.graph);
        let mut back = vec![false; self.graph.node_count()];
        let mut dfs = Dfs::new(reversed, self.end);
        while let Some(n) = dfs.next(reversed) {
            back[n.index()] = true;
        }
        if let Some(&n) = self.stages.iter().find(|n| !back[n.index()]) {
            return Err(CompileError::NoWayOut(self.name(n)));
        }
        // Every cycle must contain a bounded edge, i.e. the unbounded edges form a DAG. The
        // executor takes a bounded edge at most `bound` times per run, so every run ends.
        let mut unbounded: DiGraph<(), EdgeIndex> =
            DiGraph::with_capacity(self.graph.node_count(), self.graph.edge_count());
        for _ in self.graph.node_indices() {
            unbounded.add_node(());
        }
        for e in self.graph.edge_references() {
            if e.weight().guard.bound().is_none() {
                unbounded.add_edge(e.source(), e.target(), e.id());
            }
        }
        // Kosaraju: iterative, so a graph of any size is searched without deep recursion.
        for scc in petgraph::algo::kosaraju_scc(&unbounded) {
            let self_loop = scc.len() == 1 && unbounded.contains_edge(scc[0], scc[0]);
            if scc.len() > 1 || self_loop {
                let mut names: Vec<String> = scc.iter().map(|&m| self.name(m)).collect();
                names.sort();
                let label = unbounded
                    .edges(scc[0])
                    .find(|e| scc.contains(&e.target()))
                    .map(|e| self.graph[*e.weight()].guard.label())
                    .unwrap_or_default();
                return Err(CompileError::UnboundedCycle(names, label));
            }
        }
        Ok(())
    }
}
