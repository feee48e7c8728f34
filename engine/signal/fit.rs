//! Fitting a completion detector: binary cross-entropy on labelled frames (the paper's 1…1 0…0
//! per episode), minimised with AdamW by candle's autograd on the CPU, in shuffled minibatches.
//!
//! [`Examples`] holds the frames, already downscaled to the detector's input size by
//! [`super::detector::downscale`] (so fitting sees exactly what inference will); the caller
//! fills it from a dataset (`seqrun head fit DATASET --detector` reads a LeRobot dataset
//! through `crate::dataset`). The last `holdout` fraction of the episodes (by index) is held out.
//! Each frame's loss is on its own prompt's column only. Everything that draws a random number
//! — the weights' initialisation, the order of the minibatches — draws it from one ChaCha8
//! generator seeded with `seed`, so a fit is deterministic for a seed. An ensemble of
//! `members` networks fits each in turn on the same frames, member k from `seed + k`: member k
//! is the network a fit of one with seed `seed + k` gives; the reports are of the ensemble's
//! `p`, combined by `combine`.

use std::collections::BTreeSet;
use std::sync::Arc;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::Optimizer;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::detector::{
    Combine, Config, Detector, DetectorError, Encoder, ImageRef, Layout, Net, downscale,
    image_tensor, state_tensor,
};
use crate::signal::head::fit::Metrics;
use crate::stats::{entropy, ks_statistic};

/// Labelled frames, downscaled (or, with a frozen encoder, as the encoder's embeddings: each
/// frame goes through the encoder once, when it is added).
pub struct Examples {
    /// Height and width the images are downscaled to.
    pub input: [usize; 2],
    pub cameras: Vec<String>,
    pub state_dim: usize,
    /// Which values of the robot's state those are (`Config::state_index`); `None`: the first
    /// `state_dim`. The frames pushed carry the values already picked.
    pub state_index: Option<Vec<usize>>,
    /// The names of those values, where the data names the state's (`Config::state_names`).
    pub state_names: Option<Vec<String>>,
    /// The prompts in order of first appearance.
    pub prompts: Vec<String>,
    /// `[n, cameras, 3, h, w]` (no encoder).
    pixels: Vec<u8>,
    /// The frozen encoder, and `[n, cameras · width]` its embeddings of the frames.
    encoder: Option<Arc<Encoder>>,
    features: Vec<f32>,
    /// `[n, state_dim]`.
    state: Vec<f32>,
    /// 1 in progress, 0 done.
    labels: Vec<f32>,
    prompt: Vec<usize>,
    episode: Vec<u32>,
}

impl Examples {
    pub fn new(input: [usize; 2], cameras: Vec<String>, state_dim: usize) -> Examples {
        Examples {
            input,
            cameras,
            state_dim,
            state_index: None,
            state_names: None,
            prompts: Vec::new(),
            pixels: Vec::new(),
            encoder: None,
            features: Vec::new(),
            state: Vec::new(),
            labels: Vec::new(),
            prompt: Vec::new(),
            episode: Vec::new(),
        }
    }

    /// Frames for a detector over a frozen encoder: each camera resized to its square input.
    pub fn with_encoder(encoder: Arc<Encoder>, cameras: Vec<String>, state_dim: usize) -> Examples {
        let s = encoder.config().image_size;
        Examples {
            encoder: Some(encoder),
            ..Examples::new([s, s], cameras, state_dim)
        }
    }

    /// The frozen encoder the frames go through, if any.
    pub fn encoder(&self) -> Option<&Encoder> {
        self.encoder.as_deref()
    }

