//! From a checked task file to the stage graph the executor walks.
//!
//! One node per stage (a subtask with `repeat: N` becomes `id#1` … `id#N`), a single start and
//! a single end. Edges carry a [`Guard`] and a priority: when a stage ends, the executor takes
//! the first edge (lowest priority) whose guard fires. No edge firing means the run aborts.
//!
//! Branching hook: a new guard kind or a conditional edge is a new [`Guard`] implementation
//! plus an edge added here (or with [`TaskGraph::add_edge`]); the executor loop does not change.
//!
//! Invariants: a graph handed to the executor has passed [`TaskGraph::validate`]: every stage
//! is reachable from the start, the end is reachable, and every cycle runs over bounded edges
//! only (retries), so a run always terminates.

pub mod guard;
pub mod render;

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use petgraph::Direction;
use petgraph::graph::{DiGraph, EdgeIndex, NodeIndex};
use petgraph::visit::{Dfs, EdgeRef, Reversed};

pub use guard::{Guard, GuardContext, OnOutcome, Outcome, Retry};

use crate::spec::{BOTH, Faults, FinalPolicy, Inference, OnLimit, Policy, TaskFile};

/// One stage of the run: a subtask, or one repetition of it.
#[derive(Debug, Clone, PartialEq)]
pub struct Stage {
    /// `gummies`, or `kinder#2` for the second repetition of `kinder`.
    pub id: String,
    /// The subtask id it comes from (`kinder`).
    pub subtask: String,
    /// 0-based position in execution order.
    pub index: usize,
    pub prompt: String,
    pub arm: String,
    /// Action dimensions the stage's arm owns, ascending.
    pub dims: Vec<usize>,
    pub threshold: f64,
    pub debounce: u32,
    pub min_stage_time: Duration,
    pub timeout: Duration,
    pub actions_per_chunk: usize,
    pub inference: Inference,
    pub faults: FaultHandling,
    /// The completion head file, as the task file names it (relative to the task file).
    pub head: Option<String>,
}

/// How VLA faults are handled in a stage, resolved from the task file.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FaultHandling {
    pub reply_timeout: Duration,
    pub max_consecutive: u32,
    pub backoff: Duration,
    pub backoff_max: Duration,
    pub hold_at_limit: bool,
}

impl FaultHandling {
    fn resolve(f: Faults) -> Self {
        let secs = |v: Option<f64>, d: f64| Duration::from_secs_f64(v.unwrap_or(d));
        FaultHandling {
            reply_timeout: secs(f.reply_timeout_s, 5.0),
            max_consecutive: f.max_consecutive.unwrap_or(3),
            backoff: secs(f.backoff_s, 0.2),
            backoff_max: secs(f.backoff_max_s, 2.0),
            hold_at_limit: f.on_limit == Some(OnLimit::Hold),
        }
    }

    /// The wait after the `n`-th fault in a row (1-based): doubling, capped.
    pub fn backoff_after(&self, n: u32) -> Duration {
        let factor = 2f64.powi(n.saturating_sub(1).min(30) as i32);
        self.backoff
            .mul_f64(factor)
            .min(self.backoff_max.max(self.backoff))
    }
}

#[derive(Debug, Clone)]
pub enum Node {
    Start,
    Stage(Box<Stage>),
    End,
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
}

