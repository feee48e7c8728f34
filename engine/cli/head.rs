//! `seqrun head fit`: a completion head from recorded features, or a detector from LeRobot
//! datasets.

use std::path::PathBuf;

use super::{EXIT_INVALID, EXIT_OK};

#[derive(Debug, clap::Args)]
pub struct FitArgs {
    /// Training data (safetensors: `features` [N, D], `labels` [N], `episode` [N]; or `labels`
    /// [N, K] with `names`, one of them `p`, for a head with named outputs beside `p`), or a
    /// LeRobot dataset directory (`observation.vla_features`, `subtask.in_progress`; with
    /// `--detector`, the camera images, `observation.state`, `subtask.in_progress` and the tasks;
    /// several datasets may be given, whose episodes are pooled, the last ones held out).
    #[arg(required = true, num_args = 1..)]
    data: Vec<PathBuf>,
    /// Where to write the head (safetensors: `weight` [D], `bias` [1]; with several label
    /// columns `weight` [K, D], `bias` [K] and `names`), or the detector.
    #[arg(short, long, value_name = "PATH")]
    output: PathBuf,
    /// Detector: also write the fit's figures (the table it prints) as JSON here, with the
    /// detector file's SHA-256, so that a document's figures come from a file the fit wrote.
    #[arg(long, value_name = "FILE", requires = "detector")]
    report: Option<PathBuf>,
    /// Fit a completion detector over the cameras and the state (DATA is a LeRobot dataset)
    /// instead of a head over the VLA's features.
    #[arg(long)]
    detector: bool,
    /// Passes over the training data [default: 300 for a head, 15 for a detector].
    #[arg(long)]
    epochs: Option<usize>,
    /// [default: 0.5 for a head (gradient descent), 0.002 for a detector (AdamW)]
    #[arg(long)]
    learning_rate: Option<f64>,
    /// Fraction of the episodes held out for evaluation (the last ones).
    #[arg(long, default_value_t = 0.2)]
    holdout: f64,
    /// Detector: the size each camera is downscaled to inside the detector, HEIGHTxWIDTH.
    #[arg(
        long,
        default_value = "24x32",
        value_name = "HxW",
        requires = "detector"
    )]
    image: String,
    /// Detector: a frozen pretrained image encoder instead of the small network, a SigLIP
    /// vision tower as Hugging Face lays a checkpoint out (a directory with `model.safetensors`
    /// and `config.json`, or the safetensors file with `config.json` beside it). Each camera is
    /// resized to the encoder's input; only the layers after it are fitted, and the detector
    /// file keeps its own copy of the encoder.
    #[arg(
        long,
        value_name = "PATH",
        requires = "detector",
        conflicts_with = "image"
    )]
    encoder: Option<PathBuf>,
    /// Detector: a frame counts as done only once its label has said done for this many
    /// seconds of its episode in a row (the first ones are fitted as in progress), so the
    /// detector says done that much later and its errors near the boundary do not make it
    /// early. `PROMPT=SECONDS` sets it for one prompt (repeatable); a bare value for the rest.
    #[arg(long, value_name = "[PROMPT=]SECONDS", requires = "detector", value_parser = parse_settle)]
    settle: Vec<(Option<String>, f64)>,
    /// Detector: only these cameras (repeatable) [default: every camera of the dataset].
    #[arg(long = "camera", value_name = "NAME", requires = "detector")]
    cameras: Vec<String>,
    /// Detector: fit only the frames of this prompt (repeatable) [default: every prompt of the
    /// data]. A task file may name one detector for some stages and another for the rest (each
    /// reading its own cameras), each fitted on its stages' frames alone.
    #[arg(long = "prompt", value_name = "PROMPT", requires = "detector")]
    prompts: Vec<String>,
    /// Detector: read the cameras only, not the state (where the state says nothing about the
    /// work, as on the built-in simulator, where the arm only drifts).
    #[arg(long, requires = "detector")]
    no_state: bool,
    /// Detector: read only the first N state values of the dataset [default: all of them].
    /// A detector reads the first values of what the robot reports, so one fitted on the
    /// commanded positions alone (or on them and what follows, such as the grippers' measured
    /// openings, without the rest) still serves a robot that reports more.
    #[arg(
        long,
        value_name = "N",
        requires = "detector",
        conflicts_with = "no_state"
    )]
    state_dims: Option<usize>,
    /// Detector: read only these state values, by position, such as `7,15,16,17` (the two
    /// grippers' commands and measured openings of an ALOHA driver with `--measured-state`):
    /// what the robot holds without where its arms are, which differs from one episode to the
    /// next as the parts lie.
    #[arg(
        long,
        value_name = "I,J,...",
        value_delimiter = ',',
        num_args = 1..,
        requires = "detector",
        conflicts_with_all = ["no_state", "state_dims"]
    )]
    state_index: Vec<usize>,
    /// Detector: read only these state values, by name, such as
    /// `left_opening,right_opening` (the dataset names them when the task's robot does, in
    /// `robot.state`); the detector then reads them by name from any robot that reports them.
    #[arg(
        long = "state",
        value_name = "NAME,...",
        value_delimiter = ',',
        num_args = 1..,
        requires = "detector",
        conflicts_with_all = ["no_state", "state_dims", "state_index"]
    )]
    state_names: Vec<String>,
    /// Detector: frames per minibatch.
    #[arg(long, default_value_t = 64, requires = "detector")]
    batch: usize,
    /// Detector: the seed of the initial weights and of the minibatches' order; the same seed
    /// and data give the same detector.
    #[arg(long, default_value_t = 0, requires = "detector")]
    seed: u64,
    /// Detector: fit this many networks, from seeds SEED, SEED+1, …, into one file (an
    /// ensemble: fits of the same frames that differ by their seed err on different scenes,
    /// those the frames cover thinly). The fit and each observation's cost grow with it.
    #[arg(long, default_value_t = 1, value_name = "K", requires = "detector")]
    members: usize,
    /// Detector ensemble: how the members' `p` are combined. `all`: the largest, so a stage is
    /// left only when every member says done (a lone early "done" is overruled; the stage
    /// waits for the slowest member); `median`: the median.
    #[arg(
        long,
        default_value = "all",
        value_name = "RULE",
        requires = "detector"
    )]
    combine: crate::signal::detector::Combine,
    /// Detector: move each training image by up to this many pixels of the input size (up,
    /// down, left, right; drawn afresh per camera, frame and epoch, the border repeated), so
    /// that the network does not learn where things lie to the pixel: a camera that sits a
    /// little differently, a part that hangs a little differently. Fitting only; 0: as recorded.
    #[arg(
        long,
        default_value_t = 0,
        value_name = "PIXELS",
        requires = "detector",
        conflicts_with = "encoder"
    )]
    shift: usize,
}

