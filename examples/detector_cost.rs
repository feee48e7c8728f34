//! The cost of the completion detector per observation, at the ALOHA shapes: three cameras at
//! the size the robot sends them and 14 state values, timed over many calls on this thread.
//! The detector's weights are random (the cost does not depend on their values); each call
//! downscales the three images inside the detector and runs the network, as the engine does.
//! Prints the median and the 99th percentile per camera size.
//!
//! Run with `RAYON_NUM_THREADS=1 cargo run --release --example detector_cost` (one core: candle's
//! CPU kernels use rayon's threads otherwise).

use std::time::Instant;

use candle_core::{Device, Tensor};
use seqrun::signal::detector::{Config, Detector, ImageRef, Net};

const CAMERAS: [&str; 3] = ["cam_high", "cam_left_wrist", "cam_right_wrist"];

fn detector(input: [usize; 2]) -> Detector {
    let cfg = Config::new(
        input,
        CAMERAS.iter().map(|c| c.to_string()).collect(),
        14,
        vec!["Pick up the cube".into(), "Hand it over".into()],
        vec!["p".into()],
    );
    let params = cfg
        .tensors()
        .into_iter()
        .map(|(_, shape)| {
            let n: usize = shape.iter().product();
            let v: Vec<f32> = (0..n)
                .map(|i| ((i * 37 % 101) as f32 - 50.0) / 500.0)
                .collect();
            Tensor::from_vec(v, shape, &Device::Cpu).expect("a tensor")
        })
        .collect();
    Detector::new(cfg, Net { params }).expect("a detector")
}

fn main() {
    let state: Vec<f32> = (0..14).map(|i| i as f32 / 14.0).collect();
    for (input, shape, label) in [
        (
            [24, 32],
            vec![3, 96, 128],
            "96×128 CHW (the MuJoCo driver's default)",
        ),
        (
            [24, 32],
            vec![3, 224, 224],
            "224×224 CHW (openpi's ALOHA layout)",
        ),
        ([24, 32], vec![480, 640, 3], "480×640 HWC (ALOHA's cameras)"),
        ([48, 64], vec![3, 224, 224], "224×224 CHW"),
    ] {
        let det = detector(input);
        let n: usize = shape.iter().product();
        let images: Vec<Vec<u8>> = (0..3)
            .map(|c| (0..n).map(|i| ((i * 7 + c * 31) % 251) as u8).collect())
            .collect();
        let refs: Vec<ImageRef<'_>> = CAMERAS
            .iter()
            .zip(&images)
            .map(|(name, data)| ImageRef {
                name,
                shape: &shape,
                data,
            })
            .collect();
        let mut sink = 0.0;
        for _ in 0..50 {
            sink += det.score(&state, &refs, "Pick up the cube").expect("p").p;
        }
        let mut times: Vec<f64> = (0..2000)
            .map(|_| {
                let t = Instant::now();
                sink += det.score(&state, &refs, "Pick up the cube").expect("p").p;
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        times.sort_by(f64::total_cmp);
        println!(
            "detector, 3 cameras at {label}, input {}x{}: median {:.3} ms, p99 {:.3} ms over {} calls ({sink:.1})",
            input[0],
            input[1],
            times[times.len() / 2],
            times[times.len() * 99 / 100],
            times.len()
        );
    }
}
