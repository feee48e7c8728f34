//! A frozen pretrained image encoder for the completion detector: a SigLIP vision tower (pi0's
//! own image encoder, [`super::siglip`]), for labs with few labelled
//! episodes. Each camera becomes one embedding (the mean of the tower's output tokens, so a
//! checkpoint without SigLIP's pooling head, such as PaliGemma's tower, serves as well); only
//! the detector's layers after it are fitted.
//!
//! A checkpoint is what the user downloaded, in Hugging Face's layout: a safetensors file (or a
//! directory holding `model.safetensors`) and the `config.json` beside it, with the vision
//! settings under `vision_config` (a full SigLIP) or at its top (a vision tower alone). The
//! tower's tensors are found by the name of their patch embedding, whatever prefix the
//! checkpoint puts before them (`vision_model.`, `vision_tower.vision_model.`, …); SigLIP's
//! pooling head and the text tower are left out. A detector file keeps its own copy of the
//! tower under `encoder.`, so it is one self-contained file; nothing is downloaded.
//!
//! Invariants: the same configuration builds the tower at fitting and at inference; a
//! checkpoint that lacks a tensor or has one of another shape is refused with its name.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Module, Tensor};
use serde::{Deserialize, Serialize};

use super::error::DetectorError;
use super::siglip;

/// The encoder kinds a detector may hold.
pub const SIGLIP: &str = "siglip";
/// The tensors' name prefix inside a detector file.
pub const PREFIX: &str = "encoder.";
const PATCH: &str = "embeddings.patch_embedding.weight";

/// A SigLIP vision tower's settings, named as in Hugging Face's `config.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderConfig {
    pub kind: String,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    /// The tower's square input, in pixels; each camera is resized to it.
    pub image_size: usize,
    pub patch_size: usize,
    pub hidden_act: String,
    pub layer_norm_eps: f64,
}

impl EncoderConfig {
    /// What makes the settings unusable, said once.
    pub fn validate(&self) -> Result<(), String> {
        if self.kind != SIGLIP {
            return Err(format!(
                "encoder kind `{}` is not known to this seqrun (it reads `{SIGLIP}`)",
                self.kind
            ));
        }
        let sizes = [
            self.hidden_size,
            self.intermediate_size,
            self.num_hidden_layers,
            self.num_attention_heads,
            self.image_size,
            self.patch_size,
        ];
        if sizes.contains(&0) || self.image_size > 1024 {
            return Err(
                "the encoder's sizes must be positive (and its image at most 1024 pixels)".into(),
            );
        }
        if self.hidden_size % self.num_attention_heads != 0 {
            return Err(format!(
                "the encoder's hidden size {} is not a multiple of its {} attention heads",
                self.hidden_size, self.num_attention_heads
            ));
        }
        if self.image_size % self.patch_size != 0 {
            return Err(format!(
                "the encoder's image size {} is not a multiple of its patch size {}",
                self.image_size, self.patch_size
            ));
        }
        if !(self.layer_norm_eps.is_finite() && self.layer_norm_eps > 0.0) {
            return Err("the encoder's `layer_norm_eps` must be positive".into());
        }
        self.shape().map(|_| ())
    }

    fn shape(&self) -> Result<siglip::Shape, String> {
        let act = serde_json::from_value(serde_json::Value::from(self.hidden_act.as_str()))
            .map_err(|_| {
                format!(
                    "the encoder's `hidden_act` `{}` is not an activation this seqrun knows (SigLIP's is `gelu_pytorch_tanh`)",
                    self.hidden_act
                )
            })?;
        Ok(siglip::Shape {
            hidden: self.hidden_size,
            intermediate: self.intermediate_size,
            layers: self.num_hidden_layers,
            heads: self.num_attention_heads,
            image: self.image_size,
            patch: self.patch_size,
            act,
            eps: self.layer_norm_eps,
        })
    }

    /// Each camera's embedding width.
    pub fn width(&self) -> usize {
        self.hidden_size
    }
}

/// A loaded tower: its settings, its tensors (named without prefix) and the model built on them.
#[derive(Clone)]
pub struct Encoder {
    cfg: EncoderConfig,
    tensors: Vec<(String, Tensor)>,
    model: siglip::Tower,
}