/// `--settle [PROMPT=]SECONDS`: a prompt may itself hold `=`, so the seconds follow the last.
fn parse_settle(v: &str) -> Result<(Option<String>, f64), String> {
    let (prompt, seconds) = match v.rsplit_once('=') {
        Some((p, s)) => (Some(p.to_owned()), s),
        None => (None, v),
    };
    match seconds.trim().parse::<f64>() {
        Ok(s) if s.is_finite() && s >= 0.0 => Ok((prompt, s)),
        _ => Err(format!(
            "{seconds:?} is not a number of seconds (0 or more); write SECONDS or PROMPT=SECONDS"
        )),
    }
}

/// `seqrun head fit`.
pub fn fit(a: FitArgs) -> u8 {
    use crate::signal::head::fit;
    if !(0.0..1.0).contains(&a.holdout)
        || a.learning_rate.is_some_and(|l| !l.is_finite() || l <= 0.0)
        || a.epochs == Some(0)
        || a.batch == 0
        || !(1..=crate::signal::detector::MAX_MEMBERS).contains(&a.members)
    {
        eprintln!(
            "error: --holdout must be in [0, 1), --learning-rate positive, --epochs and --batch at least 1, --members between 1 and {}",
            crate::signal::detector::MAX_MEMBERS
        );
        return EXIT_INVALID;
    }
    if a.detector {
        return fit_detector(&a);
    }
    let [data] = &a.data[..] else {
        eprintln!(
            "error: a head is fitted from one data file or dataset (several datasets: --detector)"
        );
        return EXIT_INVALID;
    };
    // A directory is a LeRobot dataset (`--record`, `sim record --lerobot`).
    let loaded = if data.is_dir() {
        crate::dataset::read_for_fit(data).map_err(|e| format!("{}: {e}", data.display()))
    } else {
        fit::Data::load(data).map_err(|e| e.to_string())
    };
    let data = match loaded {
        Ok(d) => d,
        Err(e) => {
            eprintln!("error: {e}");
            return EXIT_INVALID;
        }
    };
    let defaults = fit::FitOptions::default();
    let opts = fit::FitOptions {
        epochs: a.epochs.unwrap_or(defaults.epochs),
        learning_rate: a.learning_rate.unwrap_or(defaults.learning_rate),
        holdout: a.holdout,
        ..defaults
    };
    let bar = indicatif::ProgressBar::with_draw_target(
        Some(opts.epochs as u64),
        indicatif::ProgressDrawTarget::stderr(),
    );
    let result = fit::fit(&data, &opts, |epoch, loss| {
        bar.set_position(epoch as u64);
        bar.set_message(format!("loss {loss:.4}"));
    });
    bar.finish_and_clear();
    let (head, report) = match result {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: {e}");
            return EXIT_INVALID;
        }
    };
    if let Err(e) = head.save(&a.output) {
        eprintln!("error: cannot write {}: {e}", a.output.display());
        return EXIT_INVALID;
    }
    let show = |name: &str, rows: usize, eps: usize, m: &fit::Metrics| {
        println!(
            "{name:<9} {rows:>6} rows {eps:>4} episodes  loss {:.4}  accuracy {:.4}  entropy {:.4} bits  KS {:.4}",
            m.loss, m.accuracy, m.entropy_bits, m.ks
        );
    };
    show(
        "train",
        report.train_rows,
        report.train_episodes,
        &report.train,
    );
    match &report.held_out {
        Some(m) => show(
            "held-out",
            report.held_out_rows,
            report.held_out_episodes,
            m,
        ),
        None => println!("held-out  none (too few episodes)"),
    }
    for (name, train, held) in &report.outputs {
        let held = held.map_or("-".to_owned(), |h| format!("{h:.4}"));
        println!("output `{name}`: accuracy {train:.4} train, {held} held-out");
    }
    println!("head written to {}", a.output.display());
    EXIT_OK
}

