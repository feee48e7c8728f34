//! The evidence gate: its model fitted from simulated traces, its stated error rate and bound
//! checked on streams drawn from that model (seeded), and the whole path a user takes: record
//! runs that go on past done, `seqrun sweep --fit-gate`, paste the block, run.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use seqrun::analysis::evidence::Fit;
use seqrun::exec::Gate;
use seqrun::exec::gate::Evidence;
use seqrun::sim::SimConfig;
use seqrun::spec::{EvidenceGate, Inference, load_path};
use seqrun::study;
use seqrun::trace::GateDecision;

use crate::common::BIN;

/// The high-noise simulator of `bench accuracy`.
fn high() -> SimConfig {
    study::high_noise(&SimConfig {
        image_height: 8,
        image_width: 8,
        ..SimConfig::default()
    })
}

/// The model `bench accuracy` fits for pipelined inference at high noise, on its seeds.
fn fitted() -> Fit {
    let task = load_path("tasks/candy.yaml".as_ref()).unwrap().task;
    let rt = tokio::runtime::Builder::new_current_thread()
        .build()
        .unwrap();
    rt.block_on(study::calibrate(
        &task,
        &high(),
        Inference::Pipelined,
        1_000_000..1_000_020,
        20,
    ))
    .unwrap()
}

/// A `p` drawn from a histogram: a bin by its weight, then uniform within it.
fn draw(rng: &mut ChaCha8Rng, hist: &[f64]) -> f64 {
    let total: f64 = hist.iter().sum();
    let mut u = rng.random::<f64>() * total;
    for (k, w) in hist.iter().enumerate() {
        if u < *w {
            return (k as f64 + rng.random::<f64>()) / hist.len() as f64;
        }
        u -= w;
    }
    1.0 - 1e-9
}

/// `count` of `streams` is at most the fraction `early` of them, with three standard
/// deviations of slack for the draw.
fn at_most_early(count: usize, streams: usize, early: f64, what: &str) {
    let bound = early * streams as f64;
    let slack = 3.0 * (bound * (1.0 - early)).sqrt();
    assert!(
        count as f64 <= bound + slack,
        "early {early}: {count} of {streams} {what}"
    );
}

fn replies_to_complete(gate: &EvidenceGate, stream: impl Iterator<Item = f64>) -> Option<usize> {
    let mut g = Gate::evidence(gate, std::time::Duration::ZERO);
    stream
        .enumerate()
        .find(|(_, p)| g.observe(*p, std::time::Duration::from_secs(1)) == GateDecision::Complete)
        .map(|(i, _)| i + 1)
}

#[test]
fn work_in_progress_completes_within_the_horizon_no_more_often_than_early_says() {
    let fit = fitted();
    assert!(fit.from_truth);
    for early in [0.05, 0.01] {
        let gate = fit.gate(early);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let streams = 20_000;
        let completed = (0..streams)
            .filter(|_| {
                let ps: Vec<f64> = (0..gate.horizon)
                    .map(|_| draw(&mut rng, &gate.progress))
                    .collect();
                replies_to_complete(&gate, ps.into_iter()).is_some()
            })
            .count();
        // Lorden: at most `early` of them.
        at_most_early(completed, streams, early, "streams in progress completed");
    }
}

#[test]
fn done_work_completes_within_the_bound_the_gate_states() {
    let fit = fitted();
    let gate = fit.gate(0.001);
    let e = Evidence::new(&gate);
    let bound = e.done_replies_bound().expect("the phases differ");
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let n = 5_000;
    let mut total = 0usize;
    for _ in 0..n {
        let stream = std::iter::repeat_with(|| draw(&mut rng, &gate.done)).take(10_000);
        total += replies_to_complete(&gate, stream).expect("done work completes");
    }
    let mean = total as f64 / n as f64;
    assert!(mean <= bound, "mean {mean} replies, stated bound {bound}");
    // A steady done `p` completes in exactly the replies the gate says.
    let steady = 0.01;
    let want = e.replies_to_complete(steady).unwrap() as usize;
    assert_eq!(
        replies_to_complete(&gate, std::iter::repeat_n(steady, 100)),
        Some(want)
    );
    // A steady in-progress `p` never does.
    assert_eq!(
        replies_to_complete(&gate, std::iter::repeat_n(0.97, 100_000)),
        None
    );
}

/// A stream drawn from an onset model itself: `D` from `onset` (its last weight spread with
/// the geometric tail the gate assumes, then "later"), replies before it from the part of the
/// work they are in, after it from `done`; the robot works after every reply. The replies,
/// and `D`.
fn onset_stream(rng: &mut ChaCha8Rng, gate: &EvidenceGate) -> (Vec<f64>, usize) {
    let len = gate.onset.len();
    let total: f64 = gate.onset.iter().sum();
    let mut u = rng.random::<f64>() * total;
    let mut d = gate.onset.iter().position(|w| {
        u -= w;
        u < 0.0
    });
    if d.is_none_or(|d| d == len - 1) {
        // The tail: hazard 1 / len for len replies, then later than the model looks.
        d = (0..len)
            .find(|_| rng.random::<f64>() < 1.0 / len as f64)
            .map(|k| len - 1 + k);
    }
    let k = gate.parts.len();
    let n_total = d.map_or(3 * len, |d| d + 200);
    let ps = (0..n_total)
        .map(|n| match d {
            Some(d) if n >= d => draw(rng, &gate.done),
            Some(d) => draw(rng, &gate.parts[(n * k / d).min(k - 1)]),
            None => draw(rng, &gate.progress),
        })
        .collect();
    (ps, d.unwrap_or(usize::MAX))
}