    pub fn len(&self) -> usize {
        self.labels.len()
    }

    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }

    /// Adds one frame: its episode, prompt, state, camera images (each by name; every camera
    /// of [`Examples::cameras`] must be there) and whether the subtask is still in progress.
    pub fn push(
        &mut self,
        episode: u32,
        prompt: &str,
        state: &[f32],
        images: &[ImageRef<'_>],
        in_progress: bool,
    ) -> Result<(), DetectorError> {
        let bad = |field: String, message: String| DetectorError::Input { field, message };
        if state.len() != self.state_dim {
            return Err(bad(
                "observation.state".into(),
                format!("{} values, expected {}", state.len(), self.state_dim),
            ));
        }
        if let Some(i) = state.iter().position(|v| !v.is_finite()) {
            return Err(bad(format!("observation.state[{i}]"), "not finite".into()));
        }
        let [h, w] = self.input;
        let mut pixels = vec![0u8; self.cameras.len() * 3 * h * w];
        for (k, cam) in self.cameras.iter().enumerate() {
            let img = images
                .iter()
                .find(|i| i.name == cam)
                .ok_or_else(|| bad(format!("observation.images.{cam}"), "missing".into()))?;
            let from = Layout::of(img)?;
            let o = k * 3 * h * w;
            downscale(img.data, from, [h, w], &mut pixels[o..o + 3 * h * w]);
        }
        match &self.encoder {
            None => self.pixels.extend_from_slice(&pixels),
            Some(enc) if !self.cameras.is_empty() => {
                // The encoder's normalisation: [0, 255] to [-1, 1].
                let v: Vec<f32> = pixels.iter().map(|&x| f32::from(x) / 127.5 - 1.0).collect();
                let x = Tensor::from_vec(v, (self.cameras.len(), 3, h, w), &Device::Cpu)?;
                let e = enc.embed(&x)?.flatten_all()?.to_vec1::<f32>()?;
                self.features.extend_from_slice(&e);
            }
            Some(_) => {}
        }
        let p = match self.prompts.iter().position(|p| p == prompt) {
            Some(p) => p,
            None => {
                self.prompts.push(prompt.to_owned());
                self.prompts.len() - 1
            }
        };
        self.state.extend_from_slice(state);
        self.labels.push(if in_progress { 1.0 } else { 0.0 });
        self.prompt.push(p);
        self.episode.push(episode);
        Ok(())
    }

    /// Labels a done frame as still in progress until the label has held for `frames(prompt)`
    /// frames of its episode in a row (frames in the order they were added): the detector then
    /// says done once the work has stayed done for that long, trading that much lateness for a
    /// boundary that its errors do not cross early. Returns how many frames it relabelled.
    pub fn settle(&mut self, frames: impl Fn(&str) -> usize) -> usize {
        let frames: Vec<usize> = self.prompts.iter().map(|p| frames(p)).collect();
        let mut run = 0usize;
        let mut changed = 0;
        for i in 0..self.len() {
            if i == 0 || self.episode[i] != self.episode[i - 1] || self.labels[i] == 1.0 {
                run = 0;
            }
            if self.labels[i] == 0.0 {
                run += 1;
                if run <= frames[self.prompt[i]] {
                    self.labels[i] = 1.0;
                    changed += 1;
                }
            }
        }
        changed
    }

    fn frame_pixels(&self, i: usize) -> &[u8] {
        let n = self.cameras.len() * 3 * self.input[0] * self.input[1];
        &self.pixels[i * n..(i + 1) * n]
    }

    fn frame_features(&self, i: usize) -> &[f32] {
        let n = self.feature_width();
        &self.features[i * n..(i + 1) * n]
    }

    fn feature_width(&self) -> usize {
        self.encoder
            .as_ref()
            .map_or(0, |e| self.cameras.len() * e.config().width())
    }

    fn frame_state(&self, i: usize) -> &[f32] {
        &self.state[i * self.state_dim..(i + 1) * self.state_dim]
    }
}

pub struct FitOptions {
    pub epochs: usize,
    pub batch: usize,
    pub learning_rate: f64,
    pub weight_decay: f64,
    pub holdout: f64,
    pub seed: u64,
    /// Networks fitted (seeds `seed`, `seed + 1`, …).
    pub members: usize,
    /// How the members' `p` are combined.
    pub combine: Combine,
    /// Each training image moved by up to this many pixels of the input size, up or down and
    /// left or right, drawn afresh per camera, frame and epoch (the border repeated); 0: as
    /// recorded. A small network learns where things lie in its few pixels; a camera that sits
    /// a little differently, or a part that hangs a little differently in its gripper, is then
    /// a scene it has not seen. Fitting only: the detector computes the same at inference.
    pub shift: usize,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            epochs: 15,
            batch: 64,
            learning_rate: 2e-3,
            weight_decay: 1e-4,
            holdout: 0.2,
            seed: 0,
            members: 1,
            combine: Combine::All,
            shift: 0,
        }
    }
}