#[derive(Debug, Clone)]
pub struct TaskGraph {
    pub task: String,
    pub robot: RobotModel,
    pub graph: DiGraph<Node, Edge>,
    pub start: NodeIndex,
    pub end: NodeIndex,
    /// Stage nodes in execution order.
    pub stages: Vec<NodeIndex>,
    by_id: HashMap<String, NodeIndex>,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CompileError {
    #[error("stage `{0}` cannot be reached from the start")]
    Unreachable(String),
    #[error("the end cannot be reached from stage `{0}`")]
    NoWayOut(String),
    #[error("stages {0:?} form a cycle with an unbounded edge `{1}`")]
    UnboundedCycle(Vec<String>, String),
    #[error("no stage `{0}`")]
    UnknownStage(String),
    #[error("the start must have exactly one edge, found {0}")]
    BadStart(usize),
}

/// Compiles a checked task file into a validated graph.
pub fn compile(task: &TaskFile) -> Result<TaskGraph, CompileError> {
    let robot = robot_model(task);
    let mut graph = DiGraph::new();
    let start = graph.add_node(Node::Start);
    let mut stages = Vec::new();
    let mut by_id = HashMap::new();
    let mut policies = Vec::new();
    for sub in &task.subtasks {
        let d = &task.defaults;
        let dims = arm_dims(&robot, &sub.arm);
        for k in 1..=sub.repeat {
            let id = if sub.repeat > 1 {
                format!("{}#{k}", sub.id)
            } else {
                sub.id.clone()
            };
            let stage = Stage {
                id: id.clone(),
                subtask: sub.id.clone(),
                index: stages.len(),
                prompt: sub.prompt.clone(),
                arm: sub.arm.clone(),
                dims: dims.clone(),
                threshold: sub.threshold.unwrap_or(d.threshold),
                debounce: sub.debounce.unwrap_or(d.debounce),
                min_stage_time: Duration::from_secs_f64(
                    sub.min_stage_time_s.unwrap_or(d.min_stage_time_s),
                ),
                timeout: Duration::from_secs_f64(sub.timeout_s.unwrap_or(d.timeout_s)),
                actions_per_chunk: sub.actions_per_chunk.unwrap_or(d.actions_per_chunk) as usize,
                inference: sub.inference.unwrap_or(d.inference),
                faults: FaultHandling::resolve(sub.faults.unwrap_or_default().or(d.faults)),
                head: sub.head.clone().or_else(|| d.head.clone()),
            };
            let n = graph.add_node(Node::Stage(Box::new(stage)));
            by_id.insert(id, n);
            stages.push(n);
            policies.push((
                sub.on_timeout.unwrap_or(d.on_timeout),
                sub.on_failure.unwrap_or(d.on_failure),
            ));
        }
    }
    let end = graph.add_node(Node::End);
    let always: Arc<dyn Guard> = Arc::new(guard::Always);
    graph.add_edge(
        start,
        stages[0],
        Edge {
            guard: always,
            priority: 0,
        },
    );
    for (i, &n) in stages.iter().enumerate() {
        let next = stages.get(i + 1).copied().unwrap_or(end);
        let mut edge = |to: NodeIndex, guard: Arc<dyn Guard>, priority: i32| {
            graph.add_edge(n, to, Edge { guard, priority });
        };
        edge(next, Arc::new(OnOutcome(Outcome::Completed)), 0);
        let (on_timeout, on_failure) = policies[i];
        for (outcome, policy, base) in [
            (Outcome::TimedOut, on_timeout, 10),
            (Outcome::Failed, on_failure, 20),
        ] {
            let then = match policy {
                Policy::Final(p) => p,
                Policy::Retry(r) => {
                    edge(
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
            if then == FinalPolicy::Skip {
                edge(next, Arc::new(OnOutcome(outcome)), base + 1);
            }
        }
    }
    let g = TaskGraph {
        task: task.task.clone(),
        robot,
        graph,
        start,
        end,
        stages,
        by_id,
    };
    g.validate()?;
    Ok(g)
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

    /// The stages in execution order.
    pub fn stage_list(&self) -> impl Iterator<Item = &Stage> {
        self.stages.iter().filter_map(|&n| self.stage(n))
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

    fn name(&self, n: NodeIndex) -> String {
        match &self.graph[n] {
            Node::Start => "start".into(),
            Node::End => "end".into(),
            Node::Stage(s) => s.id.clone(),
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
        for scc in petgraph::algo::tarjan_scc(&unbounded) {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spec::load_bytes;

    const HEAD: &str = "task: t\nrobot:\n  dof: 2\n  arms:\n    left: {joints: [0], limits: [[-1, 1]]}\n    right: {joints: [1], limits: [[-1, 1]]}\n  home: [0, 0]\n";

    fn graph(body: &str) -> TaskGraph {
        let text = format!("{HEAD}{body}");
        let t = load_bytes("t.yaml", text.as_bytes()).unwrap_or_else(|e| panic!("{}", e.short()));
        compile(&t.task).unwrap()
    }

    fn ids(g: &TaskGraph) -> Vec<String> {
        g.stage_list().map(|s| s.id.clone()).collect()
    }

    #[test]
    fn repeats_expand_and_bare_ids_stay_bare() {
        let g = graph(
            "subtasks:\n  - {id: a, prompt: A, arm: left}\n  - {id: b, prompt: B, arm: right, repeat: 3}\n",
        );
        assert_eq!(ids(&g), ["a", "b#1", "b#2", "b#3"]);
        assert_eq!(g.graph.node_count(), 6);
        assert_eq!(g.stage(g.entry()).unwrap().id, "a");
    }

    #[test]
    fn overrides_beat_defaults_and_both_means_all_arms() {
        let g = graph(
            "defaults: {threshold: 0.3, actions_per_chunk: 10}\nsubtasks:\n  - {id: a, prompt: A, arm: both, threshold: 0.1}\n  - {id: b, prompt: B, arm: right}\n",
        );
        let s: Vec<&Stage> = g.stage_list().collect();
        assert_eq!((s[0].threshold, s[0].actions_per_chunk), (0.1, 10));
        assert_eq!(s[1].threshold, 0.3);
        assert_eq!(s[0].dims, [0, 1]);
        assert_eq!(s[1].dims, [1]);
    }

    fn follow(g: &TaskGraph, from: &str, outcome: Outcome, attempt: u32) -> Option<String> {
        let n = g.node_by_id(from).unwrap();
        let stage = g.stage(n).unwrap();
        let ctx = GuardContext {
            stage,
            outcome,
            attempt,
            inferences: 3,
            last_p: Some(0.5),
            elapsed: Duration::from_secs(1),
        };
        g.next(n, &ctx, &|_| 0).map(|(_, to, _)| g.name(to))
    }

    #[test]
    fn policies_become_guarded_edges() {
        let g = graph(
            "defaults: {on_timeout: {retry: 2, then: skip}, on_failure: skip}\nsubtasks:\n  - {id: a, prompt: A, arm: left}\n  - {id: b, prompt: B, arm: left, on_timeout: abort}\n",
        );
        assert_eq!(follow(&g, "a", Outcome::Completed, 1).as_deref(), Some("b"));
        assert_eq!(follow(&g, "a", Outcome::TimedOut, 1).as_deref(), Some("a"));
        assert_eq!(follow(&g, "a", Outcome::TimedOut, 2).as_deref(), Some("a"));
        assert_eq!(follow(&g, "a", Outcome::TimedOut, 3).as_deref(), Some("b"));
        assert_eq!(follow(&g, "a", Outcome::Failed, 1).as_deref(), Some("b"));
        assert_eq!(follow(&g, "b", Outcome::TimedOut, 1), None);
        assert_eq!(
            follow(&g, "b", Outcome::Completed, 1).as_deref(),
            Some("end")
        );
    }

    #[test]
    fn unbounded_cycles_and_dead_ends_are_rejected() {
        let mut g = graph(
            "subtasks:\n  - {id: a, prompt: A, arm: left}\n  - {id: b, prompt: B, arm: left}\n",
        );
        let back = g.add_edge("b", "a", Arc::new(OnOutcome(Outcome::TimedOut)), 5);
        assert!(
            matches!(back, Err(CompileError::UnboundedCycle(..))),
            "{back:?}"
        );
        // The rejected edge was rolled back.
        assert!(g.validate().is_ok());
        let bounded = g.add_edge(
            "b",
            "a",
            Arc::new(Retry {
                on: Outcome::TimedOut,
                max: 1,
            }),
            5,
        );
        assert_eq!(bounded, Ok(()));
        // A bounded edge stops firing once its bound is used up.
        let b = g.node_by_id("b").unwrap();
        let ctx = GuardContext {
            stage: g.stage(b).unwrap(),
            outcome: Outcome::TimedOut,
            attempt: 1,
            inferences: 1,
            last_p: None,
            elapsed: Duration::ZERO,
        };
        assert!(g.next(b, &ctx, &|_| 0).is_some());
        assert!(g.next(b, &ctx, &|_| 1).is_none());
        assert_eq!(
            g.add_edge("a", "zzz", Arc::new(guard::Always), 0),
            Err(CompileError::UnknownStage("zzz".into()))
        );
    }

    #[test]
    fn unreachable_stages_are_rejected() {
        let mut g = graph("subtasks:\n  - {id: a, prompt: A, arm: left}\n");
        let orphan = g.graph.add_node(Node::Stage(Box::new(Stage {
            id: "orphan".into(),
            ..g.stage(g.entry()).unwrap().clone()
        })));
        g.stages.push(orphan);
        assert_eq!(
            g.validate(),
            Err(CompileError::Unreachable("orphan".into()))
        );
    }
}
