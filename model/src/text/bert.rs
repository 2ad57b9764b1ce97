//! The BERT encoder of all-MiniLM-L6-v2 on the engine's ops: post-LN, 6 layers, 12 heads.

use super::TextError;
use engine::ops::matmul::Matmul;
use engine::{Device, Ids, Tensor};
use safetensors::{Dtype, SafeTensors};
use std::path::Path;

pub const HIDDEN: usize = 384;
pub const LAYERS: usize = 6;
pub const HEADS: usize = 12;
pub const FFN: usize = 1536;
pub const VOCAB: usize = 30522;
pub const POSITIONS: usize = 512;
pub const LN_EPS: f32 = 1e-12;

/// A linear layer with its weight stored [in, out] (transposed from PyTorch's [out, in] at
/// load, so the products run on B's fast, untransposed layout).
struct Linear {
    w: Tensor,
    b: Tensor,
}

impl Linear {
    fn apply(&self, dev: &Device, x: &Tensor) -> Tensor {
        dev.matmul(x, &self.w, Matmul { bias: Some(&self.b), ..Default::default() })
    }
}

struct Norm {
    gain: Tensor,
    bias: Tensor,
}

impl Norm {
    fn apply(&self, dev: &Device, x: &Tensor) -> Tensor {
        dev.layer_norm(x, Some((&self.gain, &self.bias)), LN_EPS)
    }
}

struct Layer {
    query: Linear,
    key: Linear,
    value: Linear,
    attn_out: Linear,
    attn_norm: Norm,
    up: Linear,
    down: Linear,
    out_norm: Norm,
}

pub struct Bert {
    word: Tensor,
    /// Position embeddings with token type 0's embedding already added: every sentence is a
    /// single segment.
    position_type: Tensor,
    embed_norm: Norm,
    layers: Vec<Layer>,
}

/// Reads named F32 tensors of one safetensors file, checking each name and shape.
struct Weights<'a> {
    file: SafeTensors<'a>,
    path: &'a Path,
}

impl Weights<'_> {
    fn get(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>, TextError> {
        let t = self
            .file
            .tensor(name)
            .map_err(|_| TextError::corrupt(self.path, format!("tensor {name} is missing")))?;
        if t.dtype() != Dtype::F32 || t.shape() != shape {
            return Err(TextError::corrupt(
                self.path,
                format!("tensor {name} is {:?} {:?}, expected F32 {shape:?}", t.dtype(), t.shape()),
            ));
        }
        Ok(t.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
    }

    fn linear(&self, dev: &Device, prefix: &str, inputs: usize, outputs: usize) -> Result<Linear, TextError> {
        let w = self.get(&format!("{prefix}.weight"), &[outputs, inputs])?;
        let b = self.get(&format!("{prefix}.bias"), &[outputs])?;
        let mut wt = vec![0f32; w.len()];
        for o in 0..outputs {
            for i in 0..inputs {
                wt[i * outputs + o] = w[o * inputs + i];
            }
        }
        Ok(Linear { w: dev.tensor(&[inputs, outputs], &wt), b: dev.tensor(&[outputs], &b) })
    }

    fn norm(&self, dev: &Device, prefix: &str) -> Result<Norm, TextError> {
        Ok(Norm {
            gain: dev.tensor(&[HIDDEN], &self.get(&format!("{prefix}.weight"), &[HIDDEN])?),
            bias: dev.tensor(&[HIDDEN], &self.get(&format!("{prefix}.bias"), &[HIDDEN])?),
        })
    }
}

impl Bert {
    /// Loads the weights from the bytes of `path` (a safetensors file with BERT names and no
    /// `bert.` prefix; `embeddings.position_ids` and the pooler are not used).
    pub fn load(bytes: &[u8], path: &Path, dev: &Device) -> Result<Bert, TextError> {
        let file = SafeTensors::deserialize(bytes).map_err(|e| TextError::corrupt(path, e))?;
        let w = Weights { file, path };
        let word = w.get("embeddings.word_embeddings.weight", &[VOCAB, HIDDEN])?;
        let mut position = w.get("embeddings.position_embeddings.weight", &[POSITIONS, HIDDEN])?;
        let token_type = w.get("embeddings.token_type_embeddings.weight", &[2, HIDDEN])?;
        for row in position.chunks_mut(HIDDEN) {
            for (p, t) in row.iter_mut().zip(&token_type[..HIDDEN]) {
                *p += t;
            }
        }
        let mut layers = Vec::with_capacity(LAYERS);
        for i in 0..LAYERS {
            let p = format!("encoder.layer.{i}");
            layers.push(Layer {
                query: w.linear(dev, &format!("{p}.attention.self.query"), HIDDEN, HIDDEN)?,
                key: w.linear(dev, &format!("{p}.attention.self.key"), HIDDEN, HIDDEN)?,
                value: w.linear(dev, &format!("{p}.attention.self.value"), HIDDEN, HIDDEN)?,
                attn_out: w.linear(dev, &format!("{p}.attention.output.dense"), HIDDEN, HIDDEN)?,
                attn_norm: w.norm(dev, &format!("{p}.attention.output.LayerNorm"))?,
                up: w.linear(dev, &format!("{p}.intermediate.dense"), HIDDEN, FFN)?,
                down: w.linear(dev, &format!("{p}.output.dense"), FFN, HIDDEN)?,
                out_norm: w.norm(dev, &format!("{p}.output.LayerNorm"))?,
            });
        }
        Ok(Bert {
            word: dev.tensor(&[VOCAB, HIDDEN], &word),
            position_type: dev.tensor(&[POSITIONS, HIDDEN], &position),
            embed_norm: w.norm(dev, "embeddings.LayerNorm")?,
            layers,
        })
    }

    /// Token features [B, L, HIDDEN] of `ids` ([B * L] ids, each sentence padded to L);
    /// `valid` holds each sentence's length, and keys past it are masked in attention.
    /// Rows past a sentence's length hold values of no meaning.
    pub fn forward(&self, dev: &Device, ids: &Ids, batch: usize, len: usize, valid: &Ids) -> Tensor {
        let x = dev.gather_rows(&self.word, ids).reshape(&[batch, len, HIDDEN]);
        let x = dev.add(&x, &dev.slice(&self.position_type, 0, 0, len));
        let mut x = self.embed_norm.apply(dev, &x).reshape(&[batch * len, HIDDEN]);
        let seq = [batch, len, HIDDEN];
        for l in &self.layers {
            let q = l.query.apply(dev, &x).reshape(&seq);
            let k = l.key.apply(dev, &x).reshape(&seq);
            let v = l.value.apply(dev, &x).reshape(&seq);
            let a = dev.attention(&q, &k, &v, valid, HEADS).reshape(&[batch * len, HIDDEN]);
            x = l.attn_norm.apply(dev, &dev.add(&x, &l.attn_out.apply(dev, &a)));
            let h = l.down.apply(dev, &dev.gelu(&l.up.apply(dev, &x)));
            x = l.out_norm.apply(dev, &dev.add(&x, &h));
        }
        x.reshape(&seq)
    }
}
