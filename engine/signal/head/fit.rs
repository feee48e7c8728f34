//! Fitting a completion head: binary cross-entropy with logits, by candle's autograd.
//!
//! Data: a safetensors file with `features` `[N, D]` (f32), `labels` `[N]` (1 while the
//! subtask is in progress, 0 once it is complete: the paper's 1…1 0…0 per episode; any numeric
//! dtype) and `episode` `[N]` (which episode each row comes from; any numeric dtype). With
//! several label columns, `labels` is `[N, K]` and `names` names them (as in a head file: UTF-8
//! names joined by newlines, as u8), one of them `p`; the others, 0 or 1 too, become the
//! head's named outputs, fitted jointly with `p`. The last
//! `holdout` fraction of the episodes (by id) is held out; the loss is the numerically stable
//! `max(x, 0) − x·y + log(1 + e^−|x|)` over the logits `x`, minimised by full-batch gradient
//! descent with a small L2 penalty.

use std::collections::{BTreeSet, HashMap};
use std::path::Path;

use candle_core::{DType, Device, Tensor, Var};

use super::{Head, HeadError};
use crate::stats::{entropy, ks_statistic};

pub struct Data {
    pub features: Vec<f32>,
    pub dim: usize,
    /// The `p` column.
    pub labels: Vec<f32>,
    pub episodes: Vec<u32>,
    /// Label columns beyond `p`, by name: the named outputs a head fitted on them gives.
    pub outputs: Vec<(String, Vec<f32>)>,
}

impl Data {
    pub fn len(&self) -> usize {
        self.labels.len()
    }

    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }

    pub fn load(path: &Path) -> Result<Data, HeadError> {
        let bad = |message: String| HeadError::Load {
            path: path.display().to_string(),
            message,
        };
        let t =
            candle_core::safetensors::load(path, &Device::Cpu).map_err(|e| bad(e.to_string()))?;
        let get = |name: &str| {
            t.get(name).ok_or_else(|| {
                bad(format!(
                    "no tensor `{name}` (data holds `features`, `labels`, `episode`)"
                ))
            })
        };
        let f = get("features")?;
        let [n, dim] = f.dims() else {
            return Err(bad(format!(
                "`features` must be [N, D], found {:?}",
                f.dims()
            )));
        };
        let (n, dim) = (*n, *dim);
        let features = f.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let vec = |name: &str| -> Result<Vec<f64>, HeadError> {
            let v = get(name)?;
            if v.elem_count() != n {
                return Err(bad(format!(
                    "`{name}` must have {n} values, found {}",
                    v.elem_count()
                )));
            }
            Ok(v.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?)
        };
        let l = get("labels")?;
        let (k, names) = match l.dims() {
            [m] if *m == n => (1, vec![super::P.to_owned()]),
            [m, k] if *m == n => {
                let names = match t.get("names") {
                    Some(t) => super::decode_names(t).map_err(bad)?,
                    None if *k == 1 => vec![super::P.to_owned()],
                    None => {
                        return Err(bad(format!(
                            "`labels` has {k} columns but there is no `names` tensor naming them"
                        )));
                    }
                };
                (*k, names)
            }
            other => {
                return Err(bad(format!(
                    "`labels` must be [{n}] or [{n}, K], found {other:?}"
                )));
            }
        };
        if names.len() != k {
            return Err(bad(format!(
                "`names` names {} columns but `labels` has {k}",
                names.len()
            )));
        }
        let p_col = super::check_names(&names).map_err(bad)?;
        let all: Vec<f32> = l
            .to_dtype(DType::F64)?
            .flatten_all()?
            .to_vec1::<f64>()?
            .into_iter()
            .map(|v| v as f32)
            .collect();
        if all.iter().any(|&v| v != 0.0 && v != 1.0) {
            return Err(bad("`labels` must be 0 or 1".into()));
        }
        let column = |c: usize| (0..n).map(|i| all[i * k + c]).collect::<Vec<f32>>();
        let labels = column(p_col);
        let outputs = (0..k)
            .filter(|&c| c != p_col)
            .map(|c| (names[c].clone(), column(c)))
            .collect();
        let episodes = vec("episode")?.into_iter().map(|e| e as u32).collect();
        Ok(Data {
            features,
            dim,
            labels,
            episodes,
            outputs,
        })
    }

    pub fn save(&self, path: &Path) -> Result<(), HeadError> {
        let n = self.len();
        let mut map = HashMap::new();
        map.insert(
            "features",
            Tensor::from_slice(&self.features, (n, self.dim), &Device::Cpu)?,
        );
        if self.outputs.is_empty() {
            map.insert("labels", Tensor::from_slice(&self.labels, n, &Device::Cpu)?);
        } else {
            let (names, y) = self.label_matrix();
            map.insert(
                "labels",
                Tensor::from_slice(&y, (n, names.len()), &Device::Cpu)?,
            );
            map.insert("names", super::encode_names(&names)?);
        }
        map.insert(
            "episode",
            Tensor::from_slice(&self.episodes, n, &Device::Cpu)?,
        );
        candle_core::safetensors::save(&map, path)?;
        Ok(())
    }

    /// The label columns' names (`p` first) and the labels row-major `[N, K]`.
    fn label_matrix(&self) -> (Vec<String>, Vec<f32>) {
        let mut names = vec![super::P.to_owned()];
        names.extend(self.outputs.iter().map(|(n, _)| n.clone()));
        let mut y = Vec::with_capacity(self.len() * names.len());
        for i in 0..self.len() {
            y.push(self.labels[i]);
            y.extend(self.outputs.iter().map(|(_, c)| c[i]));
        }
        (names, y)
    }

    fn subset(&self, keep: impl Fn(u32) -> bool) -> Data {
        let mut out = Data {
            features: Vec::new(),
            dim: self.dim,
            labels: Vec::new(),
            episodes: Vec::new(),
            outputs: self
                .outputs
                .iter()
                .map(|(n, _)| (n.clone(), Vec::new()))
                .collect(),
        };
        for i in 0..self.len() {
            if keep(self.episodes[i]) {
                out.features
                    .extend_from_slice(&self.features[i * self.dim..(i + 1) * self.dim]);
                out.labels.push(self.labels[i]);
                out.episodes.push(self.episodes[i]);
                for (o, (_, c)) in out.outputs.iter_mut().zip(&self.outputs) {
                    o.1.push(c[i]);
                }
            }
        }
        out
    }
}

