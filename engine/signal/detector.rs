//! The completion detector: `p` (and named outputs) from the observation the engine sends the
//! VLA — its cameras and its state — for VLA servers that return actions only.
//!
//! The network (`conv3-mlp`, version 1): each camera is downscaled inside the detector to
//! `input` (height × width) by area averaging, then goes through one shared tower of three
//! 3×3 convolutions with stride 2 and ReLU; the towers' feature maps of all cameras, flattened
//! (so where things are in each view is kept), and the normalised state go through a hidden
//! layer with ReLU to one logit per (prompt, output): column `prompt · |outputs| + output`.
//! A file may hold several such networks of the same shape (`members`, fitted with different
//! seeds), combined by the file's `combine` rule. Fits of the same frames with different seeds
//! disagree on scenes the training frames cover thinly (a gripper open around its part, a part
//! held at the edge of where it is placed), and each errs there with full confidence: a mean
//! would carry one network's error. `all` (the default) takes the largest member's `p`, so a
//! stage is left only when every member says it is done: a member that wrongly says done early
//! is overruled, at the cost of waiting for the slowest member (an early transition drops a
//! part; a late one costs time). `median` takes the median, which outvotes a lone error either
//! way. Other outputs are always the median.
//! Conditioning by one output per prompt rather than an embedding of the prompt: a task's
//! prompts are a closed set, each subtask's "done" looks different, no text encoder is needed,
//! and `seqrun check` can say at the task file's line that a stage's prompt is unknown. A new
//! prompt needs a refit. The inputs are the observation alone: no time in the stage, no step
//! count.
//!
//! The file is safetensors: the weights (`conv1.weight` `[c1, 3, 3, 3]`, `conv1.bias`, …,
//! `fc2.bias`, f32, torch's layout; member k ≥ 1 of an ensemble under `member{k}.conv1.weight`
//! and so on, so a file of one network is what it always was) and, in the file's metadata
//! under `seqrun.detector`, the [`Config`] as JSON: architecture and version, input size, cameras, state dimensions, the
//! prompts and outputs, the normalisation.
//!
//! Invariants: loading checks the configuration, every tensor's name, dtype and shape, and says
//! which is wrong; [`Detector::score`] names the observation's field at fault (a camera that is
//! missing or of another shape, a state of the wrong length) instead of producing a number; the
//! same preprocessing ([`downscale`]) feeds fitting and inference.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use super::encoder::{Encoder, EncoderConfig};

/// One camera image as the robot sent it: RGB, `[3, H, W]` or `[H, W, 3]`, u8.
#[derive(Debug, Clone, Copy)]
pub struct ImageRef<'a> {
    pub name: &'a str,
    pub shape: &'a [usize],
    pub data: &'a [u8],
}

/// The metadata key of the configuration.
pub const META_KEY: &str = "seqrun.detector";
/// The small network's architecture.
pub const ARCHITECTURE: &str = "conv3-mlp";
/// The architecture over a frozen pretrained encoder ([`super::encoder`]).
pub const ENCODER_ARCHITECTURE: &str = "siglip-mlp";
pub const VERSION: u32 = 1;

#[derive(Debug, thiserror::Error)]
pub enum DetectorError {
    #[error("{path}: {message}")]
    Load { path: String, message: String },
    /// The observation does not fit the detector; `field` names what (`images.cam_high`,
    /// `state`).
    #[error("{field}: {message}")]
    Input { field: String, message: String },
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
}

fn input_err(field: impl Into<String>, message: impl Into<String>) -> DetectorError {
    DetectorError::Input {
        field: field.into(),
        message: message.into(),
    }
}

/// What a detector file says about itself (the safetensors metadata).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub architecture: String,
    pub version: u32,
    /// Height and width each camera is downscaled to.
    pub input: [usize; 2],
    /// The cameras it reads, in order (`cam_high`, `cam_left_wrist`, …).
    pub cameras: Vec<String>,
    /// Values of the state it reads.
    pub state_dim: usize,
    /// Which of the robot's state values those are, by position (a gripper's command and its
    /// measured opening, not the arm's pose); absent: the first `state_dim`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state_index: Option<Vec<usize>>,
    /// The names of the state values it reads, in order, where the data it was fitted on
    /// named them (`robot.state`): a task binds them to its robot's state by name
    /// ([`Detector::bind_state`]), and `check` refuses a robot that does not report one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state_names: Option<Vec<String>>,
    /// The prompts it knows: one set of outputs each.
    pub prompts: Vec<String>,
    /// Its outputs per prompt, `p` first.
    pub outputs: Vec<String>,
    /// Channels of the three convolutions (`conv3-mlp`; kept, unused, by `siglip-mlp`).
    pub channels: [usize; 3],
    /// Width of the hidden layer.
    pub hidden: usize,
    /// The state is normalised as `(x - mean) / std`, per value.
    pub state_mean: Vec<f32>,
    pub state_std: Vec<f32>,
    /// Pixels (0–255 scaled to 0–1) are normalised as `(x - mean) / std`.
    pub image_mean: f32,
    pub image_std: f32,
    /// `siglip-mlp`: the frozen encoder each camera goes through instead of the convolutions.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub encoder: Option<EncoderConfig>,
    /// Networks of this shape in the file (1 when absent).
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub members: usize,
    /// How the members' `p` are combined (absent: `all`; meaningless for one network).
    #[serde(default, skip_serializing_if = "Combine::is_default")]
    pub combine: Combine,
}

/// How an ensemble's `p` is combined from its members'.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Combine {
    /// The largest: done only when every member says done.
    #[default]
    All,
    /// The median (of an even count, the mean of the middle two).
    Median,
}