/// The paper's Table I figures and the loss and accuracy, for one set of frames.
pub struct Split {
    pub rows: usize,
    pub episodes: usize,
    pub overall: Metrics,
    /// Per prompt, in [`Examples::prompts`]' order, its frames and figures; `None` where the
    /// split has no frame of it.
    pub per_prompt: Vec<Option<(usize, Metrics)>>,
}

pub struct FitReport {
    pub prompts: Vec<String>,
    pub train: Split,
    pub held_out: Option<Split>,
}

/// Progress: after each minibatch, `(member, epoch, batch, batches per epoch, the batch's
/// loss)`, counting from 1.
pub type Progress<'a> = &'a mut dyn FnMut(usize, usize, usize, usize, f64);

/// Fits a detector on the training split and reports on both splits.
pub fn fit(
    ex: &Examples,
    opts: &FitOptions,
    progress: Progress<'_>,
) -> Result<(Detector, FitReport), DetectorError> {
    let bad = |m: String| DetectorError::Input {
        field: "dataset".into(),
        message: m,
    };
    if ex.is_empty() {
        return Err(bad("no frames to fit".into()));
    }
    let episodes: Vec<u32> = ex
        .episode
        .iter()
        .copied()
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    let held = (((episodes.len() as f64) * opts.holdout).round() as usize)
        .min(episodes.len().saturating_sub(1));
    let cut = episodes[episodes.len() - held..].first().copied();
    let is_held = |i: usize| cut.is_some_and(|c| ex.episode[i] >= c);
    let train: Vec<usize> = (0..ex.len()).filter(|&i| !is_held(i)).collect();
    let test: Vec<usize> = (0..ex.len()).filter(|&i| is_held(i)).collect();
    // Every prompt needs both phases in the training split, or its column learns nothing.
    for (k, prompt) in ex.prompts.iter().enumerate() {
        let count = |label: f32| {
            train
                .iter()
                .filter(|&&i| ex.prompt[i] == k && ex.labels[i] == label)
                .count()
        };
        if count(1.0) == 0 || count(0.0) == 0 {
            return Err(bad(format!(
                "the training episodes of `{prompt}` have {} frames in progress and {} done: \
                 a detector needs both (record with ground-truth or operator labels, and let \
                 the robot go on for a while after the work is done)",
                count(1.0),
                count(0.0)
            )));
        }
    }

    let outputs = vec![crate::signal::head::P.to_owned()];
    let mut cfg = match &ex.encoder {
        Some(enc) => {
            if ex.cameras.is_empty() {
                return Err(bad(
                    "a detector over an encoder needs at least one camera".into()
                ));
            }
            Config::with_encoder(
                enc.config().clone(),
                ex.cameras.clone(),
                ex.state_dim,
                ex.prompts.clone(),
                outputs,
            )
        }
        None => {
            trainable(ex.input).map_err(bad)?;
            Config::new(
                ex.input,
                ex.cameras.clone(),
                ex.state_dim,
                ex.prompts.clone(),
                outputs,
            )
        }
    };
    cfg.state_index = ex.state_index.clone();
    cfg.state_names = ex.state_names.clone();
    // The state's normalisation, from the training frames.
    let d = ex.state_dim;
    let n = train.len() as f64;
    for j in 0..d {
        let mean = train
            .iter()
            .map(|&i| f64::from(ex.frame_state(i)[j]))
            .sum::<f64>()
            / n;
        let var = train
            .iter()
            .map(|&i| (f64::from(ex.frame_state(i)[j]) - mean).powi(2))
            .sum::<f64>()
            / n;
        cfg.state_mean[j] = mean as f32;
        cfg.state_std[j] = var.sqrt().max(1e-3) as f32;
    }

    // The shift's refusals name the option, not the data.
    let refuse = |m: String| DetectorError::Input {
        field: "--shift".into(),
        message: m,
    };
    if opts.shift > 0 && ex.encoder.is_some() {
        return Err(refuse(
            "a shift of the images needs the small network: a frozen encoder's embeddings are computed once per frame"
                .into(),
        ));
    }
    if opts.shift >= ex.input[0].min(ex.input[1]) {
        return Err(refuse(format!(
            "a shift of {} pixels does not fit in an input of {}x{}",
            opts.shift, ex.input[0], ex.input[1]
        )));
    }
    cfg.members = opts.members;
    cfg.combine = opts.combine;
    cfg.validate().map_err(bad)?;
    let fitted = (0..cfg.members)
        .map(|k| fit_member(ex, &cfg, &train, opts, k, &mut *progress))
        .collect::<Result<Vec<Net>, DetectorError>>()?;
    let detector = Detector::new(cfg, fitted)?;
    let train_split = split(ex, &detector, &train)?;
    let held_split = if test.is_empty() {
        None
    } else {
        Some(split(ex, &detector, &test)?)
    };
    let report = FitReport {
        prompts: ex.prompts.clone(),
        train: train_split,
        held_out: held_split,
    };
    Ok((detector, report))
}

