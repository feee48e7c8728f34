//! In-process benchmarks: compiling task files, the executor's own cost per inference, the
//! wire format, and simulated episodes per second.
//!
//! `cargo bench --bench engine`; figures go to `target/seqrun-bench.jsonl`.

mod common;

use std::hint::black_box;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use bytes::Bytes;
use criterion::Criterion;

use seqrun::compile::compile;
use seqrun::exec::{Executor, Observation, Reply, RunInfo, Vla, VlaError, WallClock};
use seqrun::sim::{self, SimConfig};
use seqrun::spec::load_bytes;
use seqrun::trace::{JsonlFile, Tracer};
use seqrun::transport::wire;

use common::{NullRobot, chunk, criterion, figures, observation, record, record_rate, timed};

/// A task file with `n` subtasks on the ALOHA robot of `tasks/candy.yaml`.
fn task_text(n: usize) -> String {
    let candy = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/tasks/candy.yaml"))
        .expect("tasks/candy.yaml");
    let head = &candy[..candy.find("subtasks:").expect("a subtasks list")];
    let mut text = format!("{head}subtasks:\n");
    for i in 0..n {
        let arm = if i % 2 == 0 { "left" } else { "right" };
        text.push_str(&format!(
            "  - id: s{i}\n    prompt: Pick up item {i}\n    arm: {arm}\n"
        ));
    }
    text
}

fn compile_task(c: &mut Criterion) {
    for n in [100, 1_000, 10_000] {
        let text = task_text(n);
        let name = format!("{n} stages");
        let work = || {
            let loaded = load_bytes("bench.yaml", text.as_bytes()).expect("a valid task");
            black_box(compile(&loaded.task).expect("a valid graph"));
        };
        c.bench_function(&format!("compile/{name}"), |b| b.iter(work));
        timed(
            "compile",
            &name,
            if n == 10_000 { 30 } else { 200 },
            1,
            work,
        );
    }
}

/// The largest task files, loaded (read and checked) and compiled: 100,000 plain stages (the
/// limit), and 100,000 stages with a `next` rule each. Measured only: seconds each in the dev
/// profile, so the smoke run leaves them to `tests/it/large.rs`, which checks that they
/// compile.
fn compile_large() {
    if !common::measuring() {
        println!("compile/large task files: measured by `cargo bench` only");
        return;
    }
    for (name, text) in [
        ("100000 stages", task_text(100_000)),
        ("100000 stages, a rule each", rules(100_000)),
    ] {
        timed("compile", name, 5, 1, || {
            let loaded = load_bytes("bench.yaml", text.as_bytes()).expect("a valid task");
            black_box(compile(&loaded.task).expect("a valid graph"));
        });
    }
}

/// A task file of `n` stages with a `next` rule each.
fn rules(n: usize) -> String {
    let mut text = task_text(0);
    for i in 0..n {
        text.push_str(&format!(
            "  - id: s{i}\n    prompt: Pick up item {i}\n    arm: left\n    outputs: [again]\n    next:\n      - when: {{output: again, above: 0.5}}\n        goto: s{}\n        max: 1\n",
            i.saturating_sub(1)
        ));
    }
    text
}