pub struct FitOptions {
    pub epochs: usize,
    pub learning_rate: f64,
    pub holdout: f64,
    pub l2: f64,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            epochs: 300,
            learning_rate: 0.5,
            holdout: 0.2,
            l2: 1e-4,
        }
    }
}

/// How well a head separates the phases on some data.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Metrics {
    pub loss: f64,
    pub accuracy: f64,
    /// Entropy of the predicted `p`, over 10 equal bins of [0, 1], in bits.
    pub entropy_bits: f64,
    /// Two-sample Kolmogorov–Smirnov statistic between `p` of the in-progress rows and `p` of
    /// the completed rows.
    pub ks: f64,
}

pub struct FitReport {
    /// Accuracy of each named output beside `p`: on the training rows, and held out.
    pub outputs: Vec<(String, f64, Option<f64>)>,
    pub train_rows: usize,
    pub held_out_rows: usize,
    pub train_episodes: usize,
    pub held_out_episodes: usize,
    pub train: Metrics,
    pub held_out: Option<Metrics>,
}

/// `max(x, 0) − x·y + log(1 + e^−|x|)`, averaged.
fn bce_with_logits(x: &Tensor, y: &Tensor) -> candle_core::Result<Tensor> {
    let softplus = (x.abs()?.neg()?.exp()? + 1.0)?.log()?;
    ((x.relu()? - (x * y)?)? + softplus)?.mean_all()
}