#[test]
fn onset_gate_on_streams_of_its_model_is_early_no_more_often_than_early_says() {
    let fit = fitted();
    assert_eq!(fit.parts.len(), seqrun::analysis::evidence::PARTS);
    for early in [0.05, 0.01] {
        let gate = fit.onset_gate(early);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let streams = 4_000;
        let mut completed_early = 0;
        for _ in 0..streams {
            let (ps, d) = onset_stream(&mut rng, &gate);
            let mut g = Gate::evidence(&gate, std::time::Duration::ZERO);
            let t = std::time::Duration::from_secs(1);
            // Reply n's observation follows n worked replies, as in synchronous mode; the
            // first one is of the start.
            let at = ps
                .iter()
                .enumerate()
                .position(|(n, p)| g.replay(*p, t, n > 0) == GateDecision::Complete);
            if at.is_some_and(|n| n < d) {
                completed_early += 1;
            }
        }
        // At each completion the posterior of work in progress is at most `early`, so early
        // completions are at most `early` of the streams.
        at_most_early(
            completed_early,
            streams,
            early,
            "streams completed before done",
        );
    }
}

#[test]
fn onset_gate_completes_done_work_within_the_bound_it_states() {
    let fit = fitted();
    let gate = fit.onset_gate(0.001);
    let e = Evidence::new(&gate);
    let bound = e.done_replies_bound().expect("the phases differ");
    let (prefix, far) = e.onset_prefix();
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    let n = 2_000;
    let mut total = 0usize;
    for _ in 0..n {
        let mut g = prefix.clone();
        let got = (1..=10_000).find(|_| g.observe(draw(&mut rng, &gate.done)));
        total += got.expect("done work completes") as usize;
    }
    let mean = total as f64 / n as f64;
    assert!(mean <= bound, "mean {mean} replies, stated bound {bound}");
    // A steady done `p` after the prefix completes in exactly the replies the gate states,
    // and a stream that stays far from done never completes.
    let steady = 0.01;
    let want = e.replies_when_done(steady).unwrap();
    let mut g = prefix.clone();
    assert_eq!((1..=100).find(|_| g.observe(steady)), Some(want));
    let mut g = prefix;
    assert!((0..2_000).all(|_| !g.observe(far)));
}

#[test]
fn fit_gate_from_recorded_runs_gives_a_block_a_task_file_takes() {
    let dir = tempfile::tempdir().unwrap();
    let mut traces = Vec::new();
    for seed in 0..4 {
        let trace = dir.path().join(format!("cal{seed}.jsonl"));
        let o = std::process::Command::new(BIN)
            .args([
                "tasks/candy.yaml",
                "-q",
                "--completion",
                "budget=8",
                "--sim-noise",
                "0.15",
                "--sim-dip-rate",
                "0.05",
                "--seed",
                &(100 + seed).to_string(),
                "--trace",
                trace.to_str().unwrap(),
            ])
            .output()
            .unwrap();
        assert!(o.status.success());
        traces.push(trace.to_str().unwrap().to_owned());
    }
    // Without and with the onset model.
    for onset in [false, true] {
        let mut args = vec!["sweep".to_owned(), "--fit-gate".to_owned()];
        if onset {
            args.push("--onset".to_owned());
        }
        args.extend(traces.iter().cloned());
        let o = std::process::Command::new(BIN)
            .args(&args)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let out = String::from_utf8(o.stdout).unwrap();
        assert!(out.contains("← recommended"), "{out}");
        let block = &out[out.find("gate:\n").expect("a gate block")..];
        assert!(
            block.starts_with("gate:\n  kind: evidence\n  early: "),
            "{block}"
        );
        assert_eq!(block.contains("\n  onset: ["), onset, "{block}");
        assert_eq!(block.contains("\n  parts:\n    - ["), onset, "{block}");
        // Into the defaults of a copy of candy: it loads and runs.
        let indented: String = block.lines().map(|l| format!("  {l}\n")).collect();
        let task = crate::common::candy_with(dir.path(), indented.trim_end());
        let o = std::process::Command::new(BIN)
            .args(["check", &task])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let trace = dir.path().join("run.jsonl");
        let o = std::process::Command::new(BIN)
            .args([
                &task,
                "-q",
                "--sim-noise",
                "0.15",
                "--sim-dip-rate",
                "0.05",
                "--seed",
                "3",
                "--trace",
                trace.to_str().unwrap(),
            ])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let ev = crate::common::events(&trace);
        // Every inference says the evidence (with the onset model: the log-odds of done); a
        // stage completes on a reply whose evidence reached the boundary, never before.
        let gate = match load_path(task.as_ref()).unwrap().task.defaults.gate {
            Some(seqrun::spec::GateSpec::Evidence(g)) => g,
            other => panic!("{other:?}"),
        };
        assert_eq!(gate.onset.is_empty(), !onset);
        let boundary = Evidence::new(&gate).boundary();
        for e in ev.iter().filter(|e| e["event"] == "inference") {
            let s = e["evidence"].as_f64().expect("evidence on every inference");
            assert_eq!(e["gate"] == "complete", s >= boundary - 1e-5, "{e}");
        }
        assert_eq!(ev.last().unwrap()["outcome"], "success");
    }
}