/// `seqrun head fit DATASET --detector`: reads the dataset's frames, fits, prints the paper's
/// Table I figures per prompt for the training and the held-out episodes, writes the detector.
fn fit_detector(a: &FitArgs) -> u8 {
    use crate::signal::detector::ImageRef;
    use crate::signal::fit::{self, Examples};
    let input = match crate::sim::parse_image_size(&a.image) {
        Ok((h, w)) => [h, w],
        Err(e) => {
            eprintln!("error: --image: {e}");
            return EXIT_INVALID;
        }
    };
    if let Some(d) = a.data.iter().find(|d| !d.is_dir()) {
        eprintln!(
            "error: {}: a detector is fitted from LeRobot dataset directories (`seqrun run ... --record DIR`)",
            d.display()
        );
        return EXIT_INVALID;
    }
    // The first dataset says which cameras and state there are; the others must have them.
    let info = match crate::dataset::dataset_info(&a.data[0]) {
        Ok(i) => i,
        Err(e) => {
            eprintln!("error: {}: {e}", a.data[0].display());
            return EXIT_INVALID;
        }
    };
    let cameras = if a.cameras.is_empty() {
        info.cameras.clone()
    } else {
        if let Some(c) = a.cameras.iter().find(|c| !info.cameras.contains(c)) {
            eprintln!(
                "error: --camera {c}: the dataset has {}",
                info.cameras.join(", ")
            );
            return EXIT_INVALID;
        }
        a.cameras.clone()
    };
    let mut state_index = a.state_index.clone();
    if !a.state_names.is_empty() {
        let Some(names) = &info.state_names else {
            eprintln!(
                "error: --state: the dataset does not name its state values (record it with a task whose robot lists them in `robot.state`)"
            );
            return EXIT_INVALID;
        };
        for n in &a.state_names {
            match names.iter().position(|m| m == n) {
                Some(i) if state_index.contains(&i) => {
                    eprintln!("error: --state {n}: named twice");
                    return EXIT_INVALID;
                }
                Some(i) => state_index.push(i),
                None => {
                    eprintln!(
                        "error: --state {n}: the dataset's state values are {}",
                        names.join(", ")
                    );
                    return EXIT_INVALID;
                }
            }
        }
    }
    if let Some(&i) = state_index.iter().find(|&&i| i >= info.state_dim) {
        eprintln!(
            "error: --state-index {i}: the dataset's frames have {} state values (0 to {})",
            info.state_dim,
            info.state_dim.saturating_sub(1)
        );
        return EXIT_INVALID;
    }
    if let Some(k) = (1..state_index.len()).find(|&k| state_index[..k].contains(&state_index[k])) {
        eprintln!("error: --state-index {}: named twice", state_index[k]);
        return EXIT_INVALID;
    }
    let state_dim = match a.state_dims {
        _ if a.no_state => 0,
        _ if !state_index.is_empty() => state_index.len(),
        Some(n) if n > info.state_dim => {
            eprintln!(
                "error: --state-dims {n}: the dataset's frames have {} state values",
                info.state_dim
            );
            return EXIT_INVALID;
        }
        Some(n) => n,
        None => info.state_dim,
    };
    let mut ex = match &a.encoder {
        None => Examples::new(input, cameras, state_dim),
        Some(path) => {
            if cameras.is_empty() {
                eprintln!("error: --encoder: the dataset has no camera");
                return EXIT_INVALID;
            }
            match crate::signal::detector::Encoder::from_checkpoint(path) {
                Ok(enc) => Examples::with_encoder(std::sync::Arc::new(enc), cameras, state_dim),
                Err(e) => {
                    eprintln!("error: --encoder: {e}");
                    return EXIT_INVALID;
                }
            }
        }
    };
    // The names of the values read, where the data names its state.
    ex.state_names = info
        .state_names
        .as_ref()
        .filter(|_| state_dim > 0)
        .map(|names| match state_index.is_empty() {
            true => names[..state_dim].to_vec(),
            false => state_index.iter().map(|&i| names[i].clone()).collect(),
        });
    if !state_index.is_empty() {
        ex.state_index = Some(state_index.clone());
    }
    let input = ex.input;
    let reading = indicatif::ProgressBar::new_spinner().with_message("reading frames");
    let mut sources: std::collections::BTreeMap<String, usize> = Default::default();
    // Every prompt of the data, to say which there are when `--prompt` names another.
    let mut seen = std::collections::BTreeSet::new();
    for (k, dir) in a.data.iter().enumerate() {
        // Episodes of different datasets stay apart: the later datasets' are held out first.
        let offset = u32::try_from(k)
            .unwrap_or(u32::MAX)
            .saturating_mul(1_000_000);
        let read = crate::dataset::for_each_frame(dir, |f| {
            let images: Vec<ImageRef<'_>> = f
                .images
                .iter()
                .map(|i| ImageRef {
                    name: &i.camera,
                    shape: &i.shape,
                    data: &i.rgb,
                })
                .collect();
            if !a.prompts.is_empty() {
                if !seen.contains(f.task) {
                    seen.insert(f.task.to_owned());
                }
                if !a.prompts.iter().any(|p| p == f.task) {
                    return Ok(());
                }
            }
            if ex.len() % 500 == 0 {
                reading.set_message(format!("reading frames: {}", ex.len()));
                reading.tick();
            }
            // The labels' sources of the frames fitted.
            if let Some(s) = f.label_source {
                *sources.entry(s.to_owned()).or_default() += 1;
            }
            // A shorter state than the first dataset's is refused by `push`, by its field.
            let picked: Vec<f32>;
            let state = if state_index.is_empty() {
                f.state.get(..state_dim).unwrap_or(f.state)
            } else if state_index.iter().all(|&i| i < f.state.len()) {
                picked = state_index.iter().map(|&i| f.state[i]).collect();
                &picked
            } else {
                f.state
            };
            ex.push(
                offset.saturating_add(f.episode),
                f.task,
                state,
                &images,
                f.in_progress,
            )
            .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidData, e.to_string()))
        });
        if let Err(e) = read {
            reading.finish_and_clear();
            eprintln!("error: {}: {e}", dir.display());
            return EXIT_INVALID;
        }
    }
    reading.finish_and_clear();
    if let Some(p) = a.prompts.iter().find(|p| !ex.prompts.contains(p)) {
        eprintln!("error: --prompt {p:?}: no frame of the data has it (prompts: {seen:?})");
        return EXIT_INVALID;
    }
    let settled = if a.settle.iter().any(|&(_, s)| s > 0.0) {
        if let Some((p, _)) = a.settle.iter().find(|(p, _)| {
            // A prompt left out by `--prompt` is still one of the data's.
            p.as_ref()
                .is_some_and(|p| !ex.prompts.contains(p) && !seen.contains(p))
        }) {
            eprintln!(
                "error: --settle names the prompt {:?}, which no frame of the data has (prompts: {:?})",
                p.as_deref().unwrap_or_default(),
                if seen.is_empty() {
                    ex.prompts.clone()
                } else {
                    seen.iter().cloned().collect()
                }
            );
            return EXIT_INVALID;
        }
        let seconds = |prompt: &str| {
            let named = a
                .settle
                .iter()
                .rev()
                .find(|(p, _)| p.as_deref() == Some(prompt));
            let rest = a.settle.iter().rev().find(|(p, _)| p.is_none());
            named.or(rest).map_or(0.0, |&(_, s)| s)
        };
        let frames = |prompt: &str| (seconds(prompt) * info.fps).round() as usize;
        let n = ex.settle(frames);
        let each: Vec<String> = ex
            .prompts
            .iter()
            .map(|p| format!("{:?} {} s ({} frames)", p, seconds(p), frames(p)))
            .collect();
        Some(format!(
            "; settle: the first done frames of each run of them fitted as in progress ({n} frames): {}",
            each.join(", ")
        ))
    } else {
        None
    };
    let sources: Vec<String> = sources.iter().map(|(k, n)| format!("{n} {k}")).collect();
    if let Some(path) = &a.encoder
        && let Some(enc) = ex.encoder()
    {
        let c = enc.config();
        println!(
            "through the frozen SigLIP encoder of {} ({} layers, width {}, {}x{} pixels in patches of {}); only the layers after it are fitted",
            path.display(),
            c.num_hidden_layers,
            c.hidden_size,
            c.image_size,
            c.image_size,
            c.patch_size
        );
    }
    println!(
        "{} frames of {} prompts, cameras {} at {}x{}, {} state values; labels: {}",
        ex.len(),
        ex.prompts.len(),
        if ex.cameras.is_empty() {
            "none".to_owned()
        } else {
            ex.cameras.join(", ")
        },
        input[0],
        input[1],
        ex.state_dim,
        if sources.is_empty() {
            "unknown source".to_owned()
        } else {
            sources.join(", ")
        } + settled.as_deref().unwrap_or("")
    );
    let defaults = fit::FitOptions::default();
    let opts = fit::FitOptions {
        epochs: a.epochs.unwrap_or(defaults.epochs),
        learning_rate: a.learning_rate.unwrap_or(defaults.learning_rate),
        holdout: a.holdout,
        batch: a.batch,
        seed: a.seed,
        members: a.members,
        combine: a.combine,
        shift: a.shift,
        ..defaults
    };
    let bar =
        indicatif::ProgressBar::with_draw_target(None, indicatif::ProgressDrawTarget::stderr());
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} epoch {msg} {elapsed}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let started = std::time::Instant::now();
    let result = fit::fit(&ex, &opts, &mut |member, epoch, batch, batches, loss| {
        let total = (opts.members * opts.epochs * batches) as u64;
        bar.set_length(total);
        bar.set_position((((member - 1) * opts.epochs + epoch - 1) * batches + batch) as u64);
        let of = if opts.members > 1 {
            format!(" of network {member}/{}", opts.members)
        } else {
            String::new()
        };
        bar.set_message(format!("{epoch}/{}{of}, loss {loss:.4}", opts.epochs));
    });
    bar.finish_and_clear();
    let (det, report) = match result {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: {e}");
            return EXIT_INVALID;
        }
    };
    if let Err(e) = det.save(&a.output) {
        eprintln!("error: cannot write {}: {e}", a.output.display());
        return EXIT_INVALID;
    }
    let mut table = comfy_table::Table::new();
    table.load_preset(comfy_table::presets::UTF8_FULL_CONDENSED);
    table.set_header([
        "split",
        "prompt",
        "frames",
        "loss",
        "accuracy",
        "entropy (bits)",
        "KS",
    ]);
    let mut rows = |name: &str, split: &fit::Split| {
        let row = |prompt: &str, frames: String, m: &crate::signal::head::fit::Metrics| {
            vec![
                name.to_owned(),
                prompt.to_owned(),
                frames,
                format!("{:.4}", m.loss),
                format!("{:.4}", m.accuracy),
                format!("{:.4}", m.entropy_bits),
                format!("{:.4}", m.ks),
            ]
        };
        for (prompt, m) in report.prompts.iter().zip(&split.per_prompt) {
            if let Some((frames, m)) = m {
                table.add_row(row(prompt, frames.to_string(), m));
            }
        }
        table.add_row(row(
            "overall",
            format!("{} ({} episodes)", split.rows, split.episodes),
            &split.overall,
        ));
    };
    rows("train", &report.train);
    if let Some(h) = &report.held_out {
        rows("held-out", h);
    }
    println!("{table}");
    if report.held_out.is_none() {
        println!("held-out: none (too few episodes)");
    }
    let seeds = if a.members > 1 {
        format!(
            "{} networks, seeds {}–{}, combined by `{}`",
            a.members,
            a.seed,
            a.seed.wrapping_add(a.members as u64 - 1),
            a.combine.name()
        )
    } else {
        format!("seed {}", a.seed)
    };
    let took = started.elapsed().as_secs_f64();
    let shifted = if a.shift > 0 {
        format!(", images shifted by up to {} pixels", a.shift)
    } else {
        String::new()
    };
    println!(
        "detector written to {} (fitted in {took:.1} s, {seeds}{shifted})",
        a.output.display(),
    );
    if let Some(path) = &a.report {
        if let Err(e) = write_report(path, &a.output, &report, took, &seeds, a.shift) {
            eprintln!("error: cannot write {}: {e}", path.display());
            return EXIT_INVALID;
        }
    }
    EXIT_OK
}