impl std::str::FromStr for Combine {
    type Err = String;

    fn from_str(s: &str) -> Result<Combine, String> {
        [Combine::All, Combine::Median]
            .into_iter()
            .find(|c| c.name() == s)
            .ok_or_else(|| format!("`{s}` is not a combination: `all` or `median`"))
    }
}

impl Combine {
    /// The rule's name, as the file, `--combine` and the fit's report spell it.
    pub fn name(self) -> &'static str {
        match self {
            Combine::All => "all",
            Combine::Median => "median",
        }
    }

    fn is_default(&self) -> bool {
        *self == Combine::All
    }

    /// The ensemble's `p` from its members' (not empty).
    pub fn p(self, v: &mut [f64]) -> f64 {
        match self {
            Combine::All => v.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            Combine::Median => median(v),
        }
    }
}

/// Most networks an ensemble may hold: each costs a forward pass per observation.
pub const MAX_MEMBERS: usize = 16;

fn one() -> usize {
    1
}

fn is_one(n: &usize) -> bool {
    *n == 1
}

impl Config {
    /// How many values of the robot's state it needs: the first `state_dim`, or up to the
    /// last one `state_index` names.
    pub fn state_values(&self) -> usize {
        match &self.state_index {
            Some(ix) => ix.iter().map(|&i| i + 1).max().unwrap_or(0),
            None => self.state_dim,
        }
    }

    /// The values it reads of a state that has at least [`Config::state_values`].
    pub fn read_state(&self, state: &[f32]) -> Vec<f32> {
        match &self.state_index {
            Some(ix) => ix.iter().map(|&i| state[i]).collect(),
            None => state[..self.state_dim].to_vec(),
        }
    }

    /// A configuration with the default network size, for fitting.
    pub fn new(
        input: [usize; 2],
        cameras: Vec<String>,
        state_dim: usize,
        prompts: Vec<String>,
        outputs: Vec<String>,
    ) -> Config {
        Config {
            architecture: ARCHITECTURE.into(),
            version: VERSION,
            input,
            cameras,
            state_dim,
            state_index: None,
            state_names: None,
            prompts,
            outputs,
            channels: [16, 32, 16],
            hidden: 64,
            state_mean: vec![0.0; state_dim],
            state_std: vec![1.0; state_dim],
            image_mean: 0.5,
            image_std: 0.25,
            encoder: None,
            members: 1,
            combine: Combine::All,
        }
    }

    /// A configuration over a frozen encoder: each camera resized to the encoder's square
    /// input and normalised to [-1, 1], as SigLIP was trained.
    pub fn with_encoder(
        encoder: EncoderConfig,
        cameras: Vec<String>,
        state_dim: usize,
        prompts: Vec<String>,
        outputs: Vec<String>,
    ) -> Config {
        let s = encoder.image_size;
        Config {
            architecture: ENCODER_ARCHITECTURE.into(),
            image_mean: 0.5,
            image_std: 0.5,
            encoder: Some(encoder),
            ..Config::new([s, s], cameras, state_dim, prompts, outputs)
        }
    }

    /// The feature map's height and width after the three stride-2 convolutions.
    pub fn map(&self) -> [usize; 2] {
        let down = |x: usize| (0..3).fold(x, |x, _| x.div_ceil(2));
        [down(self.input[0]), down(self.input[1])]
    }

    /// Columns of the last layer: one per prompt and output.
    pub fn columns(&self) -> usize {
        self.prompts.len() * self.outputs.len()
    }

    /// The fitted tensors a detector of this configuration holds, with their shapes, member
    /// by member (an encoder's own tensors come beside them, under
    /// [`super::encoder::PREFIX`]).
    pub fn tensors(&self) -> Vec<(String, Vec<usize>)> {
        (0..self.members)
            .flat_map(|k| {
                let prefix = if k == 0 {
                    String::new()
                } else {
                    format!("member{k}.")
                };
                self.net_tensors()
                    .into_iter()
                    .map(move |(n, s)| (format!("{prefix}{n}"), s))
            })
            .collect()
    }

    /// The tensors of one network, with their shapes.
    pub fn net_tensors(&self) -> Vec<(&'static str, Vec<usize>)> {
        let fc = |flat: usize| {
            vec![
                ("fc1.weight", vec![self.hidden, flat]),
                ("fc1.bias", vec![self.hidden]),
                ("fc2.weight", vec![self.columns(), self.hidden]),
                ("fc2.bias", vec![self.columns()]),
            ]
        };
        if let Some(enc) = &self.encoder {
            return fc(self.cameras.len() * enc.width() + self.state_dim);
        }
        let [c1, c2, c3] = self.channels;
        let [mh, mw] = self.map();
        let flat = self.cameras.len() * c3 * mh * mw + self.state_dim;
        vec![
            ("conv1.weight", vec![c1, 3, 3, 3]),
            ("conv1.bias", vec![c1]),
            ("conv2.weight", vec![c2, c1, 3, 3]),
            ("conv2.bias", vec![c2]),
            ("conv3.weight", vec![c3, c2, 3, 3]),
            ("conv3.bias", vec![c3]),
            ("fc1.weight", vec![self.hidden, flat]),
            ("fc1.bias", vec![self.hidden]),
            ("fc2.weight", vec![self.columns(), self.hidden]),
            ("fc2.bias", vec![self.columns()]),
        ]
    }