/// `seqrun check TASK --format short` rejects the task (exit 2): its diagnostics.
fn check_fails(task: &str) -> String {
    let o = std::process::Command::new(BIN)
        .args(["check", task, "--format", "short"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn a_bad_gate_is_located() {
    let dir = tempfile::tempdir().unwrap();
    let task = crate::common::candy_with(
        dir.path(),
        "  gate: {kind: evidence, early: 0.7, progress: [1, 2], done: [1, 2, 3]}",
    );
    let err = check_fails(&task);
    assert!(err.contains(&format!("{task}:10:")), "{err}");
    assert!(
        err.contains("`early` must be more than 0 and at most 0.5"),
        "{err}"
    );
    assert!(err.contains("`done` has 3 bins and `progress` 2"), "{err}");
    let task = crate::common::candy_with(
        dir.path(),
        "  gate: {kind: evidence, early: 0.01, progress: [1, 2], done: [2, 1], parts: [[1, 2]]}",
    );
    let err = check_fails(&task);
    assert!(err.contains(&format!("{task}:10:")), "{err}");
    assert!(err.contains("`parts` needs `onset`"), "{err}");
    let task = crate::common::candy_with(
        dir.path(),
        "  gate: {kind: evidence, early: 0.01, progress: [1, 2], done: [2, 1], onset: [1, 1], \
         parts: [[1, 2], [1, 2, 3]]}",
    );
    let err = check_fails(&task);
    assert!(
        err.contains("this `parts` histogram has 3 bins and `done` 2"),
        "{err}"
    );
}

/// Runs a shipped task on the simulator with the `seqvla-j` preset on seeds 1..=n and
/// analyses the traces as `seqrun analyze` does.
fn preset_analysis(task: &str, n: u64) -> seqrun::analysis::analyze::Analysis {
    let graph = seqrun::compile::compile(&load_path(task.as_ref()).unwrap().task).unwrap();
    let rt = tokio::runtime::Builder::new_current_thread()
        .build()
        .unwrap();
    let traces: Vec<Vec<seqrun::trace::Event>> = (1..=n)
        .map(|seed| {
            let memory = seqrun::trace::Memory::default();
            let tracer = seqrun::trace::Tracer::new().with(memory.clone());
            let cfg = SimConfig {
                seed,
                p_models: seqrun::sim::preset("seqvla-j").unwrap(),
                preset: Some("seqvla-j".into()),
                ..SimConfig::default()
            };
            rt.block_on(seqrun::sim::run(
                &graph,
                cfg,
                tracer,
                seqrun::exec::RunInfo::default(),
                None,
            ))
            .unwrap();
            memory.events()
        })
        .collect();
    seqrun::analysis::analyze::analyze(&traces, seqrun::analysis::analyze::Options::default())
}

#[test]
fn the_seqvla_j_preset_reproduces_table_i_per_stage() {
    // Table I of the paper, SeqVLA-J: entropy of `p` (10 bins, bits) and KS between the
    // execution and completion phases.
    let table = [
        ("gummies", 0.64, 0.52),
        ("kinder", 0.79, 0.72),
        ("snickers", 0.67, 0.85),
        ("lollipop", 0.67, 0.80),
    ];
    let a = preset_analysis("tasks/candy.yaml", 300);
    assert_eq!(a.stages.len(), 6);
    for s in &a.stages {
        let name = s.stage.split('#').next().unwrap();
        let (_, entropy, ks) = table.iter().find(|t| t.0 == name).unwrap();
        let got_ks = s.ks.unwrap();
        assert!(
            (s.entropy - entropy).abs() <= 0.05 && (got_ks - ks).abs() <= 0.05,
            "{}: entropy {:.3} (paper {entropy}), KS {got_ks:.3} (paper {ks})",
            s.stage,
            s.entropy
        );
    }
    let salad = preset_analysis("tasks/salad.yaml", 300);
    let o = &salad.overall;
    assert!(
        (o.entropy - 0.76).abs() <= 0.05 && (o.ks.unwrap() - 0.75).abs() <= 0.05,
        "salad overall: entropy {:.3} (paper 0.76), KS {:.3} (paper 0.75)",
        o.entropy,
        o.ks.unwrap()
    );
}
