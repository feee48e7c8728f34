//! `seqrun bench`: studies on the simulator, judged by its ground truth.
//!
//! `stop` compares how late the robot stops after a stage is done, synchronous chunking
//! against pipelined inference; `accuracy` compares fixed time budgets with the completion
//! gate, at the default and at a high noise level. Both run on virtual time, single-threaded,
//! with small camera images (the simulated VLA does not look at them).

use std::path::PathBuf;

use comfy_table::Table;
use serde::Serialize;

use super::display;
use super::{EXIT_INVALID, EXIT_OK, Format, load_and_compile};
use crate::sim::SimConfig;
use crate::study::{self, Outcome, Strategy};

#[derive(Debug, clap::Subcommand)]
pub enum BenchCmd {
    /// Stop latency: synchronous chunking against pipelined inference, over many seeds.
    Stop(StopArgs),
    /// Transition accuracy: fixed time budgets against the completion gate, over many seeds.
    Accuracy(AccuracyArgs),
    /// Control flow under failures and blocked items: the salad with and without recovery,
    /// the candy in listed order against `select: state`.
    Flow(FlowArgs),
    /// Parallel arms: a task with parallel regions against its sequential counterpart,
    /// synchronous and pipelined: makespan, order and ground truth over many seeds.
    Parallel(ParallelArgs),
    /// A fleet on a Ray Serve deployment: throughput and latency for 1 to 8 robots against 1
    /// and 2 replicas, with and without batching, on loopback.
    Fleet(super::bench_fleet::FleetArgs),
}

