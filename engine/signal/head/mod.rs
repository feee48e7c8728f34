//! The completion head in the engine: `p = sigmoid(W·F + b)` over the VLA's features.
//!
//! A head is a safetensors file with `weight` (`[D]` or `[1, D]`, D = 1024 for pi0) and `bias`
//! (`[]` or `[1]`), both f32. A multi-output head has `weight` `[K, D]`, `bias` `[K]` and
//! `names`, the K output names (UTF-8, joined by newlines, as u8): one is `p`, the others are
//! named outputs beside it, each `sigmoid(W_k·F + b_k)`, as a reply's `outputs` would be.
//! [`Head::p`] is one small matrix product on candle's CPU backend, a few microseconds per
//! inference (`examples/head_cost.rs` measures it).
//!
//! [`fit`] trains a head by binary cross-entropy with logits on recorded features and the
//! paper's 1…1 0…0 labels.
//!
//! Invariants: loading checks names, shapes and dtypes and says which is wrong; `p` rejects
//! features of the wrong length or with non-finite values instead of producing a number.

pub mod fit;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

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

/// A loaded completion head: `p` and, for a multi-output head, named outputs beside it.
#[derive(Debug, Clone)]
pub struct Head {
    /// `[K, D]`: one row per output.
    weight: Tensor,
    /// `K` values.
    bias: Vec<f32>,
    /// `K` names, one of them `p`.
    names: Vec<String>,
    /// The row of `p`.
    p_row: usize,
    pub path: PathBuf,
}

/// The name of the completion probability among a head's outputs.
pub const P: &str = "p";

impl Head {
    /// A single-output head: `p = sigmoid(W·F + b)`.
    pub fn new(weight: &[f32], bias: f32) -> Result<Head, HeadError> {
        Head::multi(weight, &[bias], vec![P.to_owned()])
    }

