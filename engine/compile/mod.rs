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
//!
//! The layout: [`stage`] holds a stage with its settings resolved, [`graph`] the graph's
//! other types and what is asked of a compiled graph,
//! [`build`] the builder, [`error`] what compiling can still find wrong and where in the file,
//! [`guard`] the edges' guards, [`render`] DOT and Mermaid.

mod build;
mod error;
mod graph;
pub mod guard;
pub mod render;
mod stage;
#[cfg(test)]
mod tests;

pub use build::compile;
pub use error::CompileError;
pub use graph::{
    Arm, Branch, Cluster, Consulted, Edge, Finish, Junction, Node, Region, RobotModel, TaskGraph,
};
pub use guard::{EdgeStyle, Guard, GuardContext, OnOutcome, Outcome, Retry, never_left};
pub use stage::{Confirmation, FaultHandling, Stage};