#[derive(Debug, clap::Args)]
pub struct ParallelArgs {
    /// The task with parallel regions.
    #[arg(default_value = "tasks/candy-dual.yaml")]
    task: PathBuf,
    /// The sequential task that does the same work.
    #[arg(long, default_value = "tasks/candy.yaml")]
    against: PathBuf,
    /// Seeds 0..N.
    #[arg(long, default_value_t = 500)]
    seeds: u64,
    /// JSON instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, clap::Args)]
pub struct FlowArgs {
    /// The directory with salad.yaml, salad-recovery.yaml, candy.yaml and candy-any-order.yaml.
    #[arg(long, default_value = "tasks")]
    tasks: PathBuf,
    /// Seeds 0..N.
    #[arg(long, default_value_t = 500)]
    seeds: u64,
    /// Probability per attempt that a right-arm salad item slips from the gripper.
    #[arg(long, default_value_t = 0.2)]
    fail_rate: f64,
    /// Probability that a sweet is blocked at the start (for up to --block-s seconds).
    #[arg(long, default_value_t = 0.5)]
    block_rate: f64,
    #[arg(long, default_value_t = 20.0)]
    block_s: f64,
    /// JSON instead of tables.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, clap::Args)]
pub struct StopArgs {
    /// Task file.
    task: PathBuf,
    /// Seeds 0..N.
    #[arg(long, default_value_t = 200)]
    seeds: u64,
    /// Actions executed per chunk in synchronous mode (of the simulator's 50).
    #[arg(long, default_value_t = 25)]
    actions_per_chunk: u32,
    /// JSON instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, clap::Args)]
pub struct AccuracyArgs {
    /// Task file.
    task: PathBuf,
    /// Seeds 0..N, for each noise level.
    #[arg(long, default_value_t = 1000)]
    seeds: u64,
    /// Threshold τ of the gate.
    #[arg(long, default_value_t = 0.2)]
    threshold: f64,
    /// Debounce of the debounced gate.
    #[arg(long, default_value_t = 2)]
    debounce: u32,
    /// The evidence gate's error rates (`early`), a row each, without and with its onset
    /// model; the model is fitted from `--calibration-runs` runs on seeds 1000000 onwards,
    /// disjoint from the judged ones.
    #[arg(long, value_delimiter = ',', default_value = "0.003,0.001,0.0001")]
    early: Vec<f64>,
    /// Runs the evidence gate's model is fitted from, per noise level and inference mode.
    #[arg(long, default_value_t = 500)]
    calibration_runs: u64,
    /// JSON instead of a table.
    #[arg(long)]
    json: bool,
}

/// The simulator as the studies use it.
fn base() -> SimConfig {
    SimConfig {
        image_height: 8,
        image_width: 8,
        ..SimConfig::default()
    }
}

fn evaluate_all(
    task: &crate::spec::TaskFile,
    strategies: &[(String, Strategy)],
    cfg: &SimConfig,
    seeds: u64,
) -> Result<Vec<Outcome>, String> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .build()
        .map_err(|e| e.to_string())?;
    rt.block_on(async {
        let mut out = Vec::new();
        for (name, s) in strategies {
            let o = study::evaluate(name, task, s, cfg, 0..seeds)
                .await
                .map_err(|e| e.to_string())?;
            out.push(o);
        }
        Ok(out)
    })
}

fn table(rows: &[Outcome], with_stalls: bool) -> Table {
    let mut header = vec![
        "strategy",
        "early (sequence errors)",
        "late: median (ms)",
        "mean (ms)",
        "p95 (ms)",
    ];
    if with_stalls {
        header.push("stalls");
    }
    header.push("episodes ok");
    header.push("truly done");
    let mut t = display::table(header);
    for r in rows {
        let mut row = vec![
            r.name.clone(),
            format!(
                "{} ({:.2}%)",
                r.early,
                100.0 * r.early as f64 / r.stages.max(1) as f64
            ),
            format!("{:.0}", r.late_median_ms),
            format!("{:.0}", r.late_mean_ms),
            format!("{:.0}", r.late_p95_ms),
        ];
        if with_stalls {
            row.push(r.stalls.to_string());
        }
        row.push(format!("{}/{}", r.succeeded, r.episodes));
        row.push(format!("{}/{}", r.truly_done, r.episodes));
        t.add_row(row);
    }
    t
}

#[derive(Serialize)]
struct Column<'a> {
    noise: &'a str,
    sim: SimConfig,
    strategies: Vec<Outcome>,
}

pub fn bench(cmd: BenchCmd) -> u8 {
    match cmd {
        BenchCmd::Stop(a) => stop(a),
        BenchCmd::Accuracy(a) => accuracy(a),
        BenchCmd::Flow(a) => flow(a),
        BenchCmd::Parallel(a) => parallel(a),
        BenchCmd::Fleet(a) => super::bench_fleet::fleet(a),
    }
}

#[derive(Serialize)]
struct ParallelRow {
    task: String,
    inference: &'static str,
    #[serde(flatten)]
    outcome: study::FlowOutcome,
    /// Median makespan against the sequential task's, in the same inference mode.
    makespan_ratio: f64,
}

fn parallel(a: ParallelArgs) -> u8 {
    if a.seeds == 0 {
        eprintln!("error: --seeds must be at least 1");
        return EXIT_INVALID;
    }
    let Ok((dual, _)) = load_and_compile(&a.task, Format::Full) else {
        return EXIT_INVALID;
    };
    let Ok((seq, _)) = load_and_compile(&a.against, Format::Full) else {
        return EXIT_INVALID;
    };
    let rt = match tokio::runtime::Builder::new_current_thread().build() {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("error: {e}");
            return EXIT_INVALID;
        }
    };
    let cfg = base();
    let mut rows: Vec<ParallelRow> = Vec::new();
    for (mode, inference) in [
        ("synchronous", crate::spec::Inference::Synchronous),
        ("pipelined", crate::spec::Inference::Pipelined),
    ] {
        let mut baseline = None;
        for (path, task) in [(&a.against, &seq.task), (&a.task, &dual.task)] {
            let mut t = task.clone();
            t.defaults.inference = inference;
            t.for_each_subtask_mut(|s| s.settings.inference = None);
            let name = path.display().to_string();
            let outcome = match rt.block_on(study::evaluate_flow(&name, &t, &cfg, 0..a.seeds, true))
            {
                Ok(r) => r,
                Err(e) => {
                    eprintln!("error: {e}");
                    return EXIT_INVALID;
                }
            };
            let base_median = *baseline.get_or_insert(outcome.makespan_median_s);
            rows.push(ParallelRow {
                task: name,
                inference: mode,
                makespan_ratio: if base_median > 0.0 {
                    outcome.makespan_median_s / base_median
                } else {
                    0.0
                },
                outcome,
            });
        }
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows).expect("JSON"));
        return EXIT_OK;
    }
    let mut t = display::table(vec![
        "task",
        "inference",
        "completed",
        "truly done",
        "sequence errors",
        "order errors",
        "unowned moves",
        "makespan median (s)",
        "p95 (s)",
        "× sequential",
    ]);
    for r in &rows {
        let o = &r.outcome;
        t.add_row(vec![
            r.task.clone(),
            r.inference.to_owned(),
            format!("{}/{}", o.completed, o.episodes),
            format!("{}/{}", o.truly_done, o.episodes),
            o.sequence_errors.to_string(),
            o.order_errors.to_string(),
            o.unowned_moves.to_string(),
            format!("{:.1}", o.makespan_median_s),
            format!("{:.1}", o.makespan_p95_s),
            format!("{:.2}", r.makespan_ratio),
        ]);
    }
    println!(
        "parallel arms, seeds 0..{}, default simulator settings",
        a.seeds
    );
    println!("{t}");
    println!(
        "order errors: runs whose work was truly done out of the task's order (each branch's own \
         order in a parallel region); unowned moves: control steps that moved an arm no stage \
         being worked on owned; × sequential: median makespan against the sequential task's in \
         the same inference mode"
    );
    EXIT_OK
}