impl std::fmt::Debug for Encoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Encoder")
            .field("cfg", &self.cfg)
            .field("tensors", &self.tensors.len())
            .finish()
    }
}

impl Encoder {
    /// Builds the tower from its settings and tensors (named as under `vision_model.`).
    pub fn new(cfg: EncoderConfig, tensors: Vec<(String, Tensor)>) -> Result<Encoder, String> {
        cfg.validate()?;
        let shape = cfg.shape()?;
        let map: HashMap<String, Tensor> = tensors.iter().cloned().collect();
        let vb = candle_nn::VarBuilder::from_tensors(map, DType::F32, &Device::Cpu);
        let model = siglip::Tower::new(shape, vb)
            .map_err(|e| format!("the encoder's tensors do not fit its settings: {e}"))?;
        Ok(Encoder {
            cfg,
            tensors,
            model,
        })
    }

    /// Reads a checkpoint as Hugging Face writes one (see the module's documentation).
    pub fn from_checkpoint(path: &Path) -> Result<Encoder, DetectorError> {
        let file = if path.is_dir() {
            path.join("model.safetensors")
        } else {
            path.to_owned()
        };
        let bad = |p: &Path, message: String| DetectorError::Load {
            path: p.display().to_string(),
            message,
        };
        if !file.is_file() {
            return Err(bad(
                path,
                "no such checkpoint (a directory with model.safetensors and config.json, or the safetensors file)".into(),
            ));
        }
        let config_path: PathBuf = file.with_file_name("config.json");
        let text = std::fs::read_to_string(&config_path).map_err(|e| {
            bad(
                &config_path,
                format!("{e} (the checkpoint's config.json is read from beside it)"),
            )
        })?;
        let json: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| bad(&config_path, format!("not JSON: {e}")))?;
        let cfg = config_of(&json).map_err(|m| bad(&config_path, m))?;
        let tensors = candle_core::safetensors::load(&file, &Device::Cpu)
            .map_err(|e| bad(&file, format!("not a safetensors checkpoint ({e})")))?;
        let prefix = tensors
            .keys()
            .filter_map(|k| k.strip_suffix(PATCH))
            .min_by_key(|p| p.len())
            .map(str::to_owned)
            .ok_or_else(|| {
                bad(
                    &file,
                    format!("no SigLIP vision tower in it (no tensor named `…{PATCH}`)"),
                )
            })?;
        let mut tower = Vec::new();
        for (name, t) in tensors {
            let Some(rest) = name.strip_prefix(&prefix) else {
                continue;
            };
            if rest.starts_with("head.") {
                continue;
            }
            let t = t
                .to_dtype(DType::F32)
                .map_err(|e| bad(&file, e.to_string()))?;
            tower.push((rest.to_owned(), t));
        }
        tower.sort_by(|a, b| a.0.cmp(&b.0));
        Encoder::new(cfg, tower).map_err(|m| bad(&file, m))
    }

    pub fn config(&self) -> &EncoderConfig {
        &self.cfg
    }

    /// The tower's tensors, named without prefix, sorted by name.
    pub fn tensors(&self) -> &[(String, Tensor)] {
        &self.tensors
    }

    /// Embeddings `[n, hidden]` of `images` `[n, 3, S, S]`, normalised to [-1, 1] as SigLIP
    /// was trained.
    pub fn embed(&self, images: &Tensor) -> candle_core::Result<Tensor> {
        self.model.forward(images)?.mean(1)
    }
}

