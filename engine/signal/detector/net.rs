//! One network of a detector: the shared convolution tower per camera (or the frozen encoder),
//! then the hidden layer over the cameras' features and the normalised state, to one logit per
//! (prompt, output).

use std::sync::Arc;

use candle_core::Tensor;

use super::config::Config;
use super::encoder::Encoder;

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