/// One network of the ensemble, `member` (from 0), fitted on the training frames `train`.
fn fit_member(
    ex: &Examples,
    cfg: &Config,
    train: &[usize],
    opts: &FitOptions,
    member: usize,
    progress: Progress<'_>,
) -> Result<Net, DetectorError> {
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed.wrapping_add(member as u64));
    let vars = init(cfg, &mut rng)?;
    let net = Net {
        params: vars.iter().map(|v| v.as_tensor().clone()).collect(),
        encoder: ex.encoder.clone(),
    };
    let mut opt = candle_nn::AdamW::new(
        vars.clone(),
        candle_nn::ParamsAdamW {
            lr: opts.learning_rate,
            weight_decay: opts.weight_decay,
            ..Default::default()
        },
    )?;
    let k = cfg.columns();
    let o = cfg.outputs.len();
    let batch = opts.batch.max(1);
    let batches = train.len().div_ceil(batch);
    let mut order = train.to_vec();
    for epoch in 0..opts.epochs {
        // Fisher–Yates with the fit's own generator.
        for i in (1..order.len()).rev() {
            order.swap(i, rng.random_range(0..=i));
        }
        for (b, idx) in order.chunks(batch).enumerate() {
            let mut y = vec![0f32; idx.len() * k];
            let mut m = vec![0f32; idx.len() * k];
            for (r, &i) in idx.iter().enumerate() {
                let c = r * k + ex.prompt[i] * o;
                y[c] = ex.labels[i];
                m[c] = 1.0;
            }
            let y = Tensor::from_vec(y, (idx.len(), k), &Device::Cpu)?;
            let m = Tensor::from_vec(m, (idx.len(), k), &Device::Cpu)?;
            let shifts = (opts.shift > 0).then(|| {
                let s = opts.shift as i64;
                let mut draw = || rng.random_range(-s..=s) as isize;
                (0..idx.len() * ex.cameras.len())
                    .map(|_| [draw(), draw()])
                    .collect::<Vec<_>>()
            });
            let logits = logits(ex, cfg, &net, idx, shifts.as_deref())?;
            let loss = (masked_bce(&logits, &y, &m)? / idx.len() as f64)?;
            opt.backward_step(&loss)?;
            progress(
                member + 1,
                epoch + 1,
                b + 1,
                batches,
                f64::from(loss.to_scalar::<f32>()?),
            );
        }
    }
    Ok(Net {
        params: vars.iter().map(|v| v.as_tensor().detach()).collect(),
        encoder: ex.encoder.clone(),
    })
}

/// candle's gradient of a strided convolution recovers its input's width with the padding it
/// computes from the height, so at the second and third convolutions the height and the width
/// must have the same parity (24×32 and 48×64 do; 12×16 does not).
fn trainable(input: [usize; 2]) -> Result<(), String> {
    let mut hw = input;
    for level in 0..2 {
        hw = hw.map(|x| x.div_ceil(2));
        if hw[0] % 2 != hw[1] % 2 {
            return Err(format!(
                "an input of {}x{} cannot be fitted: after {} halvings it is {}x{}, and the height \
                 and the width must be both even or both odd there (try 24x32 or 48x64)",
                input[0],
                input[1],
                level + 1,
                hw[0],
                hw[1]
            ));
        }
    }
    Ok(())
}