/// The vision settings of a `config.json`: under `vision_config`, or at the top for a vision
/// tower alone; Hugging Face's defaults where a setting is left out.
fn config_of(json: &serde_json::Value) -> Result<EncoderConfig, String> {
    let v = json.get("vision_config").unwrap_or(json);
    let model_type = v.get("model_type").and_then(|m| m.as_str());
    if let Some(t) = model_type
        && !t.starts_with("siglip")
    {
        return Err(format!(
            "model_type `{t}`: the detector's encoder is a SigLIP vision tower"
        ));
    }
    let num = |k: &str, default: usize| -> Result<usize, String> {
        match v.get(k) {
            None => Ok(default),
            Some(x) => x
                .as_u64()
                .and_then(|x| usize::try_from(x).ok())
                .ok_or_else(|| format!("`{k}` must be a positive integer, found {x}")),
        }
    };
    Ok(EncoderConfig {
        kind: SIGLIP.into(),
        hidden_size: num("hidden_size", 768)?,
        intermediate_size: num("intermediate_size", 3072)?,
        num_hidden_layers: num("num_hidden_layers", 12)?,
        num_attention_heads: num("num_attention_heads", 12)?,
        image_size: num("image_size", 224)?,
        patch_size: num("patch_size", 16)?,
        hidden_act: v
            .get("hidden_act")
            .and_then(|a| a.as_str())
            .unwrap_or("gelu_pytorch_tanh")
            .to_owned(),
        layer_norm_eps: v
            .get("layer_norm_eps")
            .and_then(|e| e.as_f64())
            .unwrap_or(1e-6),
    })
}

/// Writes a randomly initialised SigLIP vision tower of these settings as Hugging Face lays a
/// checkpoint out (`model.safetensors` with the tower under `vision_model.`, and `config.json`)
/// into `dir`: what the tests and the benchmark load in place of a downloaded one.
pub fn write_random_checkpoint(
    dir: &Path,
    cfg: &EncoderConfig,
    seed: u64,
) -> Result<(), DetectorError> {
    use rand::{Rng, SeedableRng};
    let bad = |message: String| DetectorError::Load {
        path: dir.display().to_string(),
        message,
    };
    cfg.validate().map_err(bad)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (h, i, p) = (cfg.hidden_size, cfg.intermediate_size, cfg.patch_size);
    let patches = (cfg.image_size / p).pow(2);
    let mut shapes: Vec<(String, Vec<usize>)> = vec![
        (PATCH.into(), vec![h, 3, p, p]),
        ("embeddings.patch_embedding.bias".into(), vec![h]),
        (
            "embeddings.position_embedding.weight".into(),
            vec![patches, h],
        ),
        ("post_layernorm.weight".into(), vec![h]),
        ("post_layernorm.bias".into(), vec![h]),
    ];
    for l in 0..cfg.num_hidden_layers {
        let at = |s: &str| format!("encoder.layers.{l}.{s}");
        for proj in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            shapes.push((at(&format!("self_attn.{proj}.weight")), vec![h, h]));
            shapes.push((at(&format!("self_attn.{proj}.bias")), vec![h]));
        }
        for norm in ["layer_norm1", "layer_norm2"] {
            shapes.push((at(&format!("{norm}.weight")), vec![h]));
            shapes.push((at(&format!("{norm}.bias")), vec![h]));
        }
        shapes.push((at("mlp.fc1.weight"), vec![i, h]));
        shapes.push((at("mlp.fc1.bias"), vec![i]));
        shapes.push((at("mlp.fc2.weight"), vec![h, i]));
        shapes.push((at("mlp.fc2.bias"), vec![h]));
    }
    let mut tensors = Vec::new();
    for (name, shape) in shapes {
        let n: usize = shape.iter().product();
        let values: Vec<f32> = if name.contains("norm") && name.ends_with(".weight") {
            vec![1.0; n]
        } else if name.ends_with(".bias") {
            vec![0.0; n]
        } else {
            let fan_in: usize = shape[1..].iter().product::<usize>().max(1);
            let bound = (3.0 / fan_in as f64).sqrt() as f32;
            (0..n).map(|_| rng.random_range(-bound..bound)).collect()
        };
        let t = Tensor::from_vec(values, shape, &Device::Cpu).map_err(|e| bad(e.to_string()))?;
        tensors.push((format!("vision_model.{name}"), t));
    }
    std::fs::create_dir_all(dir).map_err(|e| bad(e.to_string()))?;
    let named: Vec<(&str, &Tensor)> = tensors.iter().map(|(n, t)| (n.as_str(), t)).collect();
    safetensors::serialize_to_file(named, None, &dir.join("model.safetensors"))
        .map_err(|e| bad(e.to_string()))?;
    let config = serde_json::json!({
        "model_type": "siglip",
        "vision_config": {
            "model_type": "siglip_vision_model",
            "hidden_size": cfg.hidden_size,
            "intermediate_size": cfg.intermediate_size,
            "num_hidden_layers": cfg.num_hidden_layers,
            "num_attention_heads": cfg.num_attention_heads,
            "image_size": cfg.image_size,
            "patch_size": cfg.patch_size,
            "hidden_act": cfg.hidden_act,
            "layer_norm_eps": cfg.layer_norm_eps,
        }
    });
    std::fs::write(
        dir.join("config.json"),
        serde_json::to_string_pretty(&config).expect("JSON"),
    )
    .map_err(|e| bad(e.to_string()))
}

