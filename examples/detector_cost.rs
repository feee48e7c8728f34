//! The cost of the completion detector per observation, at the ALOHA shapes: three cameras at
//! the size the robot sends them and 14 state values, timed over many calls on this thread.
//! The detector's weights are random (the cost does not depend on their values); each call
//! downscales the three images inside the detector and runs the network, as the engine does.
//! Prints the median and the 99th percentile per camera size, for the small network, an
//! ensemble of two of them (`head fit --members 2`, the shape of the MuJoCo insertion's grasps'
//! file, at three cameras) and a frozen SigLIP encoder (the tests' tiny one, and one of SigLIP
//! base/16's size).
//!
//! Run with `RAYON_NUM_THREADS=1 cargo run --release --example detector_cost` (one core: candle's
//! CPU kernels use rayon's threads otherwise); `-- --json` prints one JSON object per row, as
//! `benches/report.py` reads them.

use std::time::Instant;

use candle_core::{Device, Tensor};
use seqrun::signal::detector::encoder;
use seqrun::signal::detector::{Config, Detector, ImageRef, Net};

const CAMERAS: [&str; 3] = ["cam_high", "cam_left_wrist", "cam_right_wrist"];

/// Weights with a pattern (the cost does not depend on their values).
fn pattern(cfg: &Config) -> Vec<Tensor> {
    cfg.tensors()
        .into_iter()
        .map(|(_, shape)| {
            let n: usize = shape.iter().product();
            let v: Vec<f32> = (0..n)
                .map(|i| ((i * 37 % 101) as f32 - 50.0) / 500.0)
                .collect();
            Tensor::from_vec(v, shape, &Device::Cpu).expect("a tensor")
        })
        .collect()
}

/// The ALOHA shapes' cameras, 14 state values, two prompts; with an encoder, `input` is its
/// image size.
fn aloha_config(input: [usize; 2], enc: Option<&encoder::EncoderConfig>) -> Config {
    let cameras = CAMERAS.iter().map(|c| c.to_string()).collect();
    let prompts = vec!["Pick up the cube".into(), "Hand it over".into()];
    match enc {
        None => Config::new(input, cameras, 14, prompts, vec!["p".into()]),
        Some(e) => Config::with_encoder(e.clone(), cameras, 14, prompts, vec!["p".into()]),
    }
}

fn built(cfg: Config, encoder: Option<encoder::Encoder>) -> Detector {
    let nets = Net::members(pattern(&cfg), cfg.members, encoder.map(std::sync::Arc::new));
    Detector::new(cfg, nets).expect("a detector")
}

fn detector(input: [usize; 2], members: usize) -> Detector {
    built(
        Config {
            members,
            ..aloha_config(input, None)
        },
        None,
    )
}

/// A detector over a randomly initialised SigLIP vision tower of these settings, loaded the
/// way the fit loads a downloaded checkpoint.
fn encoder_detector(enc: &encoder::EncoderConfig) -> Detector {
    let dir = tempfile::tempdir().expect("a temporary directory");
    encoder::write_random_checkpoint(dir.path(), enc, 1).expect("a checkpoint");
    let tower = encoder::Encoder::from_checkpoint(dir.path()).expect("the checkpoint loads");
    built(aloha_config([enc.image_size; 2], Some(enc)), Some(tower))
}

/// Times `score` on three cameras of `shape`: `calls` calls after a few to warm up. Prints a
/// line, or with `--json` one JSON object (what `benches/report.py` reads).
fn time(det: &Detector, shape: &[usize], calls: usize, label: &str) {
    let state: Vec<f32> = (0..14).map(|i| i as f32 / 14.0).collect();
    let n: usize = shape.iter().product();
    let images: Vec<Vec<u8>> = (0..3)
        .map(|c| (0..n).map(|i| ((i * 7 + c * 31) % 251) as u8).collect())
        .collect();
    let refs: Vec<ImageRef<'_>> = CAMERAS
        .iter()
        .zip(&images)
        .map(|(name, data)| ImageRef { name, shape, data })
        .collect();
    let mut sink = 0.0;
    for _ in 0..(calls / 40).max(2) {
        sink += det.score(&state, &refs, "Pick up the cube").expect("p").p;
    }
    let mut times: Vec<f64> = (0..calls)
        .map(|_| {
            let t = Instant::now();
            sink += det.score(&state, &refs, "Pick up the cube").expect("p").p;
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    times.sort_by(f64::total_cmp);
    let [h, w] = det.config().input;
    let (median, p99) = (
        times[times.len() / 2],
        times[(times.len() * 99 / 100).min(times.len() - 1)],
    );
    if std::env::args().any(|a| a == "--json") {
        println!(
            "{}",
            serde_json::json!({
                "detector": label,
                "cameras": shape_label(shape),
                "input": format!("{h}×{w}"),
                "median_ms": median,
                "p99_ms": p99,
                "calls": times.len(),
            })
        );
        return;
    }
    println!(
        "{label}, 3 cameras at {}, input {h}x{w}: median {:.3} ms, p99 {:.3} ms over {} calls ({sink:.1})",
        shape_label(shape),
        median,
        p99,
        times.len()
    );
    std::hint::black_box(sink);
}

fn shape_label(shape: &[usize]) -> String {
    match shape {
        [3, h, w] => format!("{h}×{w} CHW"),
        [h, w, _] => format!("{h}×{w} HWC"),
        _ => format!("{shape:?}"),
    }
}

fn main() {
    for (input, shape) in [
        ([24, 32], vec![3, 96, 128]),
        ([24, 32], vec![3, 224, 224]),
        ([24, 32], vec![480, 640, 3]),
        ([48, 64], vec![3, 224, 224]),
    ] {
        time(&detector(input, 1), &shape, 2000, "small network");
    }
    for shape in [vec![3, 96, 128], vec![480, 640, 3]] {
        time(
            &detector([24, 32], 2),
            &shape,
            2000,
            "ensemble of 2 small networks",
        );
    }
    let tiny = encoder_detector(&encoder::tiny());
    for shape in [vec![3, 96, 128], vec![3, 224, 224]] {
        time(
            &tiny,
            &shape,
            2000,
            "tiny SigLIP encoder (2 layers, width 32)",
        );
    }
    // The real tower's size (SigLIP base/16 at 224 pixels, 86 M parameters), random weights:
    // what a downloaded checkpoint costs per observation (`SEQRUN_BENCH_BASE=0` skips it).
    if std::env::var("SEQRUN_BENCH_BASE").as_deref() != Ok("0") {
        let base = encoder::EncoderConfig {
            hidden_size: 768,
            intermediate_size: 3072,
            num_hidden_layers: 12,
            num_attention_heads: 12,
            image_size: 224,
            patch_size: 16,
            ..encoder::tiny()
        };
        time(
            &encoder_detector(&base),
            &[3, 224, 224],
            10,
            "SigLIP base/16 encoder",
        );
    }
}