#[derive(Serialize)]
struct FlowStudy {
    what: &'static str,
    sim: SimConfig,
    rows: Vec<study::FlowOutcome>,
}

fn flow(a: FlowArgs) -> u8 {
    if a.seeds == 0
        || !(0.0..=1.0).contains(&a.fail_rate)
        || !(0.0..=1.0).contains(&a.block_rate)
        || a.block_s.is_nan()
        || a.block_s < 0.0
    {
        eprintln!(
            "error: --seeds must be at least 1, --fail-rate and --block-rate in [0, 1], \
             --block-s at least 0"
        );
        return EXIT_INVALID;
    }
    let mut tasks = Vec::new();
    for name in ["salad", "salad-recovery", "candy", "candy-any-order"] {
        let path = a.tasks.join(format!("{name}.yaml"));
        let Ok((loaded, _)) = load_and_compile(&path, Format::Full) else {
            return EXIT_INVALID;
        };
        tasks.push(loaded.task);
    }
    let [salad, recovery, candy, any] = &tasks[..] else {
        unreachable!("four tasks were loaded")
    };
    let slipping = SimConfig {
        fail_rate: a.fail_rate,
        fail_on: ["meatball", "chicken", "tomato", "sauce"]
            .map(String::from)
            .to_vec(),
        ..base()
    };
    let blocking = SimConfig {
        block_rate: a.block_rate,
        block_s: a.block_s,
        ..base()
    };
    let listed = study::select_listed(any);
    let studies = [
        (
            "salad: right-arm items slip",
            &slipping,
            vec![("salad (no recovery)", salad), ("salad-recovery", recovery)],
        ),
        (
            "candy: sweets blocked for a while",
            &blocking,
            vec![
                ("candy (fixed order)", candy),
                ("candy-any-order, select: listed", &listed),
                ("candy-any-order, select: state", any),
            ],
        ),
    ];
    let rt = match tokio::runtime::Builder::new_current_thread().build() {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("error: {e}");
            return EXIT_INVALID;
        }
    };
    let mut out = Vec::new();
    for (what, cfg, rows) in studies {
        let mut done = Vec::new();
        for (name, task) in rows {
            match rt.block_on(study::evaluate_flow(name, task, cfg, 0..a.seeds, false)) {
                Ok(r) => done.push(r),
                Err(e) => {
                    eprintln!("error: {e}");
                    return EXIT_INVALID;
                }
            }
        }
        out.push(FlowStudy {
            what,
            sim: cfg.clone(),
            rows: done,
        });
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&out).expect("JSON"));
        return EXIT_OK;
    }
    for s in &out {
        let detail = if s.sim.fail_rate > 0.0 {
            format!("slip rate {} per attempt", s.sim.fail_rate)
        } else {
            format!(
                "block rate {}, for up to {} s",
                s.sim.block_rate, s.sim.block_s
            )
        };
        println!("{}, {detail}, seeds 0..{}", s.what, a.seeds);
        println!("{}\n", flow_table(&s.rows));
    }
    println!(
        "completed: runs that ended in success; truly done: every item done by ground truth; \
         makespan: virtual time per run (median over all runs; median and mean over completed \
         ones); wrong decisions: rules or selections ground truth would have taken otherwise"
    );
    EXIT_OK
}

fn flow_table(rows: &[study::FlowOutcome]) -> Table {
    let mut t = display::table(vec![
        "task",
        "completed",
        "truly done",
        "sequence errors",
        "makespan median (s)",
        "completed: median (s)",
        "mean (s)",
        "timeouts",
        "slipped / recovered",
        "prompted while blocked",
        "decisions (wrong)",
    ]);
    for r in rows {
        t.add_row(vec![
            r.name.clone(),
            format!("{}/{}", r.completed, r.episodes),
            format!("{}/{}", r.truly_done, r.episodes),
            r.sequence_errors.to_string(),
            format!("{:.1}", r.makespan_median_s),
            format!("{:.1}", r.completed_makespan_median_s),
            format!("{:.1}", r.completed_makespan_mean_s),
            r.timeouts.to_string(),
            format!("{} / {}", r.slipped, r.recovered),
            r.prompted_blocked.to_string(),
            format!("{} ({})", r.decisions, r.wrong_decisions),
        ]);
    }
    t
}

