//! `meta/stats.json`: the normalisation statistics LeRobot's recorder writes and training
//! reads. Per feature `min`, `max`, `mean`, `std` (population, as numpy's) and `count` (frames):
//! vectors per dimension; images per channel, in [0, 1], shaped `[3][1][1]` as LeRobot has
//! them; scalars as one-element lists. Kept as running moments (Welford's, merged with Chan's
//! formula), so every episode written adds its frames without the dataset being read again.

use std::collections::BTreeMap;

use serde_json::{Value, json};

/// Running moments of a feature, per dimension.
#[derive(Debug, Clone, Default)]
pub(super) struct Moments {
    /// Samples (a frame's vector; for an image, each pixel's channels).
    n: f64,
    mean: Vec<f64>,
    m2: Vec<f64>,
    min: Vec<f64>,
    max: Vec<f64>,
}

impl Moments {
    /// Adds one sample.
    pub(super) fn add(&mut self, v: &[f64]) {
        if self.mean.is_empty() {
            self.mean = vec![0.0; v.len()];
            self.m2 = vec![0.0; v.len()];
            self.min = vec![f64::INFINITY; v.len()];
            self.max = vec![f64::NEG_INFINITY; v.len()];
        }
        self.n += 1.0;
        for (k, &x) in v.iter().enumerate().take(self.mean.len()) {
            let d = x - self.mean[k];
            self.mean[k] += d / self.n;
            self.m2[k] += d * (x - self.mean[k]);
            self.min[k] = self.min[k].min(x);
            self.max[k] = self.max[k].max(x);
        }
    }

    /// Adds everything `o` holds.
    pub(super) fn merge(&mut self, o: &Moments) {
        if o.n == 0.0 {
            return;
        }
        if self.n == 0.0 {
            *self = o.clone();
            return;
        }
        let n = self.n + o.n;
        for k in 0..self.mean.len().min(o.mean.len()) {
            let d = o.mean[k] - self.mean[k];
            self.mean[k] += d * o.n / n;
            self.m2[k] += o.m2[k] + d * d * self.n * o.n / n;
            self.min[k] = self.min[k].min(o.min[k]);
            self.max[k] = self.max[k].max(o.max[k]);
        }
        self.n = n;
    }

    fn std(&self) -> Vec<f64> {
        self.m2
            .iter()
            .map(|m| (m / self.n.max(1.0)).max(0.0).sqrt())
            .collect()
    }
}

/// The moments of one RGB image's pixels (height × width × 3 bytes), in [0, 1].
pub(super) fn pixels(hwc: &[u8]) -> Moments {
    // Per channel over the image at once, then merged: one pass, no per-pixel allocation.
    let mut m = Moments::default();
    let n = (hwc.len() / 3) as f64;
    if n == 0.0 {
        return m;
    }
    let mut sum = [0.0f64; 3];
    let mut min = [f64::INFINITY; 3];
    let mut max = [f64::NEG_INFINITY; 3];
    for px in hwc.chunks_exact(3) {
        for c in 0..3 {
            let x = f64::from(px[c]) / 255.0;
            sum[c] += x;
            min[c] = min[c].min(x);
            max[c] = max[c].max(x);
        }
    }
    let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
    let mut m2 = [0.0f64; 3];
    for px in hwc.chunks_exact(3) {
        for c in 0..3 {
            let d = f64::from(px[c]) / 255.0 - mean[c];
            m2[c] += d * d;
        }
    }
    m.n = n;
    m.mean = mean;
    m.m2 = m2.to_vec();
    m.min = min.to_vec();
    m.max = max.to_vec();
    m
}

/// One feature's statistics: its moments and the frames they came from.
#[derive(Debug, Clone, Default)]
pub(super) struct Feature {
    pub(super) moments: Moments,
    pub(super) frames: u64,
    pub(super) image: bool,
}

/// The dataset's statistics, by feature name.
#[derive(Debug, Default)]
pub(super) struct Stats(pub(super) BTreeMap<String, Feature>);

impl Stats {
    /// A frame's value of a vector or scalar feature.
    pub(super) fn add(&mut self, name: &str, v: &[f64]) {
        let f = self.0.entry(name.to_owned()).or_default();
        f.moments.add(v);
        f.frames += 1;
    }

    /// A frame's image of a camera.
    pub(super) fn add_image(&mut self, name: &str, px: &Moments) {
        let f = self.0.entry(name.to_owned()).or_default();
        f.moments.merge(px);
        f.frames += 1;
        f.image = true;
    }

    /// A frame of a feature with no statistics of its own (a string): its count only.
    pub(super) fn count(&mut self, name: &str) {
        self.0.entry(name.to_owned()).or_default().frames += 1;
    }

    pub(super) fn json(&self) -> Value {
        let mut out = serde_json::Map::new();
        for (name, f) in &self.0 {
            let m = &f.moments;
            if m.n == 0.0 {
                out.insert(name.clone(), json!({"count": [f.frames]}));
                continue;
            }
            // Images: per channel, as `[C][1][1]`.
            let shape = |v: Vec<f64>| -> Value {
                if f.image {
                    Value::Array(v.into_iter().map(|x| json!([[x]])).collect())
                } else {
                    json!(v)
                }
            };
            out.insert(
                name.clone(),
                json!({
                    "min": shape(m.min.clone()),
                    "max": shape(m.max.clone()),
                    "mean": shape(m.mean.clone()),
                    "std": shape(m.std()),
                    "count": [f.frames],
                }),
            );
        }
        Value::Object(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn running_moments_match_the_two_pass_figures_and_merge_exactly() {
        let xs = [
            [1.0, -2.0],
            [3.0, 0.5],
            [4.5, 9.0],
            [-1.0, 2.0],
            [0.25, 0.25],
        ];
        let mut all = Moments::default();
        let (mut a, mut b) = (Moments::default(), Moments::default());
        for (i, x) in xs.iter().enumerate() {
            all.add(x);
            if i < 2 { a.add(x) } else { b.add(x) }
        }
        a.merge(&b);
        for k in 0..2 {
            let col: Vec<f64> = xs.iter().map(|x| x[k]).collect();
            let mean = col.iter().sum::<f64>() / 5.0;
            let var = col.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 5.0;
            for m in [&all, &a] {
                assert!((m.mean[k] - mean).abs() < 1e-12);
                assert!((m.std()[k] - var.sqrt()).abs() < 1e-12);
            }
        }
        assert_eq!(a.min, [-1.0, -2.0]);
        assert_eq!(a.max, [4.5, 9.0]);
    }

    #[test]
    fn an_image_has_its_statistics_per_channel_in_zero_to_one() {
        // Two pixels: red and blue.
        let m = pixels(&[255, 0, 0, 0, 0, 255]);
        assert_eq!(m.mean, [0.5, 0.0, 0.5]);
        assert_eq!(m.std(), [0.5, 0.0, 0.5]);
        let mut s = Stats::default();
        s.add_image("observation.images.cam_high", &m);
        s.add_image("observation.images.cam_high", &m);
        let j = s.json();
        let cam = &j["observation.images.cam_high"];
        assert_eq!(cam["mean"], json!([[[0.5]], [[0.0]], [[0.5]]]));
        assert_eq!(cam["count"], json!([2]));
    }
}