    /// What makes a configuration unusable, said once.
    pub fn validate(&self) -> Result<(), String> {
        let known = [ARCHITECTURE, ENCODER_ARCHITECTURE].contains(&self.architecture.as_str());
        if !known || self.version != VERSION {
            return Err(format!(
                "architecture `{}` version {} is not known to this seqrun (it reads `{ARCHITECTURE}` and `{ENCODER_ARCHITECTURE}` version {VERSION})",
                self.architecture, self.version
            ));
        }
        match (&self.encoder, self.architecture == ENCODER_ARCHITECTURE) {
            (Some(enc), true) => {
                enc.validate()?;
                if self.input != [enc.image_size, enc.image_size] {
                    return Err(format!(
                        "`input` must be the encoder's image size, {0}x{0}, found {1:?}",
                        enc.image_size, self.input
                    ));
                }
                if self.cameras.is_empty() {
                    return Err("an encoder needs at least one camera".into());
                }
            }
            (None, false) => {}
            (Some(_), false) => return Err(format!("`{ARCHITECTURE}` has no encoder")),
            (None, true) => return Err(format!("`{ENCODER_ARCHITECTURE}` names no encoder")),
        }
        if self.input.iter().any(|&x| x == 0 || x > 1024) {
            return Err(format!(
                "`input` must be between 1 and 1024 pixels each way, found {:?}",
                self.input
            ));
        }
        if self.cameras.is_empty() && self.state_dim == 0 {
            return Err("it reads neither cameras nor state".into());
        }
        if self.prompts.is_empty() {
            return Err("it knows no prompt".into());
        }
        if self.outputs.first().map(String::as_str) != Some(crate::signal::head::P) {
            return Err(format!(
                "its first output must be `p`, found {:?}",
                self.outputs
            ));
        }
        for (what, list) in [("camera", &self.cameras), ("output", &self.outputs)] {
            for (i, n) in list.iter().enumerate() {
                if list[..i].contains(n) {
                    return Err(format!("{what} `{n}` is named twice"));
                }
            }
        }
        if let Some(ix) = &self.state_index {
            if ix.len() != self.state_dim {
                return Err(format!(
                    "`state_index` must name {} values, found {}",
                    self.state_dim,
                    ix.len()
                ));
            }
            if let Some(i) = (1..ix.len()).find(|&i| ix[..i].contains(&ix[i])) {
                return Err(format!("`state_index` names value {} twice", ix[i]));
            }
        }
        if let Some(names) = &self.state_names {
            if names.len() != self.state_dim {
                return Err(format!(
                    "`state_names` must name {} values, found {}",
                    self.state_dim,
                    names.len()
                ));
            }
            if let Some(i) = (1..names.len()).find(|&i| names[..i].contains(&names[i])) {
                return Err(format!("`state_names` names `{}` twice", names[i]));
            }
        }
        if self.state_mean.len() != self.state_dim || self.state_std.len() != self.state_dim {
            return Err(format!(
                "`state_mean` and `state_std` must have {} values, found {} and {}",
                self.state_dim,
                self.state_mean.len(),
                self.state_std.len()
            ));
        }
        let deviation = |s: f32| s.is_finite() && s > 0.0;
        let usable = self.state_mean.iter().all(|m| m.is_finite())
            && self.state_std.iter().copied().all(deviation)
            && self.image_mean.is_finite()
            && deviation(self.image_std);
        if !usable {
            return Err("the normalisation must be finite, with positive deviations".into());
        }
        if self.channels.contains(&0) || self.hidden == 0 {
            return Err("`channels` and `hidden` must be positive".into());
        }
        if !(1..=MAX_MEMBERS).contains(&self.members) {
            return Err(format!(
                "`members` must be between 1 and {MAX_MEMBERS}, found {}",
                self.members
            ));
        }
        Ok(())
    }
}

/// One network's weights, in [`Config::net_tensors`]'s order, and the frozen encoder where
/// there is one.
#[derive(Debug, Clone)]
pub struct Net {
    pub params: Vec<Tensor>,
    pub encoder: Option<Arc<Encoder>>,
}

impl Net {
    /// The networks of an ensemble of `members` from all their weights, in [`Config::tensors`]'s
    /// order, sharing one frozen encoder.
    pub fn members(params: Vec<Tensor>, members: usize, encoder: Option<Arc<Encoder>>) -> Vec<Net> {
        let per = params.len() / members.max(1);
        params
            .chunks(per.max(1))
            .map(|p| Net {
                params: p.to_vec(),
                encoder: encoder.clone(),
            })
            .collect()
    }

    /// Logits `[B, columns]` for `images` `[B·cameras, 3, h, w]` and `state` `[B, state_dim]`,
    /// both normalised.
    pub fn forward(
        &self,
        cfg: &Config,
        images: &Tensor,
        state: &Tensor,
    ) -> candle_core::Result<Tensor> {
        let b = state.dims()[0];
        let features = if cfg.cameras.is_empty() {
            None
        } else if let Some(enc) = &self.encoder {
            Some(enc.embed(images)?.reshape((b, ()))?)
        } else {
            Some(self.tower(images, b)?)
        };
        self.head(features.as_ref(), state)
    }

    /// The last layers: logits `[B, columns]` from the cameras' features `[B, F]` (if any) and
    /// the normalised state.
    pub fn head(&self, features: Option<&Tensor>, state: &Tensor) -> candle_core::Result<Tensor> {
        let p = &self.params[self.params.len() - 4..];
        let mut parts = Vec::with_capacity(2);
        parts.extend(features.cloned());
        if state.dims()[1] > 0 {
            parts.push(state.clone());
        }
        let x = Tensor::cat(&parts, 1)?;
        let x = x.matmul(&p[0].t()?)?.broadcast_add(&p[1])?.relu()?;
        x.matmul(&p[2].t()?)?.broadcast_add(&p[3])
    }

