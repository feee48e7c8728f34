//! Studies on the simulator: one task under several strategies, over many seeds, judged by
//! ground truth. `seqrun bench stop` and `seqrun bench accuracy` print them; [`record`] taps
//! simulated runs for fitting a completion head (`seqrun sim record`).
//!
//! A strategy rewrites the task file's stage settings (threshold, debounce, inference,
//! timeouts) and nothing else, so every strategy meets the same items, noise and dips for a
//! given seed. Lateness is the simulator's stop latency: the virtual time from the moment a
//! stage's work is truly done to the robot's next stop.

use std::ops::Range;
use std::sync::{Arc, Mutex};

use serde::Serialize;

use crate::compile::{CompileError, compile};
use crate::exec::{ExecError, RunInfo};
use crate::sim::SimConfig;
use crate::spec::{Completion, Inference, TaskFile};
use crate::trace::{Event, RunOutcome, TraceSink, Tracer};

/// How stages end.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Strategy {
    /// Each stage runs for a fixed time and then completes, whatever the VLA says: what people
    /// do without a completion signal (naive chaining).
    FixedBudget { seconds: f64 },
    /// The evidence gate (`gate: {kind: evidence}`), its model calibrated from other runs.
    Evidence {
        gate: crate::spec::EvidenceGate,
        inference: Inference,
    },
    /// The completion gate on the VLA's `p`.
    Gate {
        threshold: f64,
        debounce: u32,
        inference: Inference,
        /// Actions executed per chunk; `None`: as the task file says.
        actions_per_chunk: Option<u32>,
    },
}

impl Strategy {
    /// The task with every stage set up for this strategy.
    pub fn apply(&self, task: &TaskFile) -> TaskFile {
        let mut t = task.clone();
        if let Strategy::Evidence { gate, inference } = self {
            t.defaults.gate = Some(crate::spec::GateSpec::Evidence(gate.clone()));
            t.defaults.inference = *inference;
            t.for_each_settings_mut(|s| {
                s.gate = None;
                s.inference = None;
            });
            return t;
        }
        match *self {
            Strategy::FixedBudget { seconds } => {
                // Every stage completes on its budget, whatever `p` says (`completion:
                // {budget_s}`, the path `--completion budget=S` takes too).
                t.defaults.completion = Some(Completion { budget_s: seconds });
                t.for_each_settings_mut(|s| s.completion = None);
            }
            Strategy::Evidence { .. } => unreachable!("handled above"),
            Strategy::Gate {
                threshold,
                debounce,
                inference,
                actions_per_chunk,
            } => {
                t.defaults.threshold = threshold;
                t.defaults.debounce = debounce;
                t.defaults.inference = inference;
                if let Some(n) = actions_per_chunk {
                    t.defaults.actions_per_chunk = n;
                }
                t.for_each_settings_mut(|s| {
                    s.threshold = None;
                    s.debounce = None;
                    s.inference = None;
                    if actions_per_chunk.is_some() {
                        s.actions_per_chunk = None;
                    }
                });
            }
        }
        t
    }
}

