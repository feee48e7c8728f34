//! The completion head in the engine: `p = sigmoid(W·F + b)` over the VLA's features.
//!
//! A head is a safetensors file with `weight` (`[D]` or `[1, D]`, D = 1024 for pi0) and `bias`
//! (`[]` or `[1]`), both f32. [`Head::p`] is one elementwise product and a sum on candle's CPU
//! backend, a few microseconds per inference (`examples/head_cost.rs` measures it).
//!
//! [`fit`] trains a head by binary cross-entropy with logits on recorded features and the
//! paper's 1…1 0…0 labels.
//!
//! Invariants: loading checks names, shapes and dtypes and says which is wrong; `p` rejects
//! features of the wrong length or with non-finite values instead of producing a number.

pub mod fit;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::{DType, Device, Tensor};

#[derive(Debug, thiserror::Error)]
pub enum HeadError {
    #[error("{path}: {message}")]
    Load { path: String, message: String },
    #[error("features: {0}")]
    Features(String),
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
}

/// A loaded completion head.
#[derive(Debug, Clone)]
pub struct Head {
    /// `[D]`.
    weight: Tensor,
    bias: f32,
    pub path: PathBuf,
}

impl Head {
    pub fn new(weight: &[f32], bias: f32) -> Result<Head, HeadError> {
        Ok(Head {
            weight: Tensor::from_slice(weight, weight.len(), &Device::Cpu)?,
            bias,
            path: PathBuf::new(),
        })
    }

    pub fn load(path: &Path) -> Result<Head, HeadError> {
        let bad = |message: String| HeadError::Load {
            path: path.display().to_string(),
            message,
        };
        let tensors =
            candle_core::safetensors::load(path, &Device::Cpu).map_err(|e| bad(e.to_string()))?;
        let get = |name: &str| {
            tensors.get(name).ok_or_else(|| {
                bad(format!(
                    "no tensor `{name}` (a head holds `weight` and `bias`)"
                ))
            })
        };
        let weight = get("weight")?;
        if weight.dtype() != DType::F32 {
            return Err(bad(format!(
                "`weight` must be f32, found {:?}",
                weight.dtype()
            )));
        }
        let weight = match weight.dims() {
            [_] => weight.clone(),
            [1, _] => weight.flatten_all()?,
            other => {
                return Err(bad(format!(
                    "`weight` must have shape [D] or [1, D], found {other:?}"
                )));
            }
        };
        let bias = get("bias")?;
        if bias.dtype() != DType::F32 || bias.elem_count() != 1 {
            return Err(bad(format!(
                "`bias` must be one f32, found {:?} of shape {:?}",
                bias.dtype(),
                bias.dims()
            )));
        }
        let bias = bias.flatten_all()?.to_vec1::<f32>()?[0];
        Ok(Head {
            weight,
            bias,
            path: path.to_owned(),
        })
    }

    pub fn save(&self, path: &Path) -> Result<(), HeadError> {
        let mut map = HashMap::new();
        map.insert("weight", self.weight.clone());
        map.insert("bias", Tensor::from_slice(&[self.bias], 1, &Device::Cpu)?);
        candle_core::safetensors::save(&map, path)?;
        Ok(())
    }

    /// Width of the features the head reads.
    pub fn dim(&self) -> usize {
        self.weight.elem_count()
    }

    /// `sigmoid(W·F + b)`: the probability that the subtask is still in progress.
    pub fn p(&self, features: &[f32]) -> Result<f64, HeadError> {
        if features.len() != self.dim() {
            return Err(HeadError::Features(format!(
                "expected {} values for the head {}, found {}",
                self.dim(),
                self.path.display(),
                features.len()
            )));
        }
        if let Some(i) = features.iter().position(|v| !v.is_finite()) {
            return Err(HeadError::Features(format!("element {i} is not finite")));
        }
        let f = Tensor::from_slice(features, features.len(), &Device::Cpu)?;
        let logit = (&self.weight * &f)?.sum_all()?.to_scalar::<f32>()? + self.bias;
        Ok(sigmoid(f64::from(logit)))
    }

    pub fn weight(&self) -> Result<Vec<f32>, HeadError> {
        Ok(self.weight.to_vec1::<f32>()?)
    }

    pub fn bias(&self) -> f32 {
        self.bias
    }
}

/// The heads a task file names, by the name written in it (relative to the task file), each
/// file loaded once. A file that is missing or not a head is a diagnostic at the `head:` value
/// that names it, every such value reported at once.
pub fn load_named(
    loaded: &crate::spec::LoadedTask,
) -> Result<HashMap<String, Arc<Head>>, Box<crate::spec::TaskFileErrors>> {
    let mut heads = HashMap::new();
    let mut diagnostics = Vec::new();
    for r in loaded.files.iter().filter(|r| r.field == "head") {
        if heads.contains_key(&r.value) {
            continue;
        }
        let path = loaded.resolve(&r.value);
        match Head::load(&path) {
            Ok(h) => {
                heads.insert(r.value.clone(), Arc::new(h));
            }
            Err(e) => {
                let (message, label) = if path.exists() {
                    let why = match &e {
                        HeadError::Load { message, .. } => message.clone(),
                        other => other.to_string(),
                    };
                    (
                        format!(
                            "cannot load the completion head `{}`: {why}",
                            path.display()
                        ),
                        "not a completion head",
                    )
                } else {
                    (
                        format!("the completion head `{}` does not exist", path.display()),
                        "no such file",
                    )
                };
                diagnostics.push(
                    crate::spec::Diagnostic::new("head-unreadable", message, r.span, label)
                        .with_help(
                            "`head:` is a safetensors file with `weight` and `bias`, relative to \
                             the task file; `seqrun head fit` writes one",
                        ),
                );
            }
        }
    }
    if diagnostics.is_empty() {
        Ok(heads)
    } else {
        Err(Box::new(loaded.errors(diagnostics)))
    }
}

pub fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn p_is_the_sigmoid_of_the_affine_map() {
        let h = Head::new(&[1.0, -2.0, 0.5], 0.25).unwrap();
        let p = h.p(&[0.5, 0.25, 2.0]).unwrap();
        // 0.5 - 0.5 + 1.0 + 0.25 = 1.25
        assert!((p - sigmoid(1.25)).abs() < 1e-7);
        assert!(h.p(&[1.0]).is_err());
        assert!(h.p(&[1.0, f32::NAN, 0.0]).is_err());
    }

    #[test]
    fn heads_round_trip_through_safetensors_and_bad_files_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("head.safetensors");
        let h = Head::new(&[0.5; 8], -1.0).unwrap();
        h.save(&path).unwrap();
        let back = Head::load(&path).unwrap();
        assert_eq!(back.weight().unwrap(), vec![0.5; 8]);
        assert_eq!(back.bias(), -1.0);
        std::fs::write(&path, b"not safetensors").unwrap();
        let err = Head::load(&path).unwrap_err().to_string();
        assert!(err.contains("head.safetensors"), "{err}");
    }
}
