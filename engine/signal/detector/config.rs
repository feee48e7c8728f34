//! What a detector file says about itself (its safetensors metadata, [`Config`]): the
//! architecture, input size, cameras, state values, prompts and outputs, the normalisation,
//! the members and how their `p` is combined ([`Combine`]). [`Config::validate`] says once what
//! makes a configuration unusable.

use serde::{Deserialize, Serialize};

use super::encoder::EncoderConfig;

/// The metadata key of the configuration.
pub const META_KEY: &str = "seqrun.detector";
/// The small network's architecture.
pub const ARCHITECTURE: &str = "conv3-mlp";
/// The architecture over a frozen pretrained encoder ([`super::encoder`]).
pub const ENCODER_ARCHITECTURE: &str = "siglip-mlp";
pub const VERSION: u32 = 1;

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
    /// ([`Detector::bind_state`](super::Detector::bind_state)), and `check` refuses a robot
    /// that does not report one.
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
