//! SigLIP's vision tower, without its pooling head, in Hugging Face's layout (`modeling_siglip.py`:
//! `SiglipVisionEmbeddings`, `SiglipEncoder`, `post_layernorm`), on candle-nn's layers.
//!
//! Written here rather than taken from candle-transformers: that crate compiles a few hundred
//! models for this one, a large share of a clean build on a 2-core machine, and the tower is a
//! plain pre-norm transformer. The tensors keep Hugging Face's names (under `vision_model.` in a
//! checkpoint, without it here), so a downloaded checkpoint loads as it is.
//!
//! Invariant: an input is `[n, 3, S, S]` with S the configured image size (the detector resizes
//! each camera to it), so the position embeddings are used as stored, never interpolated.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Activation, Conv2d, Conv2dConfig, LayerNorm, Linear, VarBuilder};

/// The tower's shape: what `config.json` says of it.
#[derive(Debug, Clone, Copy)]
pub struct Shape {
    pub hidden: usize,
    pub intermediate: usize,
    pub layers: usize,
    pub heads: usize,
    pub image: usize,
    pub patch: usize,
    pub act: Activation,
    pub eps: f64,
}

/// One pre-norm encoder layer: self-attention, then the MLP, each beside a residual.
#[derive(Debug, Clone)]
struct Layer {
    norm1: LayerNorm,
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

impl Layer {
    fn new(s: &Shape, vb: VarBuilder) -> Result<Layer> {
        let h = s.hidden;
        let attn = vb.pp("self_attn");
        let mlp = vb.pp("mlp");
        Ok(Layer {
            norm1: candle_nn::layer_norm(h, s.eps, vb.pp("layer_norm1"))?,
            q: candle_nn::linear(h, h, attn.pp("q_proj"))?,
            k: candle_nn::linear(h, h, attn.pp("k_proj"))?,
            v: candle_nn::linear(h, h, attn.pp("v_proj"))?,
            out: candle_nn::linear(h, h, attn.pp("out_proj"))?,
            norm2: candle_nn::layer_norm(h, s.eps, vb.pp("layer_norm2"))?,
            fc1: candle_nn::linear(h, s.intermediate, mlp.pp("fc1"))?,
            fc2: candle_nn::linear(s.intermediate, h, mlp.pp("fc2"))?,
        })
    }

    fn forward(&self, s: &Shape, xs: &Tensor) -> Result<Tensor> {
        let (n, tokens, _) = xs.dims3()?;
        let head = s.hidden / s.heads;
        let split = |t: Tensor| -> Result<Tensor> {
            t.reshape((n, tokens, s.heads, head))?
                .transpose(1, 2)?
                .contiguous()
        };
        let x = xs.apply(&self.norm1)?;
        let q = split(x.apply(&self.q)?)?;
        let k = split(x.apply(&self.k)?)?;
        let v = split(x.apply(&self.v)?)?;
        let weights = (q.matmul(&k.t()?)? * (head as f64).powf(-0.5))?;
        let weights = candle_nn::ops::softmax_last_dim(&weights)?;
        let attended = weights
            .matmul(&v)?
            .transpose(1, 2)?
            .reshape((n, tokens, s.hidden))?
            .apply(&self.out)?;
        let xs = (xs + attended)?;
        let mlp = xs
            .apply(&self.norm2)?
            .apply(&self.fc1)?
            .apply(&s.act)?
            .apply(&self.fc2)?;
        xs + mlp
    }
}

/// The tower: patches embedded with their positions, the encoder layers, the final norm.
#[derive(Debug, Clone)]
pub struct Tower {
    shape: Shape,
    patches: Conv2d,
    /// `[1, hidden, side, side]`: added to each patch's embedding where it lies.
    positions: Tensor,
    layers: Vec<Layer>,
    post: LayerNorm,
}

impl Tower {
    /// Builds the tower on tensors named as under a checkpoint's `vision_model.`; a missing
    /// tensor or one of another shape is an error that names it.
    pub fn new(shape: Shape, vb: VarBuilder) -> Result<Tower> {
        let side = shape.image / shape.patch;
        let emb = vb.pp("embeddings");
        let patches = candle_nn::conv2d(
            3,
            shape.hidden,
            shape.patch,
            Conv2dConfig {
                stride: shape.patch,
                ..Default::default()
            },
            emb.pp("patch_embedding"),
        )?;
        let positions = emb
            .pp("position_embedding")
            .get((side * side, shape.hidden), "weight")?
            .reshape((1, side, side, shape.hidden))?
            .permute((0, 3, 1, 2))?;
        let enc = vb.pp("encoder").pp("layers");
        let layers = (0..shape.layers)
            .map(|l| Layer::new(&shape, enc.pp(l)))
            .collect::<Result<Vec<_>>>()?;
        let post = candle_nn::layer_norm(shape.hidden, shape.eps, vb.pp("post_layernorm"))?;
        Ok(Tower {
            shape,
            patches,
            positions,
            layers,
            post,
        })
    }
}

impl Module for Tower {
    /// `[n, 3, S, S]` to the output tokens `[n, (S / patch)², hidden]`.
    fn forward(&self, images: &Tensor) -> Result<Tensor> {
        let mut xs = images
            .apply(&self.patches)?
            .broadcast_add(&self.positions)?
            .flatten_from(2)?
            .transpose(1, 2)?;
        for layer in &self.layers {
            xs = layer.forward(&self.shape, &xs)?;
        }
        xs.apply(&self.post)
    }
}