/// A strategy's results over all seeds.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Outcome {
    pub name: String,
    pub strategy: Strategy,
    pub episodes: u64,
    /// Episodes that ended in `success`.
    pub succeeded: u64,
    /// Episodes whose every item was truly done, in the task's order (ground truth): what the
    /// paper counts as a task done, whatever the run's outcome said.
    pub truly_done: u64,
    /// Stage attempts started.
    pub stages: u64,
    /// Stages left before their work was done: sequence errors.
    pub early: u64,
    /// Stage attempts that ended by their timeout: the gate never fired in time.
    pub stalls: u64,
    pub late_mean_ms: f64,
    pub late_median_ms: f64,
    pub late_p95_ms: f64,
    pub late_max_ms: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum StudyError {
    #[error(transparent)]
    Compile(#[from] CompileError),
    #[error(transparent)]
    Exec(#[from] ExecError),
    #[error("cannot fit the evidence gate: {0}")]
    Fit(String),
}

/// Counts stage starts and timeouts without serialising anything.
#[derive(Clone, Default)]
struct Counts(Arc<Mutex<(u64, u64)>>);

impl TraceSink for Counts {
    fn needs_line(&self) -> bool {
        false
    }

    fn record(&mut self, event: &Event, _: &str) -> std::io::Result<()> {
        let mut c = self.0.lock().unwrap_or_else(|p| p.into_inner());
        match event {
            Event::StageStarted { .. } => c.0 += 1,
            Event::Stop { reason, .. } if reason == "timeout" => c.1 += 1,
            _ => {}
        }
        Ok(())
    }
}

/// One simulated run of `graph` per seed of `seeds` (`cfg` otherwise), each traced into a
/// sink of its own, which `each` gets with the run's result and its ground truth: the loop
/// every study runs.
async fn per_seed<S: TraceSink + Clone + Default + 'static>(
    graph: &crate::compile::TaskGraph,
    cfg: &SimConfig,
    seeds: Range<u64>,
    mut each: impl FnMut(crate::exec::RunResult, crate::sim::Truth, S),
) -> Result<(), ExecError> {
    for seed in seeds {
        let sink = S::default();
        let tracer = Tracer::new().with(sink.clone());
        let cfg = SimConfig {
            seed,
            ..cfg.clone()
        };
        let (result, truth) = crate::sim::run(graph, cfg, tracer, RunInfo::default(), None).await?;
        each(result, truth, sink);
    }
    Ok(())
}

/// Nearest-rank percentile of sorted values; 0 for none.
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let rank = (q * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// Runs `strategy` on `task` for each seed in `seeds`, with `cfg` otherwise.
pub async fn evaluate(
    name: &str,
    task: &TaskFile,
    strategy: &Strategy,
    cfg: &SimConfig,
    seeds: Range<u64>,
) -> Result<Outcome, StudyError> {
    let graph = compile(&strategy.apply(task))?;
    let mut out = Outcome {
        name: name.to_owned(),
        strategy: strategy.clone(),
        episodes: 0,
        succeeded: 0,
        truly_done: 0,
        stages: 0,
        early: 0,
        stalls: 0,
        late_mean_ms: 0.0,
        late_median_ms: 0.0,
        late_p95_ms: 0.0,
        late_max_ms: 0.0,
    };
    // Stop latency of every stage whose work was done, in milliseconds.
    let mut latencies = Vec::new();
    let order: Vec<String> = graph
        .stage_list()
        .filter(|s| s.recovers.is_none())
        .map(|s| s.id.clone())
        .collect();
    per_seed(&graph, cfg, seeds, |result, truth, counts: Counts| {
        let (stages, stalls) = *counts.0.lock().unwrap_or_else(|p| p.into_inner());
        out.episodes += 1;
        out.succeeded += u64::from(result.outcome == RunOutcome::Success);
        out.stages += stages;
        out.stalls += stalls;
        out.early += truth.left_undone.len() as u64;
        out.truly_done += u64::from(truth.left_undone.is_empty() && truth.packed == order);
        latencies.extend(
            truth
                .stop_latency
                .iter()
                .map(|(_, d)| d.as_secs_f64() * 1000.0),
        );
    })
    .await?;
    let l = &mut latencies;
    l.sort_by(f64::total_cmp);
    if !l.is_empty() {
        out.late_mean_ms = l.iter().sum::<f64>() / l.len() as f64;
    }
    out.late_median_ms = percentile(l, 0.5);
    out.late_p95_ms = percentile(l, 0.95);
    out.late_max_ms = l.last().copied().unwrap_or(0.0);
    Ok(out)
}

/// Fits the evidence gate's model from simulated runs of `task` on `seeds` (disjoint from the
/// ones it is judged on): every stage on a fixed budget as long as the longest stage, so that
/// each runs on after its work is done and both phases are seen, in the given inference mode
/// (which sets how many replies a stage sees: the horizon).
pub async fn calibrate(
    task: &TaskFile,
    cfg: &SimConfig,
    inference: Inference,
    seeds: Range<u64>,
    bins: usize,
) -> Result<crate::analysis::evidence::Fit, StudyError> {
    // The longest stage's budget, and a quarter more, so that even it runs on once done.
    let longest = accuracy_strategies(task, cfg, 0.2, 1)
        .into_iter()
        .filter_map(|(_, s)| match s {
            Strategy::FixedBudget { seconds } => Some(seconds),
            _ => None,
        })
        .fold(1.0f64, f64::max)
        * 1.25;
    let mut t = Strategy::FixedBudget { seconds: longest }.apply(task);
    t.defaults.inference = inference;
    t.for_each_subtask_mut(|s| s.settings.inference = None);
    t.for_each_group_defaults_mut(|s| s.inference = None);
    let graph = compile(&t)?;
    let mut traces = Vec::new();
    per_seed(&graph, cfg, seeds, |_, _, events: Events| {
        traces.push(events.take())
    })
    .await?;
    crate::analysis::evidence::fit(&traces, bins).map_err(StudyError::Fit)
}

/// A task under control-flow stress (`seqrun bench flow`): what ground truth says of its
/// runs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FlowOutcome {
    pub name: String,
    pub episodes: u64,
    /// Runs that ended in `success`.
    pub completed: u64,
    /// Runs whose every item was truly done (ground truth), whatever the outcome.
    pub truly_done: u64,
    /// Stages left by completion before their work was done.
    pub sequence_errors: u64,
    /// Stage attempts that ended by their timeout.
    pub timeouts: u64,
    /// Items that slipped, and those a recovery put back.
    pub slipped: u64,
    pub recovered: u64,
    /// Stages prompted while their item was blocked.
    pub prompted_blocked: u64,
    /// Control-flow decisions taken, and those ground truth calls wrong.
    pub decisions: u64,
    pub wrong_decisions: u64,
    /// Virtual seconds per run, over all runs, and over completed runs.
    pub makespan_median_s: f64,
    pub makespan_p95_s: f64,
    pub completed_makespan_median_s: f64,
    pub completed_makespan_mean_s: f64,
    /// Runs whose work was truly done out of the order the task fixes (each branch's order
    /// in a parallel region), when asked for.
    pub order_errors: u64,
    /// Control steps that moved an arm no stage being worked on owned (parallel regions).
    pub unowned_moves: u64,
}

/// The orders a run must keep: each branch's stages, and the stages outside parallel regions
/// (recoveries left out). Not for tasks with any-order groups, whose order is chosen at run
/// time.
pub fn required_orders(graph: &crate::compile::TaskGraph) -> Vec<Vec<String>> {
    let ids = |nodes: &[petgraph::graph::NodeIndex]| -> Vec<String> {
        nodes
            .iter()
            .filter_map(|&n| match &graph.graph[n] {
                crate::compile::Node::Stage(s) if s.recovers.is_none() => Some(s.id.clone()),
                _ => None,
            })
            .collect()
    };
    let mut orders: Vec<Vec<String>> = graph
        .regions
        .iter()
        .flat_map(|r| r.branches.iter().map(|b| ids(&b.stages)))
        .collect();
    let outside: Vec<petgraph::graph::NodeIndex> = graph
        .stages
        .iter()
        .copied()
        .filter(|&n| graph.region_of(n).is_none())
        .collect();
    orders.push(ids(&outside));
    orders.retain(|o| !o.is_empty());
    orders
}

/// Whether `packed` (ground truth's order of work done) keeps each of `orders`.
pub fn keeps_orders(packed: &[String], orders: &[Vec<String>]) -> bool {
    orders.iter().all(|order| {
        let done: Vec<&String> = packed.iter().filter(|p| order.contains(p)).collect();
        done.iter().zip(order.iter()).all(|(d, o)| *d == o)
    })
}

/// Keeps the events of one run (no serialisation) for its summary.
#[derive(Clone, Default)]
struct Events(Arc<Mutex<Vec<Event>>>);

impl Events {
    fn take(&self) -> Vec<Event> {
        std::mem::take(&mut *self.0.lock().unwrap_or_else(|p| p.into_inner()))
    }
}

impl TraceSink for Events {
    fn needs_line(&self) -> bool {
        false
    }

    fn record(&mut self, event: &Event, _: &str) -> std::io::Result<()> {
        self.0
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(event.clone());
        Ok(())
    }
}

/// Runs `task` as written on each seed of `seeds` with `cfg` otherwise.
pub async fn evaluate_flow(
    name: &str,
    task: &TaskFile,
    cfg: &SimConfig,
    seeds: Range<u64>,
    check_order: bool,
) -> Result<FlowOutcome, StudyError> {
    let graph = compile(task)?;
    let orders = if check_order {
        required_orders(&graph)
    } else {
        Vec::new()
    };
    // The items a run must truly do: every stage that is not part of a recovery.
    let items = graph.stage_list().filter(|s| s.recovers.is_none()).count();
    let mut out = FlowOutcome {
        name: name.to_owned(),
        episodes: 0,
        completed: 0,
        truly_done: 0,
        sequence_errors: 0,
        timeouts: 0,
        slipped: 0,
        recovered: 0,
        prompted_blocked: 0,
        decisions: 0,
        wrong_decisions: 0,
        makespan_median_s: 0.0,
        makespan_p95_s: 0.0,
        completed_makespan_median_s: 0.0,
        completed_makespan_mean_s: 0.0,
        order_errors: 0,
        unowned_moves: 0,
    };
    let (mut all, mut done) = (Vec::new(), Vec::new());
    per_seed(&graph, cfg, seeds, |result, truth, events: Events| {
        let ev = events.take();
        let s = crate::analysis::Summary::from_events(&ev);
        out.episodes += 1;
        let ok = result.outcome == RunOutcome::Success;
        out.completed += u64::from(ok);
        let packed: std::collections::BTreeSet<&String> = truth
            .packed
            .iter()
            .filter(|p| {
                graph
                    .stage_list()
                    .any(|st| &st.id == *p && st.recovers.is_none())
            })
            .collect();
        out.truly_done += u64::from(packed.len() == items);
        out.order_errors += u64::from(!keeps_orders(&truth.packed, &orders));
        out.unowned_moves += truth.unowned_moves.len() as u64;
        out.sequence_errors += s.sequence_errors.len() as u64;
        out.timeouts += ev
            .iter()
            .filter(|e| matches!(e, Event::Stop { reason, .. } if reason == "timeout"))
            .count() as u64;
        out.slipped += truth.dropped.len() as u64;
        out.recovered += truth.recovered.len() as u64;
        out.prompted_blocked += truth.prompted_blocked.len() as u64;
        out.decisions += u64::from(s.decisions);
        out.wrong_decisions += s.wrong_decisions.len() as u64;
        let t = s.t_ms / 1000.0;
        all.push(t);
        if ok {
            done.push(t);
        }
    })
    .await?;
    all.sort_by(f64::total_cmp);
    done.sort_by(f64::total_cmp);
    out.makespan_median_s = percentile(&all, 0.5);
    out.makespan_p95_s = percentile(&all, 0.95);
    out.completed_makespan_median_s = percentile(&done, 0.5);
    if !done.is_empty() {
        out.completed_makespan_mean_s = done.iter().sum::<f64>() / done.len() as f64;
    }
    Ok(out)
}

/// The task with every any-order group choosing in listed order.
pub fn select_listed(task: &TaskFile) -> TaskFile {
    fn walk(items: &mut [crate::spec::Item]) {
        for i in items {
            if let crate::spec::Item::Group(g) = i {
                g.select = crate::spec::Select::Listed;
                walk(&mut g.subtasks);
            }
        }
    }
    let mut t = task.clone();
    walk(&mut t.subtasks);
    t
}

/// Stop latency: synchronous `actions_per_chunk`-of-`horizon` chunking against pipelined
/// inference, with the task's threshold and debounce.
pub fn stop_latency_strategies(task: &TaskFile, actions_per_chunk: u32) -> Vec<(String, Strategy)> {
    let d = &task.defaults;
    let gate = |inference| Strategy::Gate {
        threshold: d.threshold,
        debounce: d.debounce,
        inference,
        actions_per_chunk: Some(actions_per_chunk),
    };
    vec![
        (
            format!("synchronous, {actions_per_chunk} actions per chunk"),
            gate(Inference::Synchronous),
        ),
        ("pipelined".to_owned(), gate(Inference::Pipelined)),
    ]
}

/// The simulator settings of the "high noise" column: noisier `p` and spurious dips.
pub fn high_noise(cfg: &SimConfig) -> SimConfig {
    SimConfig {
        noise: 0.15,
        dip_rate: 0.05,
        ..cfg.clone()
    }
}

/// Transition accuracy: fixed time budgets against the completion gate at `threshold`, with
/// and without debounce, synchronous and pipelined.
pub fn accuracy_strategies(
    task: &TaskFile,
    cfg: &SimConfig,
    threshold: f64,
    debounce: u32,
) -> Vec<(String, Strategy)> {
    // Time a stage takes with synchronous chunking, per control step of work.
    let apc = f64::from(task.defaults.actions_per_chunk.max(1));
    let per_step = 1.0 / cfg.control_hz + cfg.inference_ms / 1000.0 / apc;
    let median = f64::from(cfg.steps_min + cfg.steps_max) / 2.0 * per_step;
    let longest = f64::from(cfg.steps_max.max(cfg.steps_min)) * per_step;
    let gate = |debounce, inference| Strategy::Gate {
        threshold,
        debounce,
        inference,
        actions_per_chunk: None,
    };
    vec![
        (
            format!("fixed budget {:.1} s (median stage)", median),
            Strategy::FixedBudget { seconds: median },
        ),
        (
            format!("fixed budget {:.1} s (longest stage)", longest),
            Strategy::FixedBudget { seconds: longest },
        ),
        (
            format!("gate τ={threshold}"),
            gate(1, Inference::Synchronous),
        ),
        (
            format!("gate τ={threshold}, debounce {debounce}"),
            gate(debounce, Inference::Synchronous),
        ),
        (
            format!("gate τ={threshold}, pipelined"),
            gate(1, Inference::Pipelined),
        ),
        (
            format!("gate τ={threshold}, debounce {debounce}, pipelined"),
            gate(debounce, Inference::Pipelined),
        ),
    ]
}

/// Taps a VLA's replies: their features, labelled 1 while the simulator says the work is in
/// progress and 0 once it is done, for fitting a completion head.
struct Recording<V> {
    inner: V,
    rows: Arc<Mutex<crate::signal::head::fit::Data>>,
    episode: u32,
}

impl<V: crate::exec::Vla + Send> crate::exec::Vla for Recording<V> {
    async fn infer(
        &mut self,
        obs: &crate::exec::Observation,
        prompt: &str,
    ) -> Result<crate::exec::Reply, crate::exec::VlaError> {
        let r = self.inner.infer(obs, prompt).await?;
        let done = crate::trace::sim_done(&r.extra);
        if let (Some(f), Some(done)) = (&r.features, done) {
            let mut rows = self.rows.lock().unwrap_or_else(|p| p.into_inner());
            rows.dim = f.len();
            rows.features.extend_from_slice(f);
            rows.labels.push(if done { 0.0 } else { 1.0 });
            rows.episodes.push(self.episode);
        }
        Ok(r)
    }
}

/// `seqrun sim record`: runs `episodes` simulated episodes (seeds `cfg.seed`, `cfg.seed + 1`, ...) with features on
/// and records every inference's features and ground-truth label.
pub async fn record(
    graph: &crate::compile::TaskGraph,
    cfg: SimConfig,
    episodes: u32,
) -> Result<crate::signal::head::fit::Data, crate::exec::ExecError> {
    let rows = Arc::new(Mutex::new(crate::signal::head::fit::Data {
        features: Vec::new(),
        dim: cfg.feature_dim,
        labels: Vec::new(),
        episodes: Vec::new(),
        outputs: Vec::new(),
    }));
    for e in 0..episodes {
        let cfg = SimConfig {
            seed: cfg.seed + u64::from(e),
            features: true,
            ..cfg.clone()
        };
        let sim = crate::sim::Sim::new(graph, cfg, None);
        let vla = Recording {
            inner: sim.vla,
            rows: rows.clone(),
            episode: e,
        };
        let mut ex = crate::exec::Executor::new(graph, vla, sim.robot, sim.clock, Tracer::new());
        ex.run(crate::exec::RunInfo::default()).await?;
    }
    let data = std::mem::replace(
        &mut *rows.lock().unwrap_or_else(|p| p.into_inner()),
        crate::signal::head::fit::Data {
            features: Vec::new(),
            dim: 0,
            labels: Vec::new(),
            episodes: Vec::new(),
            outputs: Vec::new(),
        },
    );
    Ok(data)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(&v, 0.5), 50.0);
        assert_eq!(percentile(&v, 0.95), 95.0);
        assert_eq!(percentile(&v, 1.0), 100.0);
        assert_eq!(percentile(&[3.0], 0.95), 3.0);
        assert_eq!(percentile(&[], 0.5), 0.0);
    }
}
