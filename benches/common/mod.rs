//! What every seqrun benchmark shares: criterion's run for its estimates, then a fixed number
//! of individually timed iterations for the median and the 99th percentile, which go to the
//! console and, as one JSON line per figure, to `target/seqrun-bench.jsonl` (read by
//! `benches/report.py`, which writes BENCHMARKS.md).
//!
//! Under `cargo test --benches` (no `--bench` argument) each routine runs a few times only: a
//! smoke test that the benchmark still works, with no figures written.

#![allow(dead_code)]

use std::io::Write;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use bytes::Bytes;
use criterion::Criterion;
use seqrun::exec::{Actions, Image, Observation, Reply, Robot, RobotError};

/// Whether this is a real benchmark run (`cargo bench`) rather than a smoke test.
pub fn measuring() -> bool {
    std::env::args().any(|a| a == "--bench")
}

pub fn criterion() -> Criterion {
    Criterion::default()
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2))
        .sample_size(20)
        .configure_from_args()
}

/// Median, 99th percentile and count of individually timed iterations.
#[derive(Debug, Clone, Copy)]
pub struct Figures {
    pub median: Duration,
    pub p99: Duration,
    pub n: usize,
}

pub fn figures(mut times: Vec<Duration>) -> Figures {
    times.sort();
    let n = times.len();
    let at = |q: f64| times[((q * n as f64).ceil() as usize).clamp(1, n) - 1];
    Figures {
        median: at(0.5),
        p99: at(0.99),
        n,
    }
}

/// Times `n` iterations of `f` one by one (after `n / 10` untimed ones) and records them under
/// `group/name`; `per` divides each time (for a routine that does `per` units of work).
pub fn timed(group: &str, name: &str, n: usize, per: u32, mut f: impl FnMut()) -> Figures {
    let n = if measuring() { n } else { 2 };
    for _ in 0..n / 10 {
        f();
    }
    let times = (0..n)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed() / per
        })
        .collect();
    record(group, name, figures(times))
}

/// Prints and records figures measured elsewhere.
pub fn record(group: &str, name: &str, f: Figures) -> Figures {
    println!(
        "{group}/{name}: median {}, p99 {} ({} iterations)",
        human(f.median),
        human(f.p99),
        f.n
    );
    if measuring() {
        let line = format!(
            "{{\"group\":\"{group}\",\"name\":\"{name}\",\"median_ns\":{},\"p99_ns\":{},\"n\":{}}}\n",
            f.median.as_nanos(),
            f.p99.as_nanos(),
            f.n
        );
        append(&line);
    }
    f
}

/// Records a throughput (units per second) as a figure with no percentile.
pub fn record_rate(group: &str, name: &str, per_second: f64) {
    println!("{group}/{name}: {per_second:.0} per second");
    if measuring() {
        let line = format!(
            "{{\"group\":\"{group}\",\"name\":\"{name}\",\"per_second\":{per_second:.1}}}\n"
        );
        append(&line);
    }
}

/// Appends one line to the figures file.
/// Records a figure that is not a time (a size, a count) beside the timings.
pub fn record_value(group: &str, name: &str, value: f64) {
    if measuring() {
        append(&format!(
            "{{\"group\":\"{group}\",\"name\":\"{name}\",\"value\":{value}}}\n"
        ));
    }
}

fn append(line: &str) {
    let path = std::env::var("SEQRUN_BENCH_OUT").unwrap_or_else(|_| {
        concat!(env!("CARGO_MANIFEST_DIR"), "/target/seqrun-bench.jsonl").into()
    });
    if let Ok(mut file) = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
    {
        let _ = file.write_all(line.as_bytes());
    }
}

pub fn human(d: Duration) -> String {
    let ns = d.as_nanos() as f64;
    if ns < 1e3 {
        format!("{ns:.0} ns")
    } else if ns < 1e6 {
        format!("{:.2} µs", ns / 1e3)
    } else {
        format!("{:.3} ms", ns / 1e6)
    }
}

/// An observation of three cameras of `shape`, 14 joint values.
pub fn observation(shape: [usize; 3]) -> Observation {
    let size = shape.iter().product();
    Observation {
        state: vec![0.25; 14],
        images: seqrun::sim::CAMERAS
            .iter()
            .enumerate()
            .map(|(i, name)| Image {
                name: (*name).into(),
                shape: shape.to_vec(),
                data: Bytes::from(vec![i as u8; size]),
            })
            .collect(),
    }
}

/// A 50×14 chunk with a high `p`, as an ALOHA VLA answers.
pub fn chunk() -> Reply {
    Reply {
        actions: Actions {
            horizon: 50,
            dof: 14,
            data: vec![0.1; 50 * 14],
        },
        p: Some(0.9),
        features: None,
        outputs: Default::default(),
        extra: Default::default(),
    }
}

/// Returns its observation and does everything else at once; notes when it was asked to
/// observe, if told to (the time between two observations is one engine step).
pub struct NullRobot {
    pub obs: Observation,
    pub observed: Option<Arc<Mutex<Vec<Instant>>>>,
}

impl Robot for NullRobot {
    async fn observe(&mut self) -> Result<Observation, RobotError> {
        if let Some(t) = &self.observed {
            t.lock().unwrap().push(Instant::now());
        }
        Ok(self.obs.clone())
    }
    async fn execute(&mut self, _: &[f32], _: usize) -> Result<(), RobotError> {
        Ok(())
    }
    async fn stop(&mut self) -> Result<(), RobotError> {
        Ok(())
    }
    async fn home(&mut self, _: &[f32]) -> Result<(), RobotError> {
        Ok(())
    }
}