/// `seqrun check` of the 100,000-stage file with a rule on each stage, as a user runs it: its
/// wall time and its peak resident memory (the children's `ru_maxrss`), each run in a process
/// of its own. Measured first, while this process is small: a child shares its parent's pages
/// until it runs the new program, and `ru_maxrss` would count those. Targets: at most 5 s and
/// 300 MB.
fn check_large() {
    if !common::measuring() {
        println!("check/large task file: measured by `cargo bench` only");
        return;
    }
    let text = rules(100_000);
    let dir = std::env::temp_dir().join(format!("seqrun-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("a temporary directory");
    let file = dir.join("large-rules.yaml");
    std::fs::write(&file, &text).expect("the task file written");
    drop(text);
    let mut times = Vec::new();
    let mut peak_kb = 0i64;
    for _ in 0..3 {
        let t = Instant::now();
        let status = std::process::Command::new(env!("CARGO_BIN_EXE_seqrun"))
            .arg("check")
            .arg(&file)
            .stdout(std::process::Stdio::null())
            .status()
            .expect("seqrun runs");
        times.push(t.elapsed());
        assert!(status.success(), "seqrun check refused the large file");
        // The largest resident set of any child waited for: each run is one child.
        let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
        // SAFETY: getrusage writes into the struct it is given.
        unsafe { libc::getrusage(libc::RUSAGE_CHILDREN, &mut usage) };
        peak_kb = peak_kb.max(usage.ru_maxrss);
    }
    let _ = std::fs::remove_dir_all(&dir);
    let f = record(
        "check",
        "100000 stages, a rule each (seqrun check)",
        figures(times),
    );
    let mb = peak_kb as f64 / 1024.0;
    println!(
        "check/100000 stages, a rule each: median {:.2} s, peak resident {mb:.0} MiB ({:.0} MB; targets: 5 s, 300 MB)",
        f.median.as_secs_f64(),
        peak_kb as f64 * 1024.0 / 1e6
    );
    common::record_value("check", "100000 stages, a rule each: peak resident MiB", mb);
}

/// Answers at once with the same chunk and a high `p`, `n` times, then a low one; notes when
/// each request came.
struct NullVla {
    reply: Reply,
    left: usize,
    calls: Arc<Mutex<Vec<Instant>>>,
}

impl Vla for NullVla {
    async fn infer(&mut self, _: &Observation, _: &str) -> Result<Reply, VlaError> {
        self.calls.lock().unwrap().push(Instant::now());
        let mut r = self.reply.clone();
        if self.left == 0 {
            r.p = Some(0.0);
        } else {
            self.left -= 1;
        }
        Ok(r)
    }
}

/// One stage of `inferences` inferences with null peers; the time between two requests is
/// one executor step, everything but the VLA's and the robot's own work.
fn executor_steps(inferences: usize, tracer: Tracer, inference: &str) -> Vec<Duration> {
    let text = task_text(1).replace(
        "defaults:\n",
        &format!("defaults:\n  inference: {inference}\n"),
    );
    let graph = compile(&load_bytes("bench.yaml", text.as_bytes()).unwrap().task).unwrap();
    let calls = Arc::new(Mutex::new(Vec::with_capacity(inferences + 1)));
    let vla = NullVla {
        reply: chunk(),
        left: inferences,
        calls: calls.clone(),
    };
    let robot = NullRobot {
        obs: Observation {
            state: graph.robot.home.clone(),
            images: Vec::new(),
        },
        observed: None,
    };
    let rt = tokio::runtime::Builder::new_current_thread()
        .build()
        .unwrap();
    let mut ex = Executor::new(&graph, vla, robot, WallClock::default(), tracer);
    rt.block_on(ex.run(RunInfo::default())).unwrap();
    let calls = calls.lock().unwrap();
    calls.windows(2).map(|w| w[1] - w[0]).collect()
}

fn executor_overhead(c: &mut Criterion) {
    let n = if common::measuring() { 20_000 } else { 10 };
    c.bench_function("executor/1000 inferences, no trace", |b| {
        b.iter(|| executor_steps(1_000, Tracer::new(), "synchronous"))
    });
    record(
        "executor",
        "per inference, no trace sink",
        figures(executor_steps(n, Tracer::new(), "synchronous")),
    );
    let dir = tempfile::tempdir().unwrap();
    let file = JsonlFile::create(&dir.path().join("trace.jsonl")).unwrap();
    record(
        "executor",
        "per inference, JSONL trace file",
        figures(executor_steps(n, Tracer::new().with(file), "synchronous")),
    );
    record(
        "executor",
        "per inference, pipelined, no trace sink",
        figures(executor_steps(n, Tracer::new(), "pipelined")),
    );
}

fn wire_format(c: &mut Criterion) {
    for (label, shape) in [("452 KB", [3, 224, 224]), ("2.76 MB", [480, 640, 3])] {
        let obs = observation(shape);
        let bytes = Bytes::from(wire::encode_observation(&obs, Some("Pick up the kinder")));
        c.bench_function(&format!("wire/encode observation {label}"), |b| {
            b.iter(|| black_box(wire::encode_observation(&obs, Some("Pick up the kinder"))))
        });
        c.bench_function(&format!("wire/decode observation {label}"), |b| {
            b.iter(|| black_box(wire::decode_observation(&bytes).unwrap()))
        });
        timed(
            "wire",
            &format!("encode observation {label}"),
            2_000,
            1,
            || {
                black_box(wire::encode_observation(&obs, Some("Pick up the kinder")));
            },
        );
        timed(
            "wire",
            &format!("decode observation {label}"),
            2_000,
            1,
            || {
                black_box(wire::decode_observation(&bytes).unwrap());
            },
        );
    }
    let reply = chunk();
    let encoded = wire::encode_reply(&reply, &[]);
    timed("wire", "encode reply 50×14", 20_000, 1, || {
        black_box(wire::encode_reply(&reply, &[]));
    });
    timed("wire", "decode reply 50×14", 20_000, 1, || {
        black_box(wire::decode_reply(&encoded, 14).unwrap());
    });
}

/// Whole candy episodes on the simulator, on this thread, with no trace sink.
fn episodes(c: &mut Criterion) {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tasks/candy.yaml");
    let text = std::fs::read(path).unwrap();
    let graph = compile(&load_bytes(path, &text).unwrap().task).unwrap();
    let rt = tokio::runtime::Builder::new_current_thread()
        .build()
        .unwrap();
    for (label, size) in [("8×8 images", 8), ("224×224 images", 224)] {
        let mut seed = 0;
        let mut episode = || {
            let cfg = SimConfig {
                seed,
                image_height: size,
                image_width: size,
                ..SimConfig::default()
            };
            seed += 1;
            let (r, _) = rt
                .block_on(sim::run(
                    &graph,
                    cfg,
                    Tracer::new(),
                    RunInfo::default(),
                    None,
                ))
                .unwrap();
            black_box(r);
        };
        c.bench_function(&format!("sim/candy episode, {label}"), |b| {
            b.iter(&mut episode)
        });
        let n = if common::measuring() { 2_000 } else { 2 };
        let t = Instant::now();
        for _ in 0..n {
            episode();
        }
        record_rate(
            "sim",
            &format!("candy episodes, {label}"),
            n as f64 / t.elapsed().as_secs_f64(),
        );
    }
}

fn main() {
    check_large();
    let mut c = criterion();
    compile_task(&mut c);
    compile_large();
    executor_overhead(&mut c);
    wire_format(&mut c);
    episodes(&mut c);
    c.final_summary();
}
