//! The completion detector on the simulator, end to end with no robot: record simulated
//! episodes as a LeRobot dataset → `head fit --detector` → candy gated by the detector on
//! seeds it was not fitted on, synchronous and pipelined; the fit is deterministic for a seed;
//! `check` reports every detector file that cannot serve a stage, at the line naming it.

use std::path::{Path, PathBuf};

use crate::common::{candy_with, events, seqrun};

/// A dataset of 5 simulated candy runs (seeds 100–104) at 8×8 pixels, and a detector fitted on
/// it, shared by the tests of this module (fitted once).
fn fitted() -> &'static (tempfile::TempDir, String) {
    static FITTED: std::sync::OnceLock<(tempfile::TempDir, String)> = std::sync::OnceLock::new();
    FITTED.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let ds = dir.path().join("ds");
        let o = seqrun(&[
            "sim",
            "record",
            "tasks/candy.yaml",
            "--episodes",
            "5",
            "--seed",
            "100",
            "--sim-image",
            "8x8",
            "--lerobot",
            ds.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let report = fit(&ds, &dir.path().join("det.safetensors"), "7");
        (dir, report)
    })
}

/// The small network at 8×8 pixels, 6 epochs, this seed.
fn fit(ds: &Path, out: &Path, seed: &str) -> String {
    fit_with(
        ds,
        out,
        &["--image", "8x8", "--epochs", "6", "--seed", seed],
    )
}