    /// The convolutions' feature maps, flattened per frame.
    fn tower(&self, images: &Tensor, b: usize) -> candle_core::Result<Tensor> {
        let p = &self.params;
        let mut x = images.clone();
        for k in 0..3 {
            let (w, bias) = (&p[2 * k], &p[2 * k + 1]);
            let c = bias.dims()[0];
            x = x
                .conv2d(w, 1, 2, 1, 1)?
                .broadcast_add(&bias.reshape((1, c, 1, 1))?)?
                .relu()?;
        }
        x.reshape((b, ()))
    }
}

/// A loaded completion detector: its configuration and its networks (`members` of them).
#[derive(Debug, Clone)]
pub struct Detector {
    cfg: Config,
    nets: Vec<Net>,
    pub path: PathBuf,
}

/// `p` and the other outputs of one observation.
#[derive(Debug, Clone, PartialEq)]
pub struct Scored {
    pub p: f64,
    pub outputs: BTreeMap<String, f64>,
}

impl Detector {
    /// A detector of these networks, one per member of `cfg`.
    pub fn new(cfg: Config, nets: Vec<Net>) -> Result<Detector, DetectorError> {
        cfg.validate().map_err(|m| input_err("config", m))?;
        if nets.len() != cfg.members {
            return Err(input_err(
                "weights",
                format!(
                    "{} networks for a configuration of {} members",
                    nets.len(),
                    cfg.members
                ),
            ));
        }
        let params: Vec<Tensor> = nets.iter().flat_map(|n| n.params.clone()).collect();
        check_tensors(&cfg, &params).map_err(|m| input_err("weights", m))?;
        if nets
            .iter()
            .any(|n| n.encoder.as_ref().map(|e| e.config()) != cfg.encoder.as_ref())
        {
            return Err(input_err(
                "encoder",
                "the network's encoder is not the configuration's",
            ));
        }
        Ok(Detector {
            cfg,
            nets,
            path: PathBuf::new(),
        })
    }

    /// Reads its state values by name from a robot whose state has these names
    /// (`robot.state`): the names it reads that the robot does not report, in `Err`. A
    /// detector that names no state values is left as it is.
    pub fn bind_state(&mut self, robot: &[String]) -> Result<(), Vec<String>> {
        let Some(names) = &self.cfg.state_names else {
            return Ok(());
        };
        let found: Vec<Option<usize>> = names
            .iter()
            .map(|n| robot.iter().position(|r| r == n))
            .collect();
        if found.iter().any(Option::is_none) {
            return Err(names
                .iter()
                .zip(&found)
                .filter(|(_, f)| f.is_none())
                .map(|(n, _)| n.clone())
                .collect());
        }
        self.cfg.state_index = Some(found.into_iter().flatten().collect());
        Ok(())
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// The networks, one per member.
    pub fn nets(&self) -> &[Net] {
        &self.nets
    }

    pub fn knows_prompt(&self, prompt: &str) -> bool {
        self.cfg.prompts.iter().any(|p| p == prompt)
    }

    pub fn load(path: &Path) -> Result<Detector, DetectorError> {
        let bad = |message: String| DetectorError::Load {
            path: path.display().to_string(),
            message,
        };
        let bytes = std::fs::read(path).map_err(|e| bad(e.to_string()))?;
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
            .map_err(|e| bad(format!("not a safetensors file ({e})")))?;
        let text = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get(META_KEY))
            .ok_or_else(|| {
                bad(format!(
                    "no `{META_KEY}` configuration in its metadata (a completion head is named with `head:`, not `detector:`)"
                ))
            })?;
        let cfg: Config = serde_json::from_str(text)
            .map_err(|e| bad(format!("its `{META_KEY}` configuration: {e}")))?;
        cfg.validate().map_err(bad)?;
        let mut tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
            .map_err(|e| bad(e.to_string()))?;
        let mut params = Vec::new();
        for (name, _) in cfg.tensors() {
            params.push(
                tensors
                    .remove(&name)
                    .ok_or_else(|| bad(format!("no tensor `{name}`")))?,
            );
        }
        check_tensors(&cfg, &params).map_err(bad)?;
        let encoder = match &cfg.encoder {
            None => None,
            Some(enc) => {
                let mut own: Vec<(String, Tensor)> = tensors
                    .into_iter()
                    .filter_map(|(n, t)| {
                        Some((n.strip_prefix(super::encoder::PREFIX)?.to_owned(), t))
                    })
                    .collect();
                own.sort_by(|a, b| a.0.cmp(&b.0));
                Some(Arc::new(Encoder::new(enc.clone(), own).map_err(bad)?))
            }
        };
        let nets = Net::members(params, cfg.members, encoder);
        Ok(Detector {
            cfg,
            nets,
            path: path.to_owned(),
        })
    }

    pub fn save(&self, path: &Path) -> Result<(), DetectorError> {
        let meta = HashMap::from([(
            META_KEY.to_owned(),
            serde_json::to_string(&self.cfg).expect("a config is JSON"),
        )]);
        // The members share the frozen encoder: one copy.
        let encoder: Vec<(String, &Tensor)> = self.nets[0]
            .encoder
            .iter()
            .flat_map(|e| e.tensors())
            .map(|(n, t)| (format!("{}{n}", super::encoder::PREFIX), t))
            .collect();
        let names = self.cfg.tensors();
        let named: Vec<(&str, &Tensor)> = names
            .iter()
            .map(|(n, _)| n.as_str())
            .zip(self.nets.iter().flat_map(|n| &n.params))
            .chain(encoder.iter().map(|(n, t)| (n.as_str(), *t)))
            .collect();
        safetensors::serialize_to_file(named, Some(meta), path).map_err(|e| DetectorError::Load {
            path: path.display().to_string(),
            message: e.to_string(),
        })
    }