    /// A head with one row of `weight` (row-major, `[K, D]`) and one `bias` per name; one
    /// name must be `p`.
    pub fn multi(weight: &[f32], bias: &[f32], names: Vec<String>) -> Result<Head, HeadError> {
        let k = names.len();
        let p_row = check_names(&names).map_err(HeadError::Features)?;
        if k == 0 || bias.len() != k || weight.len() % k != 0 || weight.is_empty() {
            return Err(HeadError::Features(format!(
                "a head with {k} outputs needs {k} biases and {k} rows of weights, found {} and {} values",
                bias.len(),
                weight.len()
            )));
        }
        Ok(Head {
            weight: Tensor::from_slice(weight, (k, weight.len() / k), &Device::Cpu)?,
            bias: bias.to_vec(),
            names,
            p_row,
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
                    "no tensor `{name}` (a head holds `weight` and `bias`, and `names` with several outputs)"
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
            [d] => weight.reshape((1, *d))?,
            [_, _] => weight.clone(),
            other => {
                return Err(bad(format!(
                    "`weight` must have shape [D] or [K, D], found {other:?}"
                )));
            }
        };
        let k = weight.dims()[0];
        let names = match tensors.get("names") {
            None if k == 1 => vec![P.to_owned()],
            None => {
                return Err(bad(format!(
                    "`weight` has {k} rows but there is no `names` tensor naming them"
                )));
            }
            Some(t) => decode_names(t).map_err(bad)?,
        };
        if names.len() != k {
            return Err(bad(format!(
                "`names` names {} outputs but `weight` has {k} rows",
                names.len()
            )));
        }
        let p_row = check_names(&names).map_err(bad)?;
        let bias = get("bias")?;
        if bias.dtype() != DType::F32 || bias.elem_count() != k {
            return Err(bad(format!(
                "`bias` must be {k} f32, found {:?} of shape {:?}",
                bias.dtype(),
                bias.dims()
            )));
        }
        let bias = bias.flatten_all()?.to_vec1::<f32>()?;
        Ok(Head {
            weight,
            bias,
            names,
            p_row,
            path: path.to_owned(),
        })
    }

    pub fn save(&self, path: &Path) -> Result<(), HeadError> {
        let mut map = HashMap::new();
        let k = self.names.len();
        if k == 1 {
            // A single-output head keeps the `[D]` layout single-output tools expect.
            map.insert("weight", self.weight.flatten_all()?);
        } else {
            map.insert("weight", self.weight.clone());
            map.insert("names", encode_names(&self.names)?);
        }
        map.insert("bias", Tensor::from_slice(&self.bias, k, &Device::Cpu)?);
        candle_core::safetensors::save(&map, path)?;
        Ok(())
    }

    /// Width of the features the head reads.
    pub fn dim(&self) -> usize {
        self.weight.dims()[1]
    }

    /// The outputs' names, `p` among them.
    pub fn names(&self) -> &[String] {
        &self.names
    }

    fn logits(&self, features: &[f32]) -> Result<Vec<f32>, HeadError> {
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
        let f = Tensor::from_slice(features, (features.len(), 1), &Device::Cpu)?;
        let rows = self.weight.matmul(&f)?.flatten_all()?.to_vec1::<f32>()?;
        Ok(rows.iter().zip(&self.bias).map(|(x, b)| x + b).collect())
    }

    /// `sigmoid(W·F + b)`: the probability that the subtask is still in progress.
    pub fn p(&self, features: &[f32]) -> Result<f64, HeadError> {
        Ok(sigmoid(f64::from(self.logits(features)?[self.p_row])))
    }

    /// `p` and the other outputs by name, each `sigmoid(W_k·F + b_k)`.
    pub fn outputs(
        &self,
        features: &[f32],
    ) -> Result<(f64, std::collections::BTreeMap<String, f64>), HeadError> {
        let logits = self.logits(features)?;
        let mut out = std::collections::BTreeMap::new();
        for (k, (name, x)) in self.names.iter().zip(&logits).enumerate() {
            if k != self.p_row {
                out.insert(name.clone(), sigmoid(f64::from(*x)));
            }
        }
        Ok((sigmoid(f64::from(logits[self.p_row])), out))
    }

    /// Whether it has outputs beside `p`.
    pub fn has_outputs(&self) -> bool {
        self.names.len() > 1
    }

    /// All weights, row-major `[K, D]` (for a single-output head, `W`).
    pub fn weight(&self) -> Result<Vec<f32>, HeadError> {
        Ok(self.weight.flatten_all()?.to_vec1::<f32>()?)
    }

    /// The bias of `p`.
    pub fn bias(&self) -> f32 {
        self.bias[self.p_row]
    }

    pub fn biases(&self) -> &[f32] {
        &self.bias
    }
}

/// The row of `p`; names must be unique, non-empty, and one of them `p`.
fn check_names(names: &[String]) -> Result<usize, String> {
    for (i, n) in names.iter().enumerate() {
        if n.is_empty() || n.contains('\n') {
            return Err(format!("output name {i} is empty or holds a newline"));
        }
        if names[..i].contains(n) {
            return Err(format!("output `{n}` is named twice"));
        }
    }
    names
        .iter()
        .position(|n| n == P)
        .ok_or_else(|| format!("no output is named `p` (found {})", names.join(", ")))
}

/// `names` as a head or data file stores it: the UTF-8 names joined by newlines, as u8.
pub fn encode_names(names: &[String]) -> Result<Tensor, HeadError> {
    let bytes = names.join("\n").into_bytes();
    Ok(Tensor::from_slice(&bytes, bytes.len(), &Device::Cpu)?)
}

pub fn decode_names(t: &Tensor) -> Result<Vec<String>, String> {
    if t.dtype() != DType::U8 || t.dims().len() != 1 {
        return Err(format!(
            "`names` must be u8 of one dimension (UTF-8 names joined by newlines), found {:?} of shape {:?}",
            t.dtype(),
            t.dims()
        ));
    }
    let bytes = t.to_vec1::<u8>().map_err(|e| e.to_string())?;
    let text = String::from_utf8(bytes).map_err(|_| "`names` is not UTF-8".to_owned())?;
    Ok(text.split('\n').map(str::to_owned).collect())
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

    #[test]
    fn a_multi_output_head_gives_p_and_named_outputs() {
        let names = vec!["bowl_full".to_owned(), P.to_owned()];
        let h = Head::multi(&[1.0, 0.0, 0.0, -1.0], &[0.0, 0.5], names.clone()).unwrap();
        let (p, out) = h.outputs(&[2.0, 1.0]).unwrap();
        assert!((p - sigmoid(-0.5)).abs() < 1e-7);
        assert!((out["bowl_full"] - sigmoid(2.0)).abs() < 1e-7);
        assert_eq!(out.len(), 1);
        assert!((h.p(&[2.0, 1.0]).unwrap() - p).abs() < 1e-12);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("multi.safetensors");
        h.save(&path).unwrap();
        let back = Head::load(&path).unwrap();
        assert_eq!(back.names(), names);
        assert_eq!(back.weight().unwrap(), [1.0, 0.0, 0.0, -1.0]);
        assert_eq!(back.biases(), [0.0, 0.5]);
        // Without `p`, or with names that do not match the rows, it is refused.
        assert!(Head::multi(&[1.0, 1.0], &[0.0, 0.0], vec!["a".into(), "b".into()]).is_err());
        assert!(Head::multi(&[1.0, 1.0], &[0.0], vec![P.into(), "b".into()]).is_err());
    }
}
