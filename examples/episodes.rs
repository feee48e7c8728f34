//! Runs simulated candy episodes back to back on one thread, for profiling the engine and the
//! simulator together: `cargo build --release --example episodes` and then
//! `perf record -g target/release/examples/episodes 20000 pipelined`.

use seqrun::compile::compile;
use seqrun::exec::RunInfo;
use seqrun::sim::{self, SimConfig};
use seqrun::spec::load_bytes;
use seqrun::trace::Tracer;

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
    let t = std::time::Instant::now();
    let mut inferences = 0;
    for seed in 0..n {
        let cfg = SimConfig {
            seed,
            image_height: 8,
            image_width: 8,
            ..SimConfig::default()
        };
        let (r, _) = rt
            .block_on(sim::run(
                &graph,
                cfg,
                Tracer::new(),
                RunInfo::default(),
                None,
            ))
            .expect("a run");
        inferences += r.inferences;
    }
    let s = t.elapsed().as_secs_f64();
    println!(
        "{n} {inference} episodes in {s:.3} s: {:.0} episodes/s, {:.2} µs per inference",
        n as f64 / s,
        s * 1e6 / inferences as f64
    );
}
