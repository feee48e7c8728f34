//! Runs simulated candy episodes back to back on one thread, for profiling the engine and the
//! simulator together: `cargo build --release --example episodes` and then
//! `perf record -g target/release/examples/episodes 20000 pipelined`.
//!
//! `episodes N synchronous floor` measures the simulator alone: the same calls the executor
//! makes per inference (observe, infer, execute the chunk's first rows), in a loop with no
//! executor, gate, safety rules or events. What an episode costs above that is the engine's.
//!
//! Every run also counts the heap allocations (a counting global allocator around the
//! system's) and prints them per inference.

use seqrun::compile::compile;
use seqrun::exec::RunInfo;
use seqrun::sim::{self, SimConfig};
use seqrun::spec::load_bytes;
use seqrun::trace::Tracer;

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

/// The system allocator, counting allocations.
struct Counting;

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

// SAFETY: every call is passed on to the system allocator unchanged.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations() -> u64 {
    ALLOCATIONS.load(Ordering::Relaxed)
}

fn main() {
    let mut args = std::env::args().skip(1);
    let n: u64 = args.next().and_then(|a| a.parse().ok()).unwrap_or(10_000);
    let inference = args.next().unwrap_or_else(|| "synchronous".into());
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tasks/candy.yaml");
    let text = std::fs::read_to_string(path)
        .expect("tasks/candy.yaml")
        .replace(
            "defaults:\n",
            &format!("defaults:\n  inference: {inference}\n"),
        );
    let graph = compile(&load_bytes(path, text.as_bytes()).expect("valid").task).expect("valid");
    let rt = tokio::runtime::Builder::new_current_thread()
        .build()
        .expect("a runtime");
    if args.next().as_deref() == Some("floor") {
        return floor(&graph, &rt, n);
    }
    let start = Start::now();
    let mut inferences = 0;
    for seed in 0..n {
        let (r, _) = rt
            .block_on(sim::run(
                &graph,
                config(seed),
                Tracer::new(),
                RunInfo::default(),
                None,
            ))
            .expect("a run");
        inferences += r.inferences;
    }
    start.report(&format!("{n} {inference} episodes"), n, inferences);
}

/// The simulator of one episode: 8×8 images, as the benchmark's target says.
fn config(seed: u64) -> SimConfig {
    SimConfig {
        seed,
        image_height: 8,
        image_width: 8,
        ..SimConfig::default()
    }
}

/// When a measurement started, in time and allocations.
struct Start(std::time::Instant, u64);

impl Start {
    fn now() -> Self {
        Start(std::time::Instant::now(), allocations())
    }

    fn report(&self, what: &str, episodes: u64, inferences: u64) {
        let s = self.0.elapsed().as_secs_f64();
        println!(
            "{what} in {s:.3} s: {:.0} episodes/s, {:.2} µs per inference, {:.1} allocations \
             per inference",
            episodes as f64 / s,
            s * 1e6 / inferences as f64,
            (allocations() - self.1) as f64 / inferences as f64
        );
    }
}

/// The simulator alone, driven like the synchronous stage loop: per stage, observe → infer →
/// execute until the simulated `p` falls below the threshold.
fn floor(graph: &seqrun::compile::TaskGraph, rt: &tokio::runtime::Runtime, n: u64) {
    use seqrun::exec::{Robot, Vla};
    let start = Start::now();
    let mut inferences = 0u64;
    for seed in 0..n {
        let sim = sim::Sim::new(graph, config(seed), Some(Tracer::new()));
        let (mut vla, mut robot) = (sim.vla, sim.robot);
        rt.block_on(async {
            for stage in graph.stage_list() {
                for _ in 0..200 {
                    let obs = robot.observe().await.expect("an observation");
                    let reply = vla.infer(&obs, &stage.prompt).await.expect("a reply");
                    inferences += 1;
                    if reply.p.unwrap_or(1.0) < stage.threshold {
                        break;
                    }
                    let rows = stage.actions_per_chunk.min(reply.actions.horizon);
                    robot
                        .execute(reply.actions.first(rows), reply.actions.dof)
                        .await
                        .expect("executed");
                }
                robot.stop().await.expect("stopped");
                robot.home(&graph.robot.home).await.expect("home");
            }
        });
    }
    start.report(
        &format!("{n} episodes of the simulator alone"),
        n,
        inferences,
    );
}