    /// `p` and the named outputs for one observation (its state and camera images) and the
    /// stage's prompt.
    pub fn score(
        &self,
        state: &[f32],
        images: &[ImageRef<'_>],
        prompt: &str,
    ) -> Result<Scored, DetectorError> {
        let row = self
            .cfg
            .prompts
            .iter()
            .position(|p| p == prompt)
            .ok_or_else(|| {
                input_err(
                    "prompt",
                    format!("`{prompt}` is not one of the detector's prompts"),
                )
            })?;
        let (images, state) = self.inputs(state, images)?;
        let o = self.cfg.outputs.len();
        // Per output of this prompt, the members' probabilities.
        let mut each = vec![Vec::with_capacity(self.nets.len()); o];
        for net in &self.nets {
            let logits = net
                .forward(&self.cfg, &images, &state)?
                .flatten_all()?
                .to_vec1::<f32>()?;
            for (v, &x) in each.iter_mut().zip(&logits[row * o..(row + 1) * o]) {
                v.push(crate::signal::head::sigmoid(f64::from(x)));
            }
        }
        let mut outputs = BTreeMap::new();
        for (k, name) in self.cfg.outputs.iter().enumerate().skip(1) {
            outputs.insert(name.clone(), median(&mut each[k]));
        }
        Ok(Scored {
            p: self.cfg.combine.p(&mut each[0]),
            outputs,
        })
    }

    /// The observation as the network's input tensors (a batch of one).
    fn inputs(
        &self,
        state: &[f32],
        images: &[ImageRef<'_>],
    ) -> Result<(Tensor, Tensor), DetectorError> {
        let cfg = &self.cfg;
        let [h, w] = cfg.input;
        let mut pixels = vec![0u8; cfg.cameras.len() * 3 * h * w];
        for (k, cam) in cfg.cameras.iter().enumerate() {
            let img = images.iter().find(|i| i.name == cam).ok_or_else(|| {
                input_err(
                    format!("images.{cam}"),
                    "missing: the detector reads this camera",
                )
            })?;
            let src = Layout::of(img)?;
            downscale(
                img.data,
                src,
                [h, w],
                &mut pixels[k * 3 * h * w..(k + 1) * 3 * h * w],
            );
        }
        if state.len() < cfg.state_values() {
            return Err(input_err(
                "state",
                format!(
                    "the detector reads {} values, found {}",
                    cfg.state_values(),
                    state.len()
                ),
            ));
        }
        let read = cfg.read_state(state);
        if let Some(k) = read.iter().position(|v| !v.is_finite()) {
            let i = cfg.state_index.as_ref().map_or(k, |ix| ix[k]);
            return Err(input_err(format!("state[{i}]"), "not finite"));
        }
        let images = image_tensor(cfg, &pixels, 1)?;
        let state = state_tensor(cfg, &read, 1)?;
        Ok((images, state))
    }
}

/// The median of an ensemble's probabilities (the mean of the middle two of an even count).
pub fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// Checks that the weights have the names' dtypes and shapes.
fn check_tensors(cfg: &Config, params: &[Tensor]) -> Result<(), String> {
    let want = cfg.tensors();
    if params.len() != want.len() {
        return Err(format!("{} tensors, expected {}", params.len(), want.len()));
    }
    for ((name, shape), t) in want.iter().zip(params) {
        if t.dtype() != DType::F32 {
            return Err(format!("`{name}` must be f32, found {:?}", t.dtype()));
        }
        if t.dims() != shape.as_slice() {
            return Err(format!(
                "`{name}` must have shape {shape:?} for this configuration, found {:?}",
                t.dims()
            ));
        }
        let ok = t
            .flatten_all()
            .and_then(|f| f.to_vec1::<f32>())
            .map(|v| v.iter().all(|x| x.is_finite()))
            .unwrap_or(false);
        if !ok {
            return Err(format!("`{name}` holds values that are not finite"));
        }
    }
    Ok(())
}

/// How an image's bytes are laid out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    pub height: usize,
    pub width: usize,
    /// Channels first (`[3, H, W]`) or last (`[H, W, 3]`).
    pub chw: bool,
}

impl Layout {
    pub fn of(img: &ImageRef<'_>) -> Result<Layout, DetectorError> {
        let field = || format!("images.{}", img.name);
        let l = match img.shape[..] {
            [3, h, w] => Layout {
                height: h,
                width: w,
                chw: true,
            },
            [h, w, 3] => Layout {
                height: h,
                width: w,
                chw: false,
            },
            _ => {
                return Err(input_err(
                    field(),
                    format!(
                        "shape {:?}: the detector reads RGB images, [3, H, W] or [H, W, 3]",
                        img.shape
                    ),
                ));
            }
        };
        if l.height == 0 || l.width == 0 || img.data.len() != 3 * l.height * l.width {
            return Err(input_err(
                field(),
                format!("{} bytes for shape {:?}", img.data.len(), img.shape),
            ));
        }
        Ok(l)
    }
}

/// Area-averages an RGB image to `[3, h, w]` (channels first) into `out`: each output pixel is
/// the mean of the source pixels its area covers (at least one). Fitting and inference both
/// go through here, so a detector sees what it was fitted on.
pub fn downscale(src: &[u8], from: Layout, [h, w]: [usize; 2], out: &mut [u8]) {
    let (sh, sw) = (from.height, from.width);
    let span = |o: usize, n: usize, s: usize| {
        let a = o * s / n;
        (a, ((o + 1) * s / n).max(a + 1))
    };
    if sh < h || sw < w {
        // Upscaling (rare): output pixels share source pixels, so each is summed on its own.
        let at = |c: usize, y: usize, x: usize| -> u32 {
            let i = if from.chw {
                (c * sh + y) * sw + x
            } else {
                (y * sw + x) * 3 + c
            };
            u32::from(src[i])
        };
        for oy in 0..h {
            let (y0, y1) = span(oy, h, sh);
            for ox in 0..w {
                let (x0, x1) = span(ox, w, sw);
                let n = ((y1 - y0) * (x1 - x0)) as u32;
                for c in 0..3 {
                    let sum: u32 = (y0..y1)
                        .flat_map(|y| (x0..x1).map(move |x| (y, x)))
                        .map(|(y, x)| at(c, y, x))
                        .sum();
                    out[(c * h + oy) * w + ox] = ((sum + n / 2) / n) as u8;
                }
            }
        }
        return;
    }
    // Downscaling: the areas tile the image, so every source pixel is read once, in memory
    // order, into its output column's sum (a 480×640 camera in about a millisecond).
    let mut col = vec![0usize; sw];
    let mut width = vec![0u32; w];
    for (ox, n) in width.iter_mut().enumerate() {
        let (x0, x1) = span(ox, w, sw);
        col[x0..x1].fill(ox);
        *n = (x1 - x0) as u32;
    }
    let mut acc = vec![0u32; 3 * w];
    for oy in 0..h {
        acc.fill(0);
        let (y0, y1) = span(oy, h, sh);
        for y in y0..y1 {
            if from.chw {
                for c in 0..3 {
                    let row = &src[(c * sh + y) * sw..][..sw];
                    let acc = &mut acc[c * w..(c + 1) * w];
                    for (&v, &o) in row.iter().zip(&col) {
                        acc[o] += u32::from(v);
                    }
                }
            } else {
                let row = &src[y * sw * 3..][..sw * 3];
                for (px, &o) in row.chunks_exact(3).zip(&col) {
                    acc[o] += u32::from(px[0]);
                    acc[w + o] += u32::from(px[1]);
                    acc[2 * w + o] += u32::from(px[2]);
                }
            }
        }
        let rows = (y1 - y0) as u32;
        for c in 0..3 {
            for ox in 0..w {
                let n = rows * width[ox];
                out[(c * h + oy) * w + ox] = ((acc[c * w + ox] + n / 2) / n) as u8;
            }
        }
    }
}

/// `b` frames of downscaled pixels (`[b, cameras, 3, h, w]`, u8) as the network's normalised
/// input `[b·cameras, 3, h, w]`.
pub fn image_tensor(cfg: &Config, pixels: &[u8], b: usize) -> candle_core::Result<Tensor> {
    let [h, w] = cfg.input;
    let (m, s) = (cfg.image_mean, cfg.image_std);
    let v: Vec<f32> = pixels
        .iter()
        .map(|&x| (f32::from(x) / 255.0 - m) / s)
        .collect();
    Tensor::from_vec(v, (b * cfg.cameras.len(), 3, h, w), &Device::Cpu)
}

/// `b` states (`[b, state_dim]`) normalised.
pub fn state_tensor(cfg: &Config, state: &[f32], b: usize) -> candle_core::Result<Tensor> {
    let d = cfg.state_dim;
    let v: Vec<f32> = state
        .iter()
        .enumerate()
        .map(|(i, &x)| (x - cfg.state_mean[i % d.max(1)]) / cfg.state_std[i % d.max(1)])
        .collect();
    Tensor::from_vec(v, (b, d), &Device::Cpu)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeSet;

    struct Obs {
        state: Vec<f32>,
        images: Vec<(String, Vec<usize>, Vec<u8>)>,
    }

    impl Detector {
        fn score_obs(&self, o: &Obs, prompt: &str) -> Result<Scored, DetectorError> {
            let images: Vec<ImageRef<'_>> = o
                .images
                .iter()
                .map(|(name, shape, data)| ImageRef { name, shape, data })
                .collect();
            self.score(&o.state, &images, prompt)
        }
    }

    fn cfg() -> Config {
        Config::new(
            [8, 12],
            vec!["cam_high".into(), "cam_left_wrist".into()],
            4,
            vec!["Pick up the cube".into(), "Hand it over".into()],
            vec!["p".into(), "lifted".into()],
        )
    }

    /// One network's weights with a pattern (not random: the test needs no seed); `k` makes
    /// another pattern.
    fn member(cfg: &Config, k: usize) -> Net {
        Net {
            params: cfg
                .net_tensors()
                .into_iter()
                .map(|(_, shape)| {
                    let n: usize = shape.iter().product();
                    let v: Vec<f32> = (0..n)
                        .map(|i| (((i + 13 * k) * 37 % 101) as f32 - 50.0) / 500.0)
                        .collect();
                    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
                })
                .collect(),
            encoder: None,
        }
    }

    fn net(cfg: &Config) -> Vec<Net> {
        (0..cfg.members).map(|k| member(cfg, k)).collect()
    }

    fn obs(level: u8) -> Obs {
        let image = |name: &str| (name.to_owned(), vec![3, 16, 24], vec![level; 3 * 16 * 24]);
        Obs {
            state: vec![0.1, 0.2, 0.3, 0.4, 9.0],
            images: vec![
                image("cam_high"),
                image("cam_left_wrist"),
                image("cam_right_wrist"),
            ],
        }
    }

    #[test]
    fn a_detector_reading_state_by_name_reads_the_robots_values_of_those_names() {
        let mut c = cfg();
        c.state_names = Some(["b", "d", "a", "c"].map(String::from).to_vec());
        let mut d = Detector::new(c.clone(), net(&c)).unwrap();
        // The robot reports them in another order, among others.
        let robot = ["a", "b", "c", "d", "e"].map(String::from);
        d.bind_state(&robot).unwrap();
        assert_eq!(d.config().state_index, Some(vec![1, 3, 0, 2]));
        assert_eq!(
            d.config().read_state(&[0.0, 1.0, 2.0, 3.0, 4.0]),
            [1.0, 3.0, 0.0, 2.0]
        );
        // The names it misses, in its order.
        let mut d = Detector::new(c.clone(), net(&c)).unwrap();
        let short = ["a", "c", "x"].map(String::from);
        assert_eq!(
            d.bind_state(&short),
            Err(vec!["b".to_owned(), "d".to_owned()])
        );
        // A detector that names no values is left as it is.
        let plain = cfg();
        let mut d = Detector::new(plain.clone(), net(&plain)).unwrap();
        d.bind_state(&short).unwrap();
        assert_eq!(d.config().state_index, None);
        // Names and width must agree, each name once.
        let mut bad = cfg();
        bad.state_names = Some(["a", "a", "b", "c"].map(String::from).to_vec());
        assert!(Detector::new(bad.clone(), net(&bad)).is_err());
        bad.state_names = Some(["a"].map(String::from).to_vec());
        assert!(Detector::new(bad.clone(), net(&bad)).is_err());
    }

    #[test]
    fn downscaling_averages_areas_in_either_layout() {
        // 2×4 → 1×2: each output pixel averages a 2×2 block, per channel.
        let chw: Vec<u8> = (0..24).map(|i| i as u8 * 10).collect();
        let mut out = vec![0; 6];
        let l = Layout {
            height: 2,
            width: 4,
            chw: true,
        };
        downscale(&chw, l, [1, 2], &mut out);
        // Channel 0 holds 0..8 (×10): blocks {0,1,4,5} and {2,3,6,7}.
        assert_eq!(out[..2], [25, 45]);
        // The same image channels-last gives the same result.
        let mut hwc = vec![0u8; 24];
        for c in 0..3 {
            for i in 0..8 {
                hwc[i * 3 + c] = chw[c * 8 + i];
            }
        }
        let mut out2 = vec![0; 6];
        downscale(&hwc, Layout { chw: false, ..l }, [1, 2], &mut out2);
        assert_eq!(out, out2);
        // Uneven areas, in both layouts, against the definition computed directly.
        let (sh, sw, h, w) = (7, 10, 3, 4);
        let src: Vec<u8> = (0..3 * sh * sw).map(|i| (i * 37 % 251) as u8).collect();
        for chw in [true, false] {
            let l = Layout {
                height: sh,
                width: sw,
                chw,
            };
            let mut got = vec![0; 3 * h * w];
            downscale(&src, l, [h, w], &mut got);
            for c in 0..3 {
                for oy in 0..h {
                    for ox in 0..w {
                        let (y0, y1) = (oy * sh / h, (oy + 1) * sh / h);
                        let (x0, x1) = (ox * sw / w, (ox + 1) * sw / w);
                        let mut sum = 0u32;
                        for y in y0..y1 {
                            for x in x0..x1 {
                                let i = if chw {
                                    (c * sh + y) * sw + x
                                } else {
                                    (y * sw + x) * 3 + c
                                };
                                sum += u32::from(src[i]);
                            }
                        }
                        let n = ((y1 - y0) * (x1 - x0)) as u32;
                        assert_eq!(got[(c * h + oy) * w + ox], ((sum + n / 2) / n) as u8);
                    }
                }
            }
        }
        // Upscaling repeats pixels.
        let mut big = vec![0; 3 * 4 * 8];
        downscale(&chw, l, [4, 8], &mut big);
        assert_eq!(big[0], 0);
        assert_eq!(big[8 * 4 - 1], 70);
    }

    #[test]
    fn a_detector_round_trips_with_its_configuration_and_scores_per_prompt() {
        let c = cfg();
        let d = Detector::new(c.clone(), net(&c)).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("det.safetensors");
        d.save(&path).unwrap();
        let back = Detector::load(&path).unwrap();
        assert_eq!(back.config(), &c);
        let a = d.score_obs(&obs(200), "Pick up the cube").unwrap();
        assert_eq!(back.score_obs(&obs(200), "Pick up the cube").unwrap(), a);
        assert!((0.0..=1.0).contains(&a.p));
        assert_eq!(a.outputs.keys().collect::<Vec<_>>(), ["lifted"]);
        // Another prompt reads other columns; other pixels give another p.
        let b = d.score_obs(&obs(200), "Hand it over").unwrap();
        assert_ne!(a.p, b.p);
        assert_ne!(d.score_obs(&obs(10), "Pick up the cube").unwrap().p, a.p);
    }

    #[test]
    fn an_ensemble_scores_the_combination_of_its_members_and_round_trips() {
        let one = cfg();
        let mut c = one.clone();
        c.members = 3;
        let d = Detector::new(c.clone(), net(&c)).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("det.safetensors");
        d.save(&path).unwrap();
        let back = Detector::load(&path).unwrap();
        assert_eq!(back.config(), &c);
        assert_eq!(back.nets().len(), 3);
        // Each member alone, as a detector of one network.
        let alone: Vec<Scored> = (0..3)
            .map(|k| {
                Detector::new(one.clone(), vec![member(&one, k)])
                    .unwrap()
                    .score_obs(&obs(120), "Hand it over")
                    .unwrap()
            })
            .collect();
        assert!(alone[0].p != alone[1].p && alone[1].p != alone[2].p);
        let sorted = |f: &dyn Fn(&Scored) -> f64| {
            let mut v: Vec<f64> = alone.iter().map(f).collect();
            v.sort_by(f64::total_cmp);
            v
        };
        // `all` (the default, not written): p is the largest; other outputs the median.
        let got = back.score_obs(&obs(120), "Hand it over").unwrap();
        assert_eq!(got.p, sorted(&|s| s.p)[2], "{alone:?}");
        assert_eq!(got.outputs["lifted"], sorted(&|s| s.outputs["lifted"])[1]);
        let bytes = std::fs::read(&path).unwrap();
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        assert!(!meta.metadata().as_ref().unwrap()[META_KEY].contains("combine"));
        // `median`, written and read back.
        let mut m = c.clone();
        m.combine = Combine::Median;
        Detector::new(m.clone(), back.nets().to_vec())
            .unwrap()
            .save(&path)
            .unwrap();
        let back = Detector::load(&path).unwrap();
        assert_eq!(back.config(), &m);
        let got = back.score_obs(&obs(120), "Hand it over").unwrap();
        assert_eq!(got.p, sorted(&|s| s.p)[1], "{alone:?}");
        assert_eq!("median".parse::<Combine>(), Ok(Combine::Median));
        assert_eq!(
            "mean".parse::<Combine>().unwrap_err(),
            "`mean` is not a combination: `all` or `median`"
        );
        // Member 0 keeps the names of a file of one network; the others are prefixed.
        let bytes = std::fs::read(&path).unwrap();
        let names = safetensors::SafeTensors::deserialize(&bytes)
            .unwrap()
            .names()
            .into_iter()
            .map(str::to_owned)
            .collect::<BTreeSet<String>>();
        assert!(names.contains("conv1.weight") && names.contains("member2.fc2.bias"));
        assert_eq!(names.len(), 3 * one.net_tensors().len());
        // A file of one network says nothing of members.
        Detector::new(one.clone(), net(&one))
            .unwrap()
            .save(&path)
            .unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        assert!(!meta.metadata().as_ref().unwrap()[META_KEY].contains("members"));
        // A file whose configuration says more members than it holds networks for.
        Detector {
            cfg: c.clone(),
            nets: net(&one),
            path: PathBuf::new(),
        }
        .save(&path)
        .unwrap();
        let err = Detector::load(&path).unwrap_err().to_string();
        assert!(err.contains("no tensor `member1.conv1.weight`"), "{err}");
        // Networks that are not the configuration's members, and a member count out of range.
        let err = Detector::new(c.clone(), net(&one)).unwrap_err().to_string();
        assert_eq!(err, "weights: 1 networks for a configuration of 3 members");
        c.members = 0;
        let err = Detector::new(c, Vec::new()).unwrap_err().to_string();
        assert!(
            err.contains("`members` must be between 1 and 16, found 0"),
            "{err}"
        );
    }

    #[test]
    fn the_median_of_an_even_count_is_the_mean_of_the_middle_two() {
        assert_eq!(median(&mut [0.9]), 0.9);
        assert_eq!(median(&mut [1.0, 0.0, 0.1]), 0.1);
        assert_eq!(median(&mut [1.0, 0.2, 0.0, 0.4]), 0.30000000000000004);
    }

    #[test]
    fn observations_that_do_not_fit_name_the_field() {
        let c = cfg();
        let d = Detector::new(c.clone(), net(&c)).unwrap();
        let err = |o: &Obs, prompt: &str| match d.score_obs(o, prompt).unwrap_err() {
            DetectorError::Input { field, message } => format!("{field}: {message}"),
            other => panic!("{other}"),
        };
        assert_eq!(
            err(&obs(1), "Pour"),
            "prompt: `Pour` is not one of the detector's prompts"
        );
        let mut o = obs(1);
        o.images.remove(1);
        assert!(err(&o, "Hand it over").starts_with("images.cam_left_wrist: missing"));
        let mut o = obs(1);
        o.images[0].1 = vec![16, 24];
        assert!(err(&o, "Hand it over").starts_with("images.cam_high: shape [16, 24]"));
        let mut o = obs(1);
        o.images[0].2 = vec![0; 5];
        assert!(err(&o, "Hand it over").starts_with("images.cam_high: 5 bytes"));
        let mut o = obs(1);
        o.state.truncate(2);
        assert_eq!(
            err(&o, "Hand it over"),
            "state: the detector reads 4 values, found 2"
        );
    }

    #[test]
    fn bad_files_say_what_is_wrong() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.safetensors");
        let load = |p: &Path| Detector::load(p).unwrap_err().to_string();
        std::fs::write(&path, b"garbage").unwrap();
        assert!(
            load(&path).contains("not a safetensors file"),
            "{}",
            load(&path)
        );
        // A completion head has no configuration.
        crate::signal::head::Head::new(&[0.5; 4], 0.0)
            .unwrap()
            .save(&path)
            .unwrap();
        assert!(load(&path).contains("no `seqrun.detector` configuration"));
        // A configuration that does not match the weights.
        let c = cfg();
        let d = Detector::new(c.clone(), net(&c)).unwrap();
        let mut other = c.clone();
        other.hidden = 32;
        let wrong = Detector {
            cfg: other,
            nets: d.nets.clone(),
            path: PathBuf::new(),
        };
        wrong.save(&path).unwrap();
        assert!(
            load(&path).contains("`fc1.weight` must have shape [32,"),
            "{}",
            load(&path)
        );
        // An unknown architecture.
        let mut other = c.clone();
        other.version = 9;
        let wrong = Detector {
            cfg: other,
            nets: d.nets.clone(),
            path: PathBuf::new(),
        };
        wrong.save(&path).unwrap();
        assert!(
            load(&path).contains("version 9 is not known"),
            "{}",
            load(&path)
        );
    }
}
