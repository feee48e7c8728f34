//! An observation's images as the networks read them: their layout ([`Layout`]), their
//! area-averaged downscaling ([`downscale`]) and the normalised input tensors. Fitting goes
//! through the same functions, so a detector sees what it was fitted on.

use candle_core::{Device, Tensor};

use super::config::Config;
use super::error::{DetectorError, input_err};

/// One camera image as the robot sent it: RGB, `[3, H, W]` or `[H, W, 3]`, u8.
#[derive(Debug, Clone, Copy)]
pub struct ImageRef<'a> {
    pub name: &'a str,
    pub shape: &'a [usize],
    pub data: &'a [u8],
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