/// Fits a head; `progress` is called after each epoch with its training loss.
pub fn fit(
    data: &Data,
    opts: &FitOptions,
    mut progress: impl FnMut(usize, f64),
) -> Result<(Head, FitReport), HeadError> {
    if data.is_empty() {
        return Err(HeadError::Features("no rows to fit".into()));
    }
    let episodes: Vec<u32> = data
        .episodes
        .iter()
        .copied()
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    let held = ((episodes.len() as f64) * opts.holdout).round() as usize;
    let held = held.min(episodes.len().saturating_sub(1));
    let cut = episodes[episodes.len() - held..].first().copied();
    let is_held = |e: u32| cut.is_some_and(|c| e >= c);
    let train = data.subset(|e| !is_held(e));
    let test = data.subset(is_held);

    let dev = Device::Cpu;
    let n = train.len();
    let (names, labels) = train.label_matrix();
    let k = names.len();
    let x = Tensor::from_slice(&train.features, (n, data.dim), &dev)?;
    let y = Tensor::from_slice(&labels, (n, k), &dev)?;
    let w = Var::zeros((data.dim, k), DType::F32, &dev)?;
    let b = Var::zeros((1, k), DType::F32, &dev)?;
    for epoch in 0..opts.epochs {
        let logits = x.matmul(w.as_tensor())?.broadcast_add(b.as_tensor())?;
        let penalty = (w.as_tensor().sqr()?.sum_all()? * (opts.l2 / 2.0))?;
        let loss = (bce_with_logits(&logits, &y)? + penalty)?;
        let grads = loss.backward()?;
        for v in [&w, &b] {
            if let Some(g) = grads.get(v.as_tensor()) {
                v.set(&(v.as_tensor() - (g * opts.learning_rate)?)?)?;
            }
        }
        progress(epoch + 1, f64::from(loss.to_scalar::<f32>()?));
    }
    // One row per output: the transpose of the fitted [D, K].
    let weight = w
        .as_tensor()
        .t()?
        .contiguous()?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let bias = b.as_tensor().flatten_all()?.to_vec1::<f32>()?;
    let head = Head::multi(&weight, &bias, names)?;
    let accuracy = |d: &Data, c: usize| -> Result<f64, HeadError> {
        let mut right = 0usize;
        for i in 0..d.len() {
            let (_, out) = head.outputs(&d.features[i * d.dim..(i + 1) * d.dim])?;
            let (name, col) = &d.outputs[c];
            right += usize::from((out[name] >= 0.5) == (col[i] == 1.0));
        }
        Ok(right as f64 / d.len().max(1) as f64)
    };
    let mut outputs = Vec::new();
    for (c, (name, _)) in data.outputs.iter().enumerate() {
        let held = if test.is_empty() {
            None
        } else {
            Some(accuracy(&test, c)?)
        };
        outputs.push((name.clone(), accuracy(&train, c)?, held));
    }
    let report = FitReport {
        outputs,
        train_rows: train.len(),
        held_out_rows: test.len(),
        train_episodes: episodes.len() - held,
        held_out_episodes: held,
        train: metrics(&head, &train)?,
        held_out: if test.is_empty() {
            None
        } else {
            Some(metrics(&head, &test)?)
        },
    };
    Ok((head, report))
}

/// The head's loss, accuracy, entropy and KS statistic on some data.
pub fn metrics(head: &Head, data: &Data) -> Result<Metrics, HeadError> {
    let mut loss = 0.0;
    let mut correct = 0usize;
    let mut ps = Vec::with_capacity(data.len());
    let (mut going, mut done) = (Vec::new(), Vec::new());
    for i in 0..data.len() {
        let p = head.p(&data.features[i * data.dim..(i + 1) * data.dim])?;
        let y = f64::from(data.labels[i]);
        let pc = p.clamp(1e-12, 1.0 - 1e-12);
        loss -= y * pc.ln() + (1.0 - y) * (1.0 - pc).ln();
        correct += usize::from((p >= 0.5) == (y == 1.0));
        ps.push(p);
        if y == 1.0 {
            going.push(p);
        } else {
            done.push(p);
        }
    }
    let n = data.len().max(1) as f64;
    Ok(Metrics {
        loss: loss / n,
        accuracy: correct as f64 / n,
        entropy_bits: entropy(&ps, 10, 2.0),
        ks: ks_statistic(&going, &done),
    })
}