/// `--report`: the fit's figures as JSON, per split and prompt, and the file they describe.
fn write_report(
    path: &std::path::Path,
    detector: &std::path::Path,
    report: &crate::signal::fit::FitReport,
    seconds: f64,
    seeds: &str,
    shift: usize,
) -> std::io::Result<()> {
    use serde_json::json;
    use sha2::Digest;
    let metrics = |m: &crate::signal::head::fit::Metrics| json!({"loss": m.loss, "accuracy": m.accuracy, "entropy_bits": m.entropy_bits, "ks": m.ks});
    let split = |s: &crate::signal::fit::Split| {
        let prompts: serde_json::Map<String, serde_json::Value> = report
            .prompts
            .iter()
            .zip(&s.per_prompt)
            .filter_map(|(p, m)| {
                m.as_ref().map(|(frames, m)| {
                    (p.clone(), json!({"frames": frames, "figures": metrics(m)}))
                })
            })
            .collect();
        json!({"frames": s.rows, "episodes": s.episodes, "overall": metrics(&s.overall), "prompts": prompts})
    };
    let bytes = std::fs::read(detector)?;
    let out = json!({
        "detector": detector.file_name().map(|n| n.to_string_lossy().into_owned()),
        "detector_sha256": format!("{:x}", sha2::Sha256::digest(&bytes)),
        "seeds": seeds,
        "shift_px": shift,
        "seconds": (seconds * 10.0).round() / 10.0,
        "train": split(&report.train),
        "held_out": report.held_out.as_ref().map(split),
    });
    let text = serde_json::to_string_pretty(&out).map_err(std::io::Error::other)?;
    std::fs::write(path, text + "\n")
}
