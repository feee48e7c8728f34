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
//!
//! The layout: [`config`] (what a file says about itself, and the ensemble's combination),
//! [`net`] (one network's forward pass), [`encoder`] (the frozen pretrained tower of
//! `siglip-mlp`, read from a checkpoint) and [`siglip`] (that tower's layers), [`preprocess`]
//! (an image's layout, its downscaling and the normalised input tensors, shared with fitting),
//! [`error`]; loading, saving and scoring here.

mod config;
pub mod encoder;
mod error;
mod net;
mod preprocess;
mod siglip;
#[cfg(test)]
mod tests;

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::{DType, Device, Tensor};

pub use config::{
    ARCHITECTURE, Combine, Config, ENCODER_ARCHITECTURE, MAX_MEMBERS, META_KEY, VERSION, median,
};
pub use encoder::{Encoder, EncoderConfig};
pub use error::DetectorError;
use error::input_err;
pub use net::Net;
pub use preprocess::{ImageRef, Layout, downscale, image_tensor, state_tensor};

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
                    .filter_map(|(n, t)| Some((n.strip_prefix(encoder::PREFIX)?.to_owned(), t)))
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
            .map(|(n, t)| (format!("{}{n}", encoder::PREFIX), t))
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