/// The logit of a probability, for tests and tools.
pub fn logit(p: f64) -> f64 {
    (p / (1.0 - p)).ln()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::signal::head::sigmoid;

    #[test]
    fn entropy_and_ks_by_hand() {
        // Two bins equally filled: 1 bit.
        assert!((entropy(&[0.05, 0.95], 10, 2.0) - 1.0).abs() < 1e-12);
        assert_eq!(entropy(&[0.5, 0.5, 0.5], 10, 2.0), 0.0);
        assert_eq!(ks_statistic(&[0.9, 0.95], &[0.05, 0.1]), 1.0);
        assert!((ks_statistic(&[0.1, 0.5, 0.9], &[0.5]) - 1.0 / 3.0).abs() < 1e-12);
        assert!((sigmoid(logit(0.3)) - 0.3).abs() < 1e-12);
    }

    #[test]
    fn fitting_separates_two_clusters() {
        // In progress: features near +1 on dimension 0; complete: near -1.
        let mut data = Data {
            features: Vec::new(),
            dim: 4,
            labels: Vec::new(),
            episodes: Vec::new(),
            outputs: Vec::new(),
        };
        for e in 0..10u32 {
            for k in 0..20 {
                let going = k < 14;
                let s = if going { 1.0 } else { -1.0 };
                let jitter = ((e * 31 + k * 7) % 10) as f32 / 50.0;
                data.features
                    .extend_from_slice(&[s + jitter, jitter, -jitter, 0.3]);
                data.labels.push(if going { 1.0 } else { 0.0 });
                data.episodes.push(e);
            }
        }
        let mut epochs = 0;
        let (head, report) = fit(&data, &FitOptions::default(), |e, _| epochs = e).unwrap();
        assert_eq!(epochs, 300);
        assert_eq!((report.train_episodes, report.held_out_episodes), (8, 2));
        let held = report.held_out.unwrap();
        assert_eq!(held.accuracy, 1.0);
        assert_eq!(held.ks, 1.0);
        assert!(held.loss < 0.1, "{}", held.loss);
        assert!(head.p(&[1.0, 0.0, 0.0, 0.3]).unwrap() > 0.9);
        assert!(head.p(&[-1.0, 0.0, 0.0, 0.3]).unwrap() < 0.1);
        assert!(!head.has_outputs());
    }

    #[test]
    fn several_label_columns_fit_named_outputs_beside_p() {
        // `p` follows dimension 0; `bowl_full` follows dimension 1, independently.
        let mut data = Data {
            features: Vec::new(),
            dim: 3,
            labels: Vec::new(),
            episodes: Vec::new(),
            outputs: vec![("bowl_full".into(), Vec::new())],
        };
        for e in 0..10u32 {
            for k in 0..20u32 {
                let going = k < 12;
                let full = (k + e) % 3 == 0;
                let s = if going { 1.0 } else { -1.0 };
                let f = if full { 1.0 } else { -1.0 };
                let jitter = ((e * 13 + k * 5) % 10) as f32 / 40.0;
                data.features
                    .extend_from_slice(&[s + jitter, f - jitter, 0.2]);
                data.labels.push(if going { 1.0 } else { 0.0 });
                data.outputs[0].1.push(if full { 1.0 } else { 0.0 });
                data.episodes.push(e);
            }
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("data.safetensors");
        data.save(&path).unwrap();
        let back = Data::load(&path).unwrap();
        assert_eq!(back.labels, data.labels);
        assert_eq!(back.outputs, data.outputs);
        let (head, report) = fit(&back, &FitOptions::default(), |_, _| {}).unwrap();
        assert_eq!(head.names(), ["p", "bowl_full"]);
        assert_eq!(report.held_out.unwrap().accuracy, 1.0);
        assert_eq!(report.outputs.len(), 1);
        assert_eq!(report.outputs[0].0, "bowl_full");
        assert_eq!(report.outputs[0].2, Some(1.0));
        let (p, out) = head.outputs(&[1.0, -1.0, 0.2]).unwrap();
        assert!(p > 0.9 && out["bowl_full"] < 0.1, "{p} {out:?}");
        let (p, out) = head.outputs(&[-1.0, 1.0, 0.2]).unwrap();
        assert!(p < 0.1 && out["bowl_full"] > 0.9, "{p} {out:?}");
    }
}
