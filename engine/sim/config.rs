//! The simulator's settings (`SimConfig`, the `--sim-*` flags), its `p` presets, image
//! sizes and layouts.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// The three ALOHA cameras, in openpi's names.
pub const CAMERAS: [&str; 3] = ["cam_high", "cam_left_wrist", "cam_right_wrist"];

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageLayout {
    /// `[3, H, W]`, openpi's ALOHA layout.
    Chw,
    /// `[H, W, 3]`, as cameras deliver.
    Hwc,
}

/// A stage that never completes (on its first `attempts` attempts, or always).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stall {
    pub stage: String,
    /// Progress at which it sticks, in [0, 1).
    pub at: f64,
    /// Attempts that stall; `None`: every attempt.
    pub attempts: Option<u32>,
}

impl std::str::FromStr for Stall {
    type Err = String;
    /// `STAGE` (always stalls) or `STAGE:N` (the first N attempts stall).
    fn from_str(s: &str) -> Result<Self, String> {
        let (stage, attempts) = match s.rsplit_once(':') {
            Some((st, n)) => (
                st,
                Some(n.parse::<u32>().map_err(|_| {
                    format!("`{s}`: expected STAGE or STAGE:ATTEMPTS, ATTEMPTS a number")
                })?),
            ),
            None => (s, None),
        };
        Ok(Stall {
            stage: stage.into(),
            at: 0.6,
            attempts,
        })
    }
}

/// A camera image size, `HEIGHTxWIDTH` (`--sim-image`, a scenario's `image`).
pub fn parse_image_size(s: &str) -> Result<(usize, usize), String> {
    let (h, w) = s
        .split_once('x')
        .ok_or_else(|| format!("`{s}`: expected HEIGHTxWIDTH, such as 224x224"))?;
    let h = h.parse().map_err(|_| format!("`{h}` is not a height"))?;
    let w = w.parse().map_err(|_| format!("`{w}` is not a width"))?;
    Ok((h, w))
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SimConfig {
    pub seed: u64,
    /// Standard deviation of the Gaussian noise on `p`.
    pub noise: f64,
    /// Probability per inference of a spurious dip: `p` near `dip_p` while the work is not done.
    pub dip_rate: f64,
    pub dip_p: f64,
    /// Probability per inference that the VLA gives no reply.
    pub fault_rate: f64,
    pub stalls: Vec<Stall>,
    /// Control steps an item needs, drawn uniformly per item.
    pub steps_min: u32,
    pub steps_max: u32,
    pub control_hz: f64,
    /// Virtual time one inference takes.
    pub inference_ms: f64,
    /// Virtual time going home takes.
    pub home_ms: f64,
    /// Actions per chunk the VLA returns.
    pub horizon: usize,
    pub image_height: usize,
    pub image_width: usize,
    pub image_layout: ImageLayout,
    /// Whether the VLA's replies carry `features` (for a completion head in the engine).
    pub features: bool,
    pub feature_dim: usize,
    /// Standard deviation of the noise on each feature.
    pub feature_noise: f64,
    /// Probability per attempt that the item slips from the gripper (the robot reports a
    /// failure; the item stays dropped, and prompting it stalls, until a recovery stage of its
    /// main part completes).
    #[serde(skip_serializing_if = "is_zero")]
    pub fail_rate: f64,
    /// Only items under these ids slip (a subtask or group id, at any depth); empty: all.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub fail_on: Vec<String>,
    /// Probability that an item is blocked at the start (prompting it stalls until it frees),
    /// for up to `block_s` seconds: what an any-order group's `select: state` steers around.
    #[serde(skip_serializing_if = "is_zero")]
    pub block_rate: f64,
    #[serde(skip_serializing_if = "is_default_block_s")]
    pub block_s: f64,
    /// Standard deviation of the Gaussian noise on named outputs.
    #[serde(skip_serializing_if = "is_default_output_noise")]
    pub output_noise: f64,
    /// The model of `p` per subtask id (a stage's subtask, repetitions stripped; `*` for the
    /// others), instead of the built-in one: what `--sim-preset` sets.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub p_models: BTreeMap<String, PModel>,
    /// The preset the models come from, for the trace.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub preset: Option<String>,
}

/// How a stage's simulated `p` behaves: over the last `ramp` of the work it falls from 0.97
/// towards 0.37, and once the work is done each reply still says "in progress" (about 0.97)
/// with probability `lag`, until one says done (a head that notices late).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PModel {
    pub ramp: f64,
    pub lag: f64,
}

/// `--sim-preset seqvla-j`: `p` models fitted so that `seqrun analyze` of simulated candy and
/// salad traces gives the entropy (10 bins, bits) and the KS statistic between the phases that
/// the paper's Table I measured for its SeqVLA-J head, per stage: gummies 0.64 / 0.52, kinder
/// 0.79 / 0.72, snickers 0.67 / 0.85, lollipop 0.67 / 0.80; the salad's items 0.76 / 0.75
/// (its overall figures). The fit: `lag` sets KS (about `1 - lag`, the completion phase being
/// the late replies and the one that ends the stage), `ramp` the entropy (BENCHMARKS.md shows
/// the check, and a test keeps it within ±0.05).
pub fn preset(name: &str) -> Option<BTreeMap<String, PModel>> {
    let m = |ramp, lag| PModel { ramp, lag };
    match name {
        "seqvla-j" => Some(
            [
                ("gummies", m(PRESET[0].0, PRESET[0].1)),
                ("kinder", m(PRESET[1].0, PRESET[1].1)),
                ("snickers", m(PRESET[2].0, PRESET[2].1)),
                ("lollipop", m(PRESET[3].0, PRESET[3].1)),
                ("*", m(PRESET[4].0, PRESET[4].1)),
            ]
            .into_iter()
            .map(|(k, v)| (k.to_owned(), v))
            .collect(),
        ),
        _ => None,
    }
}

/// `(ramp, lag)` of gummies, kinder, snickers, lollipop and every other stage (the salad's).
pub(super) const PRESET: [(f64, f64); 5] = [
    (0.028, 0.52),
    (0.05, 0.26),
    (0.026, 0.15),
    (0.028, 0.20),
    (0.04, 0.26),
];

// New settings are left out of `run_started` at their defaults, so traces of runs that do
// not use them stay byte for byte what they were.

pub(super) fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

pub(super) fn is_default_block_s(x: &f64) -> bool {
    *x == DEFAULT_BLOCK_S
}

pub(super) fn is_default_output_noise(x: &f64) -> bool {
    *x == DEFAULT_OUTPUT_NOISE
}

pub(super) const DEFAULT_BLOCK_S: f64 = 20.0;

pub(super) const DEFAULT_OUTPUT_NOISE: f64 = 0.1;

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            seed: 0,
            noise: 0.03,
            dip_rate: 0.0,
            dip_p: 0.08,
            fault_rate: 0.0,
            stalls: Vec::new(),
            steps_min: 150,
            steps_max: 300,
            control_hz: 50.0,
            inference_ms: 86.0,
            home_ms: 1500.0,
            horizon: 50,
            image_height: 224,
            image_width: 224,
            image_layout: ImageLayout::Chw,
            features: false,
            feature_dim: 1024,
            feature_noise: 0.5,
            fail_rate: 0.0,
            fail_on: Vec::new(),
            block_rate: 0.0,
            block_s: DEFAULT_BLOCK_S,
            output_noise: DEFAULT_OUTPUT_NOISE,
            p_models: BTreeMap::new(),
            preset: None,
        }
    }
}