/// He-uniform weights (for ReLU), zero biases.
fn init(cfg: &Config, rng: &mut ChaCha8Rng) -> Result<Vec<Var>, DetectorError> {
    let mut vars = Vec::new();
    for (name, shape) in cfg.net_tensors() {
        let n: usize = shape.iter().product();
        let values: Vec<f32> = if name.ends_with(".bias") {
            vec![0.0; n]
        } else {
            let fan_in: usize = shape[1..].iter().product();
            let bound = (6.0 / fan_in as f64).sqrt() as f32;
            (0..n).map(|_| rng.random_range(-bound..bound)).collect()
        };
        vars.push(Var::from_tensor(&Tensor::from_vec(
            values,
            shape,
            &Device::Cpu,
        )?)?);
    }
    Ok(vars)
}

/// The network's logits for these frames: through the whole network, or with an encoder from
/// the embeddings computed once (the encoder is frozen).
/// `shifts`: for fitting, how far each camera's image of each frame is moved (`[dy, dx]`, per
/// frame and camera in order).
fn logits(
    ex: &Examples,
    cfg: &Config,
    net: &Net,
    idx: &[usize],
    shifts: Option<&[[isize; 2]]>,
) -> candle_core::Result<Tensor> {
    let mut state = Vec::with_capacity(idx.len() * ex.state_dim);
    for &i in idx {
        state.extend_from_slice(ex.frame_state(i));
    }
    let state = state_tensor(cfg, &state, idx.len())?;
    if ex.encoder.is_some() {
        let mut f = Vec::with_capacity(idx.len() * ex.feature_width());
        for &i in idx {
            f.extend_from_slice(ex.frame_features(i));
        }
        let f = Tensor::from_vec(f, (idx.len(), ex.feature_width()), &Device::Cpu)?;
        return net.head(Some(&f), &state);
    }
    let mut pixels = Vec::with_capacity(idx.len() * ex.frame_pixels(0).len());
    for (r, &i) in idx.iter().enumerate() {
        match shifts {
            None => pixels.extend_from_slice(ex.frame_pixels(i)),
            Some(s) => {
                let cams = ex.cameras.len();
                let image = 3 * ex.input[0] * ex.input[1];
                for (c, camera) in ex.frame_pixels(i).chunks(image).enumerate() {
                    shift(camera, ex.input, s[r * cams + c], &mut pixels);
                }
            }
        }
    }
    net.forward(cfg, &image_tensor(cfg, &pixels, idx.len())?, &state)
}

/// Appends `image` (`[3, h, w]`) moved by `[dy, dx]` pixels (down and right when positive) to
/// `out`, each pixel moved out of the image replaced by the nearest one of its border.
fn shift(image: &[u8], [h, w]: [usize; 2], [dy, dx]: [isize; 2], out: &mut Vec<u8>) {
    let from = |v: usize, d: isize, n: usize| (v as isize - d).clamp(0, n as isize - 1) as usize;
    for plane in image.chunks(h * w) {
        for y in 0..h {
            let row = &plane[from(y, dy, h) * w..][..w];
            out.extend((0..w).map(|x| row[from(x, dx, w)]));
        }
    }
}

/// `Σ m · (max(x, 0) − x·y + log(1 + e^−|x|))`: binary cross-entropy with logits, the
/// numerically stable form, over the masked columns.
fn masked_bce(x: &Tensor, y: &Tensor, m: &Tensor) -> candle_core::Result<Tensor> {
    let softplus = (x.abs()?.neg()?.exp()? + 1.0)?.log()?;
    (((x.relu()? - (x * y)?)? + softplus)? * m)?.sum_all()
}

/// `p` of the frames, by the fitted detector, in batches.
fn predict(ex: &Examples, det: &Detector, idx: &[usize]) -> Result<Vec<f64>, DetectorError> {
    let cfg = det.config();
    let o = cfg.outputs.len();
    let mut out = Vec::with_capacity(idx.len());
    for chunk in idx.chunks(256) {
        // Per frame, the members' p.
        let mut each = vec![Vec::with_capacity(det.nets().len()); chunk.len()];
        for net in det.nets() {
            let rows = logits(ex, cfg, net, chunk, None)?
                .to_dtype(DType::F32)?
                .to_vec2::<f32>()?;
            for ((v, r), &i) in each.iter_mut().zip(&rows).zip(chunk) {
                v.push(crate::signal::head::sigmoid(f64::from(r[ex.prompt[i] * o])));
            }
        }
        out.extend(each.iter_mut().map(|v| cfg.combine.p(v)));
    }
    Ok(out)
}