fn stop(a: StopArgs) -> u8 {
    let Ok((loaded, _)) = load_and_compile(&a.task, Format::Full) else {
        return EXIT_INVALID;
    };
    if a.seeds == 0 || a.actions_per_chunk == 0 {
        eprintln!("error: --seeds and --actions-per-chunk must be at least 1");
        return EXIT_INVALID;
    }
    let cfg = base();
    let strategies = study::stop_latency_strategies(&loaded.task, a.actions_per_chunk);
    let rows = match evaluate_all(&loaded.task, &strategies, &cfg, a.seeds) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: {e}");
            return EXIT_INVALID;
        }
    };
    if a.json {
        let col = Column {
            noise: "default",
            sim: cfg,
            strategies: rows,
        };
        println!("{}", serde_json::to_string_pretty(&col).expect("JSON"));
        return EXIT_OK;
    }
    println!(
        "stop latency: from a stage's work truly done to the robot's stop, `{}`, seeds 0..{}",
        loaded.task.task, a.seeds
    );
    println!(
        "(simulator: inference {} ms, control {} Hz, chunks of {}, noise {})",
        cfg.inference_ms, cfg.control_hz, cfg.horizon, cfg.noise
    );
    println!("{}", table(&rows, false));
    if let [s, p] = &rows[..] {
        if p.late_median_ms > 0.0 {
            println!(
                "median: {:.1}× lower with pipelining; p95: {:.1}× lower",
                s.late_median_ms / p.late_median_ms,
                s.late_p95_ms / p.late_p95_ms.max(f64::MIN_POSITIVE)
            );
        }
    }
    EXIT_OK
}

fn accuracy(a: AccuracyArgs) -> u8 {
    let Ok((loaded, _)) = load_and_compile(&a.task, Format::Full) else {
        return EXIT_INVALID;
    };
    if a.seeds == 0
        || a.calibration_runs == 0
        || a.debounce == 0
        || !(0.0..=1.0).contains(&a.threshold)
        || a.early.iter().any(|e| !(*e > 0.0 && *e <= 0.5))
    {
        eprintln!(
            "error: --seeds, --calibration-runs and --debounce must be at least 1, --threshold in \
             [0, 1], --early in (0, 0.5]"
        );
        return EXIT_INVALID;
    }
    let default = base();
    let high = study::high_noise(&default);
    let mut columns = Vec::new();
    let rt = match tokio::runtime::Builder::new_current_thread().build() {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("error: {e}");
            return EXIT_INVALID;
        }
    };
    // The paper's own signal quality: `p` as SeqVLA-J's head gives it (Table I).
    let paper = SimConfig {
        p_models: crate::sim::preset("seqvla-j").expect("a built-in preset"),
        preset: Some("seqvla-j".into()),
        ..default.clone()
    };
    for (noise, cfg) in [("default", default), ("high", high), ("seqvla-j", paper)] {
        let mut strategies =
            study::accuracy_strategies(&loaded.task, &cfg, a.threshold, a.debounce);
        // The evidence gate, its model fitted per noise level and inference mode from runs
        // on other seeds.
        for (mode, inference) in [
            ("", crate::spec::Inference::Synchronous),
            (", pipelined", crate::spec::Inference::Pipelined),
        ] {
            let calibration = 1_000_000..1_000_000 + a.calibration_runs;
            match rt.block_on(study::calibrate(
                &loaded.task,
                &cfg,
                inference,
                calibration,
                20,
            )) {
                Ok(fit) => {
                    for &early in &a.early {
                        strategies.push((
                            format!("evidence early={early}{mode}"),
                            Strategy::Evidence {
                                gate: fit.gate(early),
                                inference,
                            },
                        ));
                    }
                    for &early in &a.early {
                        strategies.push((
                            format!("evidence+onset early={early}{mode}"),
                            Strategy::Evidence {
                                gate: fit.onset_gate(early),
                                inference,
                            },
                        ));
                    }
                }
                Err(e) => {
                    eprintln!("error: {e}");
                    return EXIT_INVALID;
                }
            }
        }
        match evaluate_all(&loaded.task, &strategies, &cfg, a.seeds) {
            Ok(rows) => columns.push(Column {
                noise,
                sim: cfg,
                strategies: rows,
            }),
            Err(e) => {
                eprintln!("error: {e}");
                return EXIT_INVALID;
            }
        }
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&columns).expect("JSON"));
        return EXIT_OK;
    }
    for c in &columns {
        let preset = c.sim.preset.as_ref().map_or(String::new(), |p| {
            format!(", `p` as the {p} preset models it")
        });
        println!(
            "transition accuracy, `{}`, {} noise (σ = {}, spurious dips {}%{preset}), seeds 0..{}",
            loaded.task.task,
            c.noise,
            c.sim.noise,
            c.sim.dip_rate * 100.0,
            a.seeds
        );
        println!("{}\n", table(&c.strategies, true));
    }
    println!(
        "early: stages left before their work was done; late: from done to the robot's stop; \
         stalls: stages that ran into their timeout"
    );
    EXIT_OK
}
