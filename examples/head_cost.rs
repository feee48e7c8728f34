//! The cost of the completion head per inference: `p = sigmoid(W·F + b)` with a 1024-wide
//! head, timed over many calls on this thread. Prints the median and the 99th percentile.
//!
//! Run with `cargo run --release --example head_cost`.

use std::time::Instant;

use seqrun::signal::head::Head;

fn main() {
    let weight: Vec<f32> = (0..1024)
        .map(|i| ((i * 37 % 101) as f32 - 50.0) / 500.0)
        .collect();
    let head = Head::new(&weight, 0.1).expect("a head");
    let features: Vec<f32> = (0..1024).map(|i| ((i * 13 % 17) as f32) / 17.0).collect();
    let mut sink = 0.0;
    for _ in 0..1000 {
        sink += head.p(&features).expect("p");
    }
    let mut times: Vec<f64> = (0..20_000)
        .map(|_| {
            let t = Instant::now();
            sink += head.p(&features).expect("p");
            t.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    times.sort_by(f64::total_cmp);
    println!(
        "head p (1024 features): median {:.2} µs, p99 {:.2} µs over {} calls ({sink:.1})",
        times[times.len() / 2],
        times[times.len() * 99 / 100],
        times.len()
    );
}