/// `seqrun head fit DS --detector OPTIONS --no-state -o OUT`, which must succeed: its report.
fn fit_with(ds: &Path, out: &Path, options: &[&str]) -> String {
    let (ds, out) = (ds.to_str().unwrap(), out.to_str().unwrap());
    // The simulated arm only drifts: its state says nothing about the work.
    let args: Vec<&str> = ["head", "fit", ds, "--detector"]
        .into_iter()
        .chain(options.iter().copied())
        .chain(["--no-state", "-o", out])
        .collect();
    let o = seqrun(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// The held-out overall KS of a fit's report (columns: split, prompt, frames, loss,
/// accuracy, entropy, KS).
fn held_out_ks(report: &str) -> f64 {
    let held = report
        .lines()
        .find(|l| l.contains("held-out") && l.contains("overall"))
        .expect("a held-out overall row");
    let cells: Vec<&str> = held.split(['│', '┆']).map(str::trim).collect();
    cells[cells.len() - 2].parse().unwrap()
}

fn detector_path() -> PathBuf {
    fitted().0.path().join("det.safetensors")
}

#[test]
fn the_fit_reports_table_i_per_prompt_on_held_out_episodes_and_is_deterministic() {
    let (dir, report) = fitted();
    // Every prompt of candy, for the training and the held-out episodes, and overall.
    for prompt in [
        "Pick up the gummies",
        "Pick up the kinder",
        "Pick up the snickers",
        "Pick up the lollipop",
    ] {
        for split in ["train", "held-out"] {
            assert!(
                report
                    .lines()
                    .any(|l| l.contains(split) && l.contains(prompt)),
                "{split} {prompt}: {report}"
            );
        }
    }
    let ks = held_out_ks(report);
    assert!(ks >= 0.9, "held-out KS {ks}: {report}");
    assert!(report.contains("labels: "), "{report}");
    // The same data and seed give the same file, byte for byte; another seed another one.
    let again = dir.path().join("again.safetensors");
    fit(&dir.path().join("ds"), &again, "7");
    let a = std::fs::read(detector_path()).unwrap();
    assert!(
        a == std::fs::read(&again).unwrap(),
        "the fit is not deterministic"
    );
    let other = dir.path().join("other.safetensors");
    fit(&dir.path().join("ds"), &other, "8");
    assert!(a != std::fs::read(&other).unwrap());
}

/// `seqrun head fit DS --detector --image 8x8 --epochs 1 OPTIONS -o OUT`, as it ends.
fn fit_once(ds: &str, out: &str, options: &[&str]) -> std::process::Output {
    let args: Vec<&str> = [
        "head",
        "fit",
        ds,
        "--detector",
        "--image",
        "8x8",
        "--epochs",
        "1",
    ]
    .into_iter()
    .chain(options.iter().copied())
    .chain(["-o", out])
    .collect();
    crate::common::seqrun(&args)
}

#[test]
fn a_fit_can_read_the_first_state_values_only_and_not_more_than_there_are() {
    // candy's simulated robot reports 14 state values; a detector fitted on the first 3 reads 3.
    let (dir, _) = fitted();
    let ds = dir.path().join("ds");
    let out = dir.path().join("first3.safetensors");
    let (ds, out) = (ds.to_str().unwrap(), out.to_str().unwrap());
    let fit_first = |n: &str| fit_once(ds, out, &["--state-dims", n]);
    let o = fit_first("3");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let det = seqrun::signal::Detector::load(std::path::Path::new(out)).unwrap();
    assert_eq!(det.config().state_dim, 3);
    // More than the dataset has: refused before fitting, saying how many there are.
    let o = fit_first("15");
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("--state-dims 15: the dataset's frames have 14 state values"),
        "{err}"
    );
}

#[test]
fn a_fit_of_an_ensemble_writes_its_members_and_their_rule_and_refuses_a_count_out_of_range() {
    let (dir, _) = fitted();
    let ds = dir.path().join("ds");
    let out = dir.path().join("two.safetensors");
    let (ds, out) = (ds.to_str().unwrap(), out.to_str().unwrap());
    let o = fit_once(ds, out, &["--members", "2", "--combine", "median"]);
    let said = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        said.contains("2 networks, seeds 0–1, combined by `median`"),
        "{said}"
    );
    let det = seqrun::signal::Detector::load(Path::new(out)).unwrap();
    assert_eq!(det.config().members, 2);
    assert_eq!(
        det.config().combine,
        seqrun::signal::detector::Combine::Median
    );
    assert_eq!(det.nets().len(), 2);
    // Member 1 is the network a fit of one with seed 1 gives.
    let one = dir.path().join("seed1.safetensors");
    let o = fit_once(ds, one.to_str().unwrap(), &["--seed", "1"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let alone = seqrun::signal::Detector::load(&one).unwrap();
    let flat = |n: &seqrun::signal::detector::Net| {
        n.params
            .iter()
            .flat_map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap())
            .collect::<Vec<f32>>()
    };
    assert_eq!(flat(&det.nets()[1]), flat(&alone.nets()[0]));
    for (options, says) in [
        (&["--members", "0"][..], "--members between 1 and 16"),
        (&["--members", "17"][..], "--members between 1 and 16"),
        (
            &["--combine", "mean"][..],
            "`mean` is not a combination: `all` or `median`",
        ),
    ] {
        let o = fit_once(ds, out, options);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{options:?}: {err}");
        assert!(err.contains(says), "{options:?}: {err}");
    }
}

#[test]
fn a_fit_with_shifted_images_says_so_and_refuses_a_shift_it_cannot_make() {
    let (dir, _) = fitted();
    let ds = dir.path().join("ds");
    let out = dir.path().join("shifted.safetensors");
    let report = dir.path().join("shifted.json");
    let (ds, out) = (ds.to_str().unwrap(), out.to_str().unwrap());
    let o = fit_once(
        ds,
        out,
        &["--shift", "2", "--report", report.to_str().unwrap()],
    );
    let said = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        said.contains("seed 0, images shifted by up to 2 pixels"),
        "{said}"
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(json["shift_px"], 2);
    // What it computes is an ordinary detector's: it loads and reads the same cameras.
    let det = seqrun::signal::Detector::load(Path::new(out)).unwrap();
    assert_eq!(det.config().input, [8, 8]);
    let o = fit_once(ds, out, &["--shift", "8"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("--shift: a shift of 8 pixels does not fit in an input of 8x8"),
        "{err}"
    );
}

#[test]
fn a_fit_can_read_chosen_state_values_and_reads_those_when_it_gates() {
    // Values 5 and 2 of candy's 14, in that order: the detector says so in its file, needs a
    // state of at least 6 values, and scores an observation from those two alone.
    let (dir, _) = fitted();
    let ds = dir.path().join("ds");
    let out = dir.path().join("picked.safetensors");
    let (ds, out) = (ds.to_str().unwrap(), out.to_str().unwrap());
    let o = fit_once(ds, out, &["--state-index", "5,2"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let det = seqrun::signal::Detector::load(std::path::Path::new(out)).unwrap();
    let cfg = det.config();
    assert_eq!(
        (cfg.state_dim, cfg.state_index.clone()),
        (2, Some(vec![5, 2]))
    );
    assert_eq!(cfg.state_values(), 6);
    let state: Vec<f32> = (0..14).map(|i| i as f32).collect();
    assert_eq!(cfg.read_state(&state), [5.0, 2.0]);
    // Only the values it names count: changing another one leaves `p` as it was.
    let pixels = vec![128u8; 3 * 8 * 8];
    let images: Vec<seqrun::signal::detector::ImageRef<'_>> = cfg
        .cameras
        .iter()
        .map(|name| seqrun::signal::detector::ImageRef {
            name,
            shape: &[3, 8, 8],
            data: &pixels,
        })
        .collect();
    let prompt = cfg.prompts[0].clone();
    let p = |state: &[f32]| det.score(state, &images, &prompt).map(|s| s.p);
    // At the values' fitted means, where `p` moves (far from them it saturates).
    let (mean, std) = (&cfg.state_mean, &cfg.state_std);
    let mut base = vec![0.0f32; 14];
    (base[5], base[2]) = (mean[0], mean[1]);
    let mut other = base.clone();
    other[7] = 100.0;
    assert_eq!(p(&base).unwrap(), p(&other).unwrap());
    let moved = [-3.0f32, -1.0, 1.0, 3.0].iter().any(|&k| {
        let mut s = base.clone();
        s[5] += k * std[0];
        p(&s).unwrap() != p(&base).unwrap()
    });
    assert!(moved, "value 5 changes nothing");
    let err = p(&state[..5]).unwrap_err().to_string();
    assert!(err.contains("reads 6 values, found 5"), "{err}");
    // `seqrun check`: a task whose robot reports enough values takes it; one that names a
    // value past what the robot reports (here a copy of the file whose index says 20) is
    // refused at the line naming it.
    let (code, said) = check(&crate::common::candy_with(
        dir.path(),
        &format!("  detector: {out}"),
    ));
    assert_eq!(code, Some(0), "{said}");
    let mut far = cfg.clone();
    far.state_index = Some(vec![20, 2]);
    let nets = det.nets().to_vec();
    let far_path = dir.path().join("far.safetensors");
    seqrun::signal::Detector::new(far, nets)
        .unwrap()
        .save(&far_path)
        .unwrap();
    let task =
        crate::common::candy_with(dir.path(), &format!("  detector: {}", far_path.display()));
    let (code, said) = check(&task);
    assert_eq!(code, Some(2), "{said}");
    assert!(said.contains(&format!("{task}:")), "{said}");
    assert!(
        said.contains("reads 21 state values, but the robot reports 14"),
        "{said}"
    );
    for (bad, says) in [
        (
            "14",
            "--state-index 14: the dataset's frames have 14 state values (0 to 13)",
        ),
        ("3,3", "--state-index 3: named twice"),
    ] {
        let o = fit_once(ds, out, &["--state-index", bad]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(err.contains(says), "{err}");
    }
}

#[test]
fn a_fit_can_keep_the_frames_of_some_prompts_only() {
    // A detector for two of candy's stages, fitted on their frames alone.
    let (dir, _) = fitted();
    let ds = dir.path().join("ds");
    let out = dir.path().join("two.safetensors");
    let report = fit_with(
        &ds,
        &out,
        &[
            "--image",
            "8x8",
            "--epochs",
            "1",
            "--prompt",
            "Pick up the kinder",
            "--prompt",
            "Pick up the gummies",
        ],
    );
    let det = seqrun::signal::Detector::load(&out).unwrap();
    // In order of first appearance in the data, as without `--prompt`.
    assert_eq!(
        det.config().prompts,
        ["Pick up the gummies", "Pick up the kinder"]
    );
    assert!(!report.contains("snickers"), "{report}");
    // A prompt the data does not have: refused, naming those it has.
    let (ds, out) = (ds.to_str().unwrap(), out.to_str().unwrap());
    let o = fit_once(
        ds,
        out,
        &[
            "--prompt",
            "Pick up the kinder",
            "--prompt",
            "Pour",
            "--no-state",
        ],
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains(r#"--prompt "Pour": no frame of the data has it (prompts: {"Pick up the gummies", "Pick up the kinder", "Pick up the lollipop", "Pick up the snickers"})"#),
        "{err}"
    );
}

/// `seqrun run TASK --seed N` on the simulator at 8×8 pixels, which must succeed: its summary
/// and its trace's events.
fn run_sim(task: &str, seed: u64, trace: &Path) -> (String, Vec<serde_json::Value>) {
    let o = seqrun(&[
        "run",
        task,
        "--seed",
        &seed.to_string(),
        "--sim-image",
        "8x8",
        "-q",
        "--trace",
        trace.to_str().unwrap(),
    ]);
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    assert_eq!(o.status.code(), Some(0), "{task} seed {seed}: {out}");
    (out, events(trace))
}

#[test]
fn the_detector_gates_candy_on_unseen_seeds_without_a_sequence_error() {
    let tmp = tempfile::tempdir().unwrap();
    let det = detector_path();
    for (mode, extra) in [("synchronous", ""), ("pipelined", "  inference: pipelined")] {
        let task = candy_with(
            tmp.path(),
            &format!("  detector: {}\n{extra}", det.display()),
        );
        let o = seqrun(&["check", &task]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        for seed in 0..4 {
            let (out, ev) = run_sim(
                &task,
                seed,
                &tmp.path().join(format!("{mode}-{seed}.jsonl")),
            );
            let inferences: Vec<&serde_json::Value> =
                ev.iter().filter(|e| e["event"] == "inference").collect();
            // Every reply was gated on the detector's p, and the simulated VLA's own p is kept.
            for e in &inferences {
                assert_eq!(e["p_source"], "detector", "{e}");
                assert!(e["p_reply"].is_f64(), "{e}");
            }
            // The detector, not the reply, decided: somewhere the two disagree on the gate.
            assert!(
                inferences
                    .iter()
                    .any(|e| e["p"].as_f64() != e["p_reply"].as_f64()),
                "{mode} seed {seed}"
            );
            let early = ev
                .iter()
                .filter(|e| e["event"] == "truth" && e["what"] == "left_undone")
                .count();
            assert_eq!(early, 0, "{mode} seed {seed}: {out}");
            assert!(
                out.contains("sequence errors (left by completion before done): none"),
                "{mode} seed {seed}: {out}"
            );
        }
    }
}

/// The simulated VLA, answering actions only (as openpi's servers do): its `p` is dropped.
struct ActionsOnly(seqrun::sim::SimVla);

impl seqrun::exec::Vla for ActionsOnly {
    async fn infer(
        &mut self,
        obs: &seqrun::exec::Observation,
        prompt: &str,
    ) -> Result<seqrun::exec::Reply, seqrun::exec::VlaError> {
        let mut r = self.0.infer(obs, prompt).await?;
        r.p = None;
        Ok(r)
    }
}

/// Candy (with `defaults` extra) on the simulator at 8×8 pixels, its VLA sending no `p`.
fn run_actions_only(task: &str, seed: u64) -> (seqrun::exec::RunResult, Vec<serde_json::Value>) {
    use seqrun::trace::{Memory, Tracer};
    let loaded = seqrun::spec::load_path(task.as_ref()).unwrap();
    let graph = seqrun::compile::compile(&loaded.task).unwrap();
    let signals = seqrun::signal::by_stage(&loaded, &graph).unwrap();
    let memory = Memory::default();
    let tracer = Tracer::new().with(memory.clone());
    let cfg = seqrun::sim::SimConfig {
        seed,
        image_height: 8,
        image_width: 8,
        ..seqrun::sim::SimConfig::default()
    };
    let sim = seqrun::sim::Sim::new(&graph, cfg, Some(tracer.clone()));
    let mut ex =
        seqrun::exec::Executor::new(&graph, ActionsOnly(sim.vla), sim.robot, sim.clock, tracer)
            .with_signals(signals);
    let rt = tokio::runtime::Builder::new_current_thread()
        .build()
        .unwrap();
    let result = rt
        .block_on(ex.run(seqrun::exec::RunInfo::default()))
        .unwrap();
    let events = memory
        .jsonl()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    (result, events)
}

#[test]
fn replies_without_p_are_gated_by_the_detector_and_refused_without_one() {
    let tmp = tempfile::tempdir().unwrap();
    let task = candy_with(
        tmp.path(),
        &format!("  detector: {}", detector_path().display()),
    );
    let (result, ev) = run_actions_only(&task, 11);
    assert_eq!(result.outcome, seqrun::trace::RunOutcome::Success);
    let inferences: Vec<&serde_json::Value> =
        ev.iter().filter(|e| e["event"] == "inference").collect();
    assert!(inferences.len() > 6);
    for e in &inferences {
        assert_eq!(e["p_source"], "detector", "{e}");
        assert!(e.get("p_reply").is_none(), "{e}");
    }
    assert!(
        !ev.iter()
            .any(|e| e["event"] == "truth" && e["what"] == "left_undone")
    );
    // Without a detector the same replies are faults naming `p`, and none is executed.
    let (result, ev) = run_actions_only("tasks/candy.yaml", 11);
    assert_eq!(result.outcome, seqrun::trace::RunOutcome::Aborted);
    let faults: Vec<&serde_json::Value> = ev.iter().filter(|e| e["event"] == "fault").collect();
    assert_eq!(faults.len(), 3);
    for f in faults {
        assert_eq!(
            (f["field"].as_str(), f["message"].as_str()),
            (Some("p"), Some("missing"))
        );
    }
    assert!(!ev.iter().any(|e| e["event"] == "actions"));
}

/// `seqrun check --format short` of a task, its exit code and output.
fn check(task: &str) -> (Option<i32>, String) {
    let o = seqrun(&["check", "--format", "short", task]);
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr),
    )
}

#[test]
fn check_reports_detectors_that_cannot_serve_a_stage_at_the_line_naming_them() {
    let tmp = tempfile::tempdir().unwrap();
    let det = detector_path();
    let write = |name: &str, text: &str| {
        let p = tmp.path().join(name);
        std::fs::write(&p, text).unwrap();
        p.to_str().unwrap().to_owned()
    };
    // Missing, garbage, and a completion head given as a detector: each at its line.
    write("garbage.safetensors", "not a detector");
    let head = tmp.path().join("head.safetensors");
    seqrun::signal::head::Head::new(&[0.5; 4], 0.0)
        .unwrap()
        .save(&head)
        .unwrap();
    let task = std::fs::read_to_string("tasks/candy.yaml")
        .unwrap()
        .replace(
            "defaults:\n",
            "defaults:\n  detector: missing.safetensors\n",
        )
        .replace(
            "    prompt: Pick up the gummies\n",
            "    prompt: Pick up the gummies\n    detector: garbage.safetensors\n",
        )
        .replace(
            "    prompt: Pick up the lollipop\n",
            "    prompt: Pick up the lollipop\n    detector: head.safetensors\n",
        );
    assert!(task.contains("detector: garbage") && task.contains("detector: head"));
    let path = write("bad.yaml", &task);
    let (code, out) = check(&path);
    assert_eq!(code, Some(2), "{out}");
    let line = |needle: &str| {
        let (n, _) = task
            .lines()
            .enumerate()
            .find(|(_, l)| l.contains(needle))
            .unwrap();
        format!("bad.yaml:{}:", n + 1)
    };
    for (needle, message) in [
        ("detector: missing", "does not exist"),
        ("detector: garbage", "not a safetensors file"),
        ("detector: head", "no `seqrun.detector` configuration"),
    ] {
        assert!(
            out.lines()
                .any(|l| l.contains(&line(needle)) && l.contains(message)),
            "{needle}: {out}"
        );
    }
    // A detector fitted on candy does not know the salad's prompts: one error per prompt, at
    // the line that names the detector.
    let salad = std::fs::read_to_string("tasks/salad.yaml")
        .unwrap()
        .replace(
            "defaults:\n",
            &format!("defaults:\n  detector: {}\n", det.display()),
        );
    let path = write("salad.yaml", &salad);
    let (code, out) = check(&path);
    assert_eq!(code, Some(2), "{out}");
    let at = format!(
        "salad.yaml:{}:",
        salad.lines().position(|l| l.contains("detector:")).unwrap() + 1
    );
    let unknown: Vec<&str> = out
        .lines()
        .filter(|l| l.contains(&at) && l.contains("does not know the prompt"))
        .collect();
    assert_eq!(unknown.len(), 7, "{out}");
    assert!(unknown[0].contains("`Pick up the spinach`"), "{out}");
    // A robot that lists its cameras: a detector reading another one is refused.
    let candy = std::fs::read_to_string("tasks/candy.yaml")
        .unwrap()
        .replace(
            "defaults:\n",
            &format!("defaults:\n  detector: {}\n", det.display()),
        )
        .replace(
            "  dof: 14\n",
            "  dof: 14\n  cameras: [cam_high, cam_wrist]\n",
        );
    let path = write("cams.yaml", &candy);
    let (code, out) = check(&path);
    assert_eq!(code, Some(2), "{out}");
    assert!(
        out.contains("reads camera `cam_left_wrist`, which `robot.cameras` does not list"),
        "{out}"
    );
    assert!(out.contains("reads camera `cam_right_wrist`"), "{out}");
    // And `run` refuses the same files before anything moves.
    let o = seqrun(&["run", &path, "-q"]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn a_detector_over_a_frozen_siglip_encoder_loads_fits_and_gates() {
    use seqrun::signal::detector::encoder;
    let (dir, _) = fitted();
    let tmp = tempfile::tempdir().unwrap();
    // A tiny randomly initialised SigLIP vision tower, as Hugging Face lays a checkpoint out.
    let ckpt = tmp.path().join("siglip-tiny");
    encoder::write_random_checkpoint(&ckpt, &encoder::tiny(), 5).unwrap();
    let det = tmp.path().join("enc.safetensors");
    let options = ["--encoder", ckpt.to_str().unwrap(), "--epochs", "20"];
    let fit = |out: &Path| fit_with(&dir.path().join("ds"), out, &options);
    let report = fit(&det);
    assert!(report.contains("SigLIP encoder"), "{report}");
    let ks = held_out_ks(&report);
    assert!(ks >= 0.9, "held-out KS {ks}: {report}");
    // Deterministic, the encoder included.
    let again = tmp.path().join("again.safetensors");
    fit(&again);
    assert!(std::fs::read(&det).unwrap() == std::fs::read(&again).unwrap());
    // The detector file holds its own copy of the encoder: the checkpoint is not needed.
    std::fs::remove_dir_all(&ckpt).unwrap();
    let loaded = seqrun::signal::Detector::load(&det).unwrap();
    assert_eq!(loaded.config().architecture, "siglip-mlp");
    assert_eq!(loaded.config().encoder.as_ref(), Some(&encoder::tiny()));
    let task = candy_with(tmp.path(), &format!("  detector: {}", det.display()));
    let o = seqrun(&["check", &task]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for seed in 0..2 {
        let (out, ev) = run_sim(&task, seed, &tmp.path().join(format!("enc-{seed}.jsonl")));
        assert!(
            ev.iter()
                .filter(|e| e["event"] == "inference")
                .all(|e| e["p_source"] == "detector")
        );
        assert!(
            out.contains("sequence errors (left by completion before done): none"),
            "seed {seed}: {out}"
        );
    }
    // A file whose encoder lost a tensor is a located error.
    let bytes = std::fs::read(&det).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let kept: Vec<(String, safetensors::tensor::TensorView<'_>)> = st
        .tensors()
        .into_iter()
        .filter(|(n, _)| n != "encoder.post_layernorm.weight")
        .collect();
    let broken = tmp.path().join("broken.safetensors");
    safetensors::serialize_to_file(kept, meta.metadata().clone(), &broken).unwrap();
    let task = candy_with(tmp.path(), &format!("  detector: {}", broken.display()));
    let (code, out) = check(&task);
    assert_eq!(code, Some(2), "{out}");
    assert!(
        out.contains("candy.yaml:") && out.contains("post_layernorm.weight"),
        "{out}"
    );
}

#[test]
fn stages_on_a_time_budget_take_replies_without_p() {
    let tmp = tempfile::tempdir().unwrap();
    // The naive baseline against an actions-only server: the budget completes each stage, so
    // no `p` is needed; the trace says where the gate's `p` came from.
    let task = candy_with(tmp.path(), "  completion: {budget_s: 4}");
    let (result, ev) = run_actions_only(&task, 11);
    assert!(!ev.iter().any(|e| e["event"] == "fault"), "a fault");
    let inferences: Vec<&serde_json::Value> =
        ev.iter().filter(|e| e["event"] == "inference").collect();
    assert!(!inferences.is_empty());
    for e in &inferences {
        assert_eq!(
            (e["p_source"].as_str(), e["p"].as_f64()),
            (Some("budget"), Some(1.0)),
            "{e}"
        );
    }
    let stops: Vec<&serde_json::Value> = ev
        .iter()
        .filter(|e| e["event"] == "stop" && e["reason"] == "budget")
        .collect();
    assert_eq!(stops.len(), 6, "every stage ended by its budget");
    assert_eq!(result.outcome, seqrun::trace::RunOutcome::Success);
}

/// A detector of the ALOHA scene's prompts and cameras, zero weights, reading `state_dim`
/// values, by these names if given.
fn aloha_detector(path: &Path, state_dim: usize, names: Option<&[&str]>) {
    use candle_core::{Device, Tensor};
    use seqrun::signal::detector::{Config, Net};
    let prompts = [
        "Pick up the socket with the left arm",
        "Pick up the peg with the right arm",
        "Insert the peg into the socket",
    ];
    let cameras = ["cam_high", "cam_left_wrist", "cam_right_wrist"];
    let mut cfg = Config::new(
        [8, 8],
        cameras.map(String::from).to_vec(),
        state_dim,
        prompts.map(String::from).to_vec(),
        vec!["p".into()],
    );
    cfg.state_names = names.map(|n| n.iter().map(|s| s.to_string()).collect());
    let params = cfg
        .tensors()
        .into_iter()
        .map(|(_, shape)| Tensor::zeros(shape, candle_core::DType::F32, &Device::Cpu).unwrap())
        .collect();
    seqrun::signal::Detector::new(
        cfg,
        vec![Net {
            params,
            encoder: None,
        }],
    )
    .unwrap()
    .save(path)
    .unwrap();
}

#[test]
fn a_detector_reading_state_values_by_name_is_refused_where_the_robot_does_not_report_them() {
    // The ALOHA driver reports what the robot measures, named in `robot.state` (30 values). A
    // detector that reads two of them by name is accepted there; where the robot names no state
    // values, or not those, `check` refuses it at the line naming it, with the names it misses.
    let tmp = tempfile::tempdir().unwrap();
    let named = tmp.path().join("named.safetensors");
    aloha_detector(&named, 2, Some(&["left_opening", "right_opening"]));
    let wide = tmp.path().join("wide.safetensors");
    aloha_detector(&wide, 31, None);
    let bare = std::fs::read_to_string("examples/aloha_sim/insertion.yaml").unwrap();
    assert!(
        bare.contains("right_opening,"),
        "the scene's task names its state"
    );
    let path = tmp.path().join("insertion.yaml");
    let with = |det: &Path, text: &str| {
        let task = text.replace(
            "defaults:\n",
            &format!("defaults:\n  detector: {}\n", det.display()),
        );
        std::fs::write(&path, &task).unwrap();
        let (code, out) = check(path.to_str().unwrap());
        let line = task.lines().position(|l| l.contains("detector:")).unwrap() + 1;
        (code, out, format!("insertion.yaml:{line}:"))
    };
    let (code, out, _) = with(&named, &bare);
    assert_eq!(code, Some(0), "{out}");
    // The robot names other values: the one it lacks is named, at the detector's line.
    let renamed = bare.replace("right_opening,", "right_grip,");
    let (code, out, at) = with(&named, &renamed);
    assert_eq!(code, Some(2), "{out}");
    assert!(
        out.lines().any(|l| l.contains(&at)
            && l.contains(
                "reads state values `right_opening`, which the task's robot does not report"
            )),
        "{out}"
    );
    // A robot that names no state values cannot serve it either.
    let start = bare.find("  state: [").unwrap();
    let end = start + bare[start..].find("]\n").unwrap() + 2;
    let unnamed = format!("{}  state_dim: 30\n{}", &bare[..start], &bare[end..]);
    let (code, out, at) = with(&named, &unnamed);
    assert_eq!(code, Some(2), "{out}");
    assert!(
        out.lines()
            .any(|l| l.contains(&at)
                && l.contains("reads state values `left_opening`, `right_opening`")),
        "{out}"
    );
    // The full report says what to do.
    let o = seqrun(&["check", path.to_str().unwrap()]);
    let full =
        String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr);
    assert!(
        full.contains("list the names of what the robot reports in `robot.state`"),
        "{full}"
    );
    // A detector reading values by position still counts them against what the robot reports.
    let (code, out, at) = with(&wide, &bare);
    assert_eq!(code, Some(2), "{out}");
    assert!(
        out.lines()
            .any(|l| l.contains(&at)
                && l.contains("reads 31 state values, but the robot reports 30")),
        "{out}"
    );
}

#[test]
fn the_shipped_aloha_detectors_read_the_measured_state_by_name_and_serve_their_tasks() {
    // Each shipped detector reads cameras and measured state only, named as the task files'
    // `robot.state` names them; `check` accepts each task as `demo.py` writes it.
    let load = |name: &str| {
        seqrun::signal::Detector::load(Path::new(&format!(
            "examples/aloha_sim/detectors/{name}.safetensors"
        )))
        .unwrap()
    };
    let openings = vec!["left_opening".to_owned(), "right_opening".to_owned()];
    for name in ["transfer", "insertion-grasp"] {
        let d = load(name);
        assert_eq!(d.config().state_names.as_ref(), Some(&openings), "{name}");
        assert_eq!(d.config().cameras.len(), 3, "{name}");
    }
    let insert = load("insertion-insert");
    let names = insert.config().state_names.clone().unwrap();
    assert_eq!(names.len(), 16);
    assert_eq!(
        (names[0].as_str(), names[15].as_str()),
        ("left_x", "right_opening")
    );
    let tmp = tempfile::tempdir().unwrap();
    // The insertion once more with a recovery that picks both parts up again: its stages
    // `socket` and `peg` then appear twice.
    let shipped = std::fs::read_to_string("examples/aloha_sim/insertion.yaml").unwrap();
    let retry = "    on_timeout: {retry: 1}";
    assert!(
        shipped.trim_end().ends_with(retry),
        "the insertion ends with its retry"
    );
    let recovery = tmp.path().join("insertion-recover.yaml");
    std::fs::write(
        &recovery,
        shipped.trim_end().replace(
            retry,
            "    recover:\n      on: [timeout]\n      with:\n        - parallel:\n            id: regrasp\n\
             \x20           branches:\n\
             \x20             - - id: socket\n\
             \x20                 prompt: Pick up the socket with the left arm\n\
             \x20                 arm: left\n\
             \x20             - - id: peg\n\
             \x20                 prompt: Pick up the peg with the right arm\n\
             \x20                 arm: right\n",
        ),
    )
    .unwrap();
    for (task, stages, file, repeats) in [
        ("transfer", "None", None, 1),
        ("insertion", "demo.stage_detectors('insertion')", None, 1),
        (
            "insertion",
            "demo.stage_detectors('insertion')",
            Some(&recovery),
            2,
        ),
    ] {
        let det = if task == "transfer" {
            "'examples/aloha_sim/detectors/transfer.safetensors'"
        } else {
            "None"
        };
        let own = file.map_or(String::new(), |f| {
            format!("demo.TASKS['{task}'] = {:?}; ", f.display().to_string())
        });
        let o = std::process::Command::new(crate::common::python())
            .args([
                "-c",
                &format!(
                    "import sys; sys.path.insert(0, 'examples/aloha_sim'); import demo; {own}\
                     print(demo.task_file('{task}', {det}, sys.argv[1], {stages}))"
                ),
                tmp.path().to_str().unwrap(),
            ])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let path = String::from_utf8_lossy(&o.stdout).trim().to_owned();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.contains("detector:"));
        if task == "insertion" {
            // Every stage of a named id reads its detector, the line after its `id:` at its
            // indentation: a recovery's re-pick too.
            let lines: Vec<&str> = text.lines().collect();
            for (id, file) in [
                ("socket", "insertion-grasp"),
                ("peg", "insertion-grasp"),
                ("insert", "insertion-insert"),
            ] {
                let ids: Vec<usize> = (0..lines.len())
                    .filter(|&i| {
                        lines[i].trim_start().trim_start_matches("- ") == format!("id: {id}")
                    })
                    .collect();
                let want = if id == "insert" { 1 } else { repeats };
                assert_eq!(ids.len(), want, "{id}: {text}");
                for i in ids {
                    let at = lines[i].len() - lines[i].trim_start_matches([' ', '-']).len();
                    let next = lines[i + 1];
                    assert_eq!(next.len() - next.trim_start().len(), at, "{id}: {next}");
                    assert!(
                        next.trim_start().starts_with("detector: ")
                            && next.ends_with(&format!("{file}.safetensors")),
                        "{id}: {next}"
                    );
                }
            }
        }
        let (code, out) = check(&path);
        assert_eq!(code, Some(0), "{task}: {out}");
    }
}