/// A tiny tower's settings (for the tests and the benchmark): 32×32 pixels in patches of 8,
/// two layers of width 32.
pub fn tiny() -> EncoderConfig {
    EncoderConfig {
        kind: SIGLIP.into(),
        hidden_size: 32,
        intermediate_size: 64,
        num_hidden_layers: 2,
        num_attention_heads: 4,
        image_size: 32,
        patch_size: 8,
        hidden_act: "gelu_pytorch_tanh".into(),
        layer_norm_eps: 1e-6,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tower_embeds_as_candle_transformers_siglip_did() {
        // The embeddings of two fixed images by a seeded three-layer tower, as candle-
        // transformers' `siglip::VisionModel` (0.11.1, without its head) computed them before
        // this implementation replaced it (the two agreed exactly on random images then).
        const THEIRS: [[f32; 6]; 2] = [
            [
                -0.01993775,
                0.03942837,
                1.0591415,
                -0.47923994,
                -0.07989923,
                -0.023012847,
            ],
            [
                0.07086396,
                -0.14913267,
                1.0633719,
                -0.3386969,
                -0.274179,
                -0.03932032,
            ],
        ];
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = tiny();
        cfg.num_hidden_layers = 3;
        write_random_checkpoint(dir.path(), &cfg, 5).unwrap();
        let enc = Encoder::from_checkpoint(dir.path()).unwrap();
        let wave: Vec<f32> = (0..2 * 3 * 32 * 32)
            .map(|i| (i as f32 * 0.37).sin())
            .collect();
        let images = Tensor::from_vec(wave, (2, 3, 32, 32), &Device::Cpu).unwrap();
        let ours: Vec<Vec<f32>> = enc.embed(&images).unwrap().to_vec2().unwrap();
        for (row, want) in ours.iter().zip(THEIRS) {
            for (got, want) in row.iter().zip(want) {
                assert!((got - want).abs() < 1e-5, "{row:?} against {THEIRS:?}");
            }
        }
    }

    #[test]
    fn a_written_checkpoint_loads_and_embeds_each_image() {
        let dir = tempfile::tempdir().unwrap();
        write_random_checkpoint(dir.path(), &tiny(), 3).unwrap();
        let enc = Encoder::from_checkpoint(dir.path()).unwrap();
        assert_eq!(enc.config(), &tiny());
        let x = Tensor::zeros((2, 3, 32, 32), DType::F32, &Device::Cpu).unwrap();
        assert_eq!(enc.embed(&x).unwrap().dims(), &[2, 32]);
    }

    #[test]
    fn a_checkpoint_without_a_tower_or_with_a_wrong_shape_is_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        write_random_checkpoint(dir.path(), &tiny(), 3).unwrap();
        // The config says three layers; the tensors hold two.
        let mut json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.path().join("config.json")).unwrap())
                .unwrap();
        json["vision_config"]["num_hidden_layers"] = 3.into();
        std::fs::write(dir.path().join("config.json"), json.to_string()).unwrap();
        let e = Encoder::from_checkpoint(dir.path())
            .unwrap_err()
            .to_string();
        assert!(e.contains("encoder.layers.2"), "{e}");
        let e = Encoder::from_checkpoint(&dir.path().join("absent"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("absent: no such checkpoint"), "{e}");
        let other = tempfile::tempdir().unwrap();
        let t = Tensor::zeros(4, DType::F32, &Device::Cpu).unwrap();
        safetensors::serialize_to_file(
            [("weight", &t)],
            None,
            &other.path().join("model.safetensors"),
        )
        .unwrap();
        std::fs::write(other.path().join("config.json"), "{}").unwrap();
        let e = Encoder::from_checkpoint(other.path())
            .unwrap_err()
            .to_string();
        assert!(e.contains("no SigLIP vision tower"), "{e}");
    }
}