fn split(ex: &Examples, det: &Detector, idx: &[usize]) -> Result<Split, DetectorError> {
    let p = predict(ex, det, idx)?;
    let labels: Vec<f32> = idx.iter().map(|&i| ex.labels[i]).collect();
    let per_prompt = (0..ex.prompts.len())
        .map(|k| {
            let keep: Vec<usize> = (0..idx.len()).filter(|&r| ex.prompt[idx[r]] == k).collect();
            (!keep.is_empty()).then(|| {
                let m = metrics(
                    &keep.iter().map(|&r| p[r]).collect::<Vec<_>>(),
                    &keep.iter().map(|&r| labels[r]).collect::<Vec<_>>(),
                );
                (keep.len(), m)
            })
        })
        .collect();
    Ok(Split {
        rows: idx.len(),
        episodes: idx
            .iter()
            .map(|&i| ex.episode[i])
            .collect::<BTreeSet<_>>()
            .len(),
        overall: metrics(&p, &labels),
        per_prompt,
    })
}

/// Loss, accuracy at 0.5, entropy of `p` (10 bins, bits) and KS between the in-progress and
/// the done frames' `p`.
pub fn metrics(p: &[f64], labels: &[f32]) -> Metrics {
    let mut loss = 0.0;
    let mut correct = 0usize;
    let (mut going, mut done) = (Vec::new(), Vec::new());
    for (&p, &y) in p.iter().zip(labels) {
        let y = f64::from(y);
        let pc = p.clamp(1e-12, 1.0 - 1e-12);
        loss -= y * pc.ln() + (1.0 - y) * (1.0 - pc).ln();
        correct += usize::from((p >= 0.5) == (y == 1.0));
        if y == 1.0 {
            going.push(p);
        } else {
            done.push(p);
        }
    }
    let n = p.len().max(1) as f64;
    Metrics {
        loss: loss / n,
        accuracy: correct as f64 / n,
        entropy_bits: entropy(p, 10, 2.0),
        ks: if going.is_empty() || done.is_empty() {
            0.0
        } else {
            ks_statistic(&going, &done)
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Frames of two prompts whose "done" shows in the top camera's brightness (dark in
    /// progress, bright once done), with some texture, and a state that says nothing.
    fn examples(episodes: u32) -> Examples {
        let mut ex = Examples::new([8, 8], vec!["cam_high".into(), "cam_wrist".into()], 3);
        for e in 0..episodes {
            let prompt = if e % 2 == 0 { "Pick" } else { "Place" };
            for f in 0..40u32 {
                let going = f < 25;
                let base: u8 = if going { 40 } else { 200 };
                let top: Vec<u8> = (0..3 * 16 * 16)
                    .map(|i| base.wrapping_add(((i as u32 * 7 + f + e) % 23) as u8))
                    .collect();
                let wrist: Vec<u8> = (0..3 * 16 * 16)
                    .map(|i| ((i as u32 + e) % 251) as u8)
                    .collect();
                let shape = [3usize, 16, 16];
                let images = [
                    ImageRef {
                        name: "cam_high",
                        shape: &shape,
                        data: &top,
                    },
                    ImageRef {
                        name: "cam_wrist",
                        shape: &shape,
                        data: &wrist,
                    },
                ];
                let state = [0.1 * (e as f32), 0.5, -(f as f32) * 0.0];
                ex.push(e, prompt, &state, &images, going).unwrap();
            }
        }
        ex
    }

    fn opts() -> FitOptions {
        FitOptions {
            epochs: 8,
            batch: 32,
            ..FitOptions::default()
        }
    }

    #[test]
    fn a_fit_separates_the_phases_on_held_out_episodes_and_reports_each_prompt() {
        let ex = examples(10);
        let mut steps = 0;
        let (det, report) = fit(&ex, &opts(), &mut |_, _, _, _, _| steps += 1).unwrap();
        // 8 training episodes of 40 frames in batches of 32, 8 epochs.
        assert_eq!(steps, 8 * 10);
        assert_eq!(report.prompts, ["Pick", "Place"]);
        let held = report.held_out.unwrap();
        assert_eq!((held.episodes, held.rows), (2, 80));
        assert_eq!(held.overall.ks, 1.0, "{:?}", held.overall.ks);
        assert_eq!(held.overall.accuracy, 1.0);
        for (_, m) in held.per_prompt.iter().map(|m| m.unwrap()) {
            assert_eq!(m.ks, 1.0);
        }
        assert_eq!(det.config().prompts, ["Pick", "Place"]);
    }

    #[test]
    fn a_fit_is_deterministic_for_a_seed_and_another_seed_gives_other_weights() {
        let ex = examples(6);
        // Each network's weights, flattened.
        let weights = |seed: u64, members: usize| {
            let (det, _) = fit(
                &ex,
                &FitOptions {
                    seed,
                    epochs: 2,
                    members,
                    ..opts()
                },
                &mut |_, _, _, _, _| {},
            )
            .unwrap();
            det.nets()
                .iter()
                .map(|net| {
                    net.params
                        .iter()
                        .flat_map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap())
                        .collect::<Vec<f32>>()
                })
                .collect::<Vec<_>>()
        };
        let a = weights(3, 1);
        assert_eq!(a, weights(3, 1));
        let b = weights(4, 1);
        assert_ne!(a, b);
        // An ensemble's member k is the fit of one network with seed + k.
        assert_eq!(weights(3, 2), [a[0].clone(), b[0].clone()]);
    }

    #[test]
    fn a_shift_moves_each_plane_and_repeats_the_border() {
        // One image of 3 planes, 2x3 each, every pixel its own value.
        let image: Vec<u8> = (0..18).collect();
        let moved = |d: [isize; 2]| {
            let mut out = Vec::new();
            shift(&image, [2, 3], d, &mut out);
            out
        };
        assert_eq!(moved([0, 0]), image);
        // Right by one: each row's first pixel repeated, its last one gone.
        assert_eq!(
            moved([0, 1]),
            [0, 0, 1, 3, 3, 4, 6, 6, 7, 9, 9, 10, 12, 12, 13, 15, 15, 16]
        );
        // Up by one: the bottom row repeated.
        assert_eq!(
            moved([-1, 0]),
            [
                3, 4, 5, 3, 4, 5, 9, 10, 11, 9, 10, 11, 15, 16, 17, 15, 16, 17
            ]
        );
        // Further than the image: its border everywhere.
        assert_eq!(&moved([5, -5])[..6], [2, 2, 2, 2, 2, 2]);
    }

    #[test]
    fn a_shifted_fit_is_deterministic_differs_from_an_unshifted_one_and_still_separates() {
        let ex = examples(10);
        let weights = |shift: usize| {
            let (det, report) = fit(
                &ex,
                &FitOptions { shift, ..opts() },
                &mut |_, _, _, _, _| {},
            )
            .unwrap();
            let w: Vec<f32> = det.nets()[0]
                .params
                .iter()
                .flat_map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap())
                .collect();
            (w, report.held_out.unwrap().overall.ks)
        };
        let (plain, _) = weights(0);
        let (a, ks) = weights(2);
        assert_eq!(a, weights(2).0);
        assert_ne!(a, plain);
        // The brightness that tells done does not move with the image.
        assert_eq!(ks, 1.0);
        // A shift as large as the input is refused, naming the sizes.
        let err = fit(
            &ex,
            &FitOptions { shift: 8, ..opts() },
            &mut |_, _, _, _, _| {},
        )
        .err()
        .unwrap()
        .to_string();
        assert!(err.contains("8 pixels") && err.contains("8x8"), "{err}");
    }

    #[test]
    fn an_ensemble_fits_each_member_in_turn_and_reports_their_combination() {
        let ex = examples(10);
        let mut seen = Vec::new();
        let two = FitOptions {
            members: 2,
            ..opts()
        };
        let (det, report) = fit(&ex, &two, &mut |member, epoch, batch, batches, _| {
            seen.push((member, epoch, batch, batches))
        })
        .unwrap();
        assert_eq!(det.config().members, 2);
        assert_eq!(det.config().combine, Combine::All);
        assert_eq!(seen.len(), 2 * 8 * 10);
        assert_eq!(seen[8 * 10], (2, 1, 1, 10));
        assert_eq!(seen.last(), Some(&(2, 8, 10, 10)));
        let held_idx: Vec<usize> = (320..400).collect();
        let alone = |k: usize| {
            let mut one = det.config().clone();
            one.members = 1;
            let d = Detector::new(one, vec![det.nets()[k].clone()]).unwrap();
            predict(&ex, &d, &held_idx).unwrap()
        };
        let (p0, p1) = (alone(0), alone(1));
        assert_ne!(p0, p1);
        let labels: Vec<f32> = held_idx.iter().map(|&i| ex.labels[i]).collect();
        // The report is of the ensemble's p: by default the larger of the members'.
        let larger: Vec<f64> = p0.iter().zip(&p1).map(|(a, b)| a.max(*b)).collect();
        let held = report.held_out.unwrap();
        assert_eq!(held.rows, 80);
        assert!((metrics(&larger, &labels).loss - held.overall.loss).abs() < 1e-12);
        // With the median (of two, the mean), the same networks and the mean's figures.
        let (med, report) = fit(
            &ex,
            &FitOptions {
                combine: Combine::Median,
                ..two
            },
            &mut |_, _, _, _, _| {},
        )
        .unwrap();
        assert_eq!(med.config().combine, Combine::Median);
        let mean: Vec<f64> = p0.iter().zip(&p1).map(|(a, b)| (a + b) / 2.0).collect();
        let held = report.held_out.unwrap();
        assert!((metrics(&mean, &labels).loss - held.overall.loss).abs() < 1e-12);
        assert!((metrics(&larger, &labels).loss - held.overall.loss).abs() > 1e-9);
        let err = fit(
            &ex,
            &FitOptions {
                members: 17,
                ..opts()
            },
            &mut |_, _, _, _, _| panic!("fitted"),
        )
        .err()
        .unwrap()
        .to_string();
        assert!(err.contains("`members` must be between 1 and 16"), "{err}");
    }

    #[test]
    fn input_sizes_that_candle_cannot_fit_are_refused_before_fitting() {
        assert!(trainable([24, 32]).is_ok());
        assert!(trainable([48, 64]).is_ok());
        assert!(trainable([8, 8]).is_ok());
        let err = trainable([12, 16]).unwrap_err();
        assert!(err.contains("after 2 halvings it is 3x4"), "{err}");
    }

    #[test]
    fn a_prompt_without_done_frames_is_refused() {
        let mut ex = Examples::new([4, 4], vec![], 1);
        for e in 0..5 {
            for f in 0..10 {
                ex.push(e, "Pick", &[f as f32], &[], true).unwrap();
            }
        }
        let err = fit(&ex, &opts(), &mut |_, _, _, _, _| {})
            .err()
            .unwrap()
            .to_string();
        assert!(
            err.contains("`Pick` have 40 frames in progress and 0 done"),
            "{err}"
        );
    }

    #[test]
    fn settle_fits_the_first_done_frames_of_each_run_as_in_progress() {
        let mut ex = Examples::new([1, 1], vec![], 1);
        // Episode 0: in progress ×2, done ×3, in progress, done ×2; episode 1: done ×2.
        let labels = [
            (0, true),
            (0, true),
            (0, false),
            (0, false),
            (0, false),
            (0, true),
            (0, false),
            (0, false),
            (1, false),
            (1, false),
        ];
        for (e, going) in labels {
            ex.push(e, "Pick", &[0.0], &[], going).unwrap();
        }
        assert_eq!(ex.settle(|_| 2), 6);
        let done: Vec<bool> = ex.labels.iter().map(|&l| l == 0.0).collect();
        assert_eq!(
            done,
            [
                false, false, false, false, true, false, false, false, false, false
            ]
        );
        // Nothing to do with no settling.
        assert_eq!(ex.settle(|_| 0), 0);
    }

    #[test]
    fn settle_counts_frames_by_the_prompt_of_each_frame() {
        let mut ex = Examples::new([1, 1], vec![], 1);
        for (e, prompt, going) in [
            (0, "Pick", true),
            (0, "Pick", false),
            (0, "Pick", false),
            (1, "Place", true),
            (1, "Place", false),
            (1, "Place", false),
        ] {
            ex.push(e, prompt, &[0.0], &[], going).unwrap();
        }
        // Pick settles for two frames, Place for none.
        assert_eq!(ex.settle(|p| if p == "Pick" { 2 } else { 0 }), 2);
        let done: Vec<bool> = ex.labels.iter().map(|&l| l == 0.0).collect();
        assert_eq!(done, [false, false, false, false, true, true]);
    }
}
