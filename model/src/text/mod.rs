//! The frozen pretrained text encoder, sentence-transformers all-MiniLM-L6-v2, on the engine:
//! token features for text cross-attention and the pooled, L2-normalised sentence embedding.
//!
//! The files (model.safetensors, tokenizer.json, config.json) come from `scripts/setup.sh`,
//! which puts them under `models/all-MiniLM-L6-v2/`.

mod bert;
mod cache;
mod tokenizer;

pub use bert::{FFN, HEADS, HIDDEN, LAYERS};
pub use cache::{cache_file, Cached, SentenceFeatures};
pub use tokenizer::MAX_TOKENS;

use engine::{Device, Ids, Tensor};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

/// Where the setup script puts the model, relative to the workspace root.
pub const MODEL_DIR: &str = "models/all-MiniLM-L6-v2";

/// Sentences per forward pass: bounds the FFN activations (CHUNK * 32 * 1536 floats, 25 MB)
/// well inside a GPU storage binding.
const CHUNK: usize = 128;

/// An error of the text encoder; the message names the file (and tensor) and what to do.
#[derive(Debug)]
pub struct TextError(pub String);

impl std::fmt::Display for TextError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for TextError {}

impl TextError {
    fn missing(path: &Path) -> TextError {
        TextError(format!(
            "text encoder: {} not found; run scripts/setup.sh to fetch all-MiniLM-L6-v2 into {MODEL_DIR}",
            path.display()
        ))
    }

    /// The setup script fetches only when a file is missing or empty, hence "delete".
    fn corrupt(path: &Path, why: impl std::fmt::Display) -> TextError {
        TextError(format!(
            "text encoder: {} is not a valid all-MiniLM-L6-v2 file ({why}); delete {} and run scripts/setup.sh to fetch it again",
            path.display(),
            path.parent().unwrap_or(path).display()
        ))
    }
}

/// Sentences encoded in one batch.
pub struct Encoded {
    /// Token features [B, L, HIDDEN], L the longest sentence's token count; rows past a
    /// sentence's length are zero.
    pub tokens: Tensor,
    /// Token count of each sentence ([CLS] and [SEP] included).
    pub lengths: Vec<usize>,
    /// The lengths on the device, as attention's valid-key counts.
    pub valid: Ids,
    /// Mask-aware mean of each sentence's token features, L2-normalised: B vectors of HIDDEN.
    pub pooled: Vec<Vec<f32>>,
}

impl Encoded {
    /// Each sentence's token features on the host, [length, HIDDEN] row-major.
    pub fn token_rows(&self) -> Vec<Vec<f32>> {
        let all = self.tokens.to_vec();
        let len = self.tokens.dim(1);
        self.lengths
            .iter()
            .enumerate()
            .map(|(i, &n)| all[i * len * HIDDEN..(i * len + n) * HIDDEN].to_vec())
            .collect()
    }

    /// Each sentence's features as the models take them (token rows, length, pooled vector).
    pub fn into_features(self) -> Vec<SentenceFeatures> {
        let rows = self.token_rows();
        rows.into_iter().zip(self.lengths).zip(self.pooled).map(|((tokens, len), pooled)| SentenceFeatures { tokens, len, pooled }).collect()
    }
}

pub struct TextEncoder {
    dev: Device,
    tokenizer: tokenizer::Tokenizer,
    bert: bert::Bert,
    model_hash: String,
}

impl TextEncoder {
    /// Loads the encoder from `dir` (holding model.safetensors, tokenizer.json, config.json).
    pub fn load(dir: &Path, dev: &Device) -> Result<TextEncoder, TextError> {
        if !dir.is_dir() {
            return Err(TextError::missing(dir));
        }
        let file = |name: &str| -> Result<PathBuf, TextError> {
            let p = dir.join(name);
            if p.is_file() {
                Ok(p)
            } else {
                Err(TextError::missing(&p))
            }
        };
        let (weights, vocab, config) = (file("model.safetensors")?, file("tokenizer.json")?, file("config.json")?);
        let read = |p: &Path| std::fs::read(p).map_err(|e| TextError::corrupt(p, e));
        TextEncoder::from_bytes(&read(&weights)?, &read(&vocab)?, &read(&config)?, dir, dev)
    }

    /// The encoder from the contents of the three files of [`TextEncoder::load`]'s `dir` (a
    /// browser fetches them); `dir` names them in errors.
    pub fn from_bytes(weights: &[u8], tokenizer_json: &[u8], config_json: &[u8], dir: &Path, dev: &Device) -> Result<TextEncoder, TextError> {
        check_config(config_json, &dir.join("config.json"))?;
        let tokenizer = tokenizer::Tokenizer::from_bytes(tokenizer_json, &dir.join("tokenizer.json"))?;
        let bert = bert::Bert::load(weights, &dir.join("model.safetensors"), dev)?;
        let model_hash = Sha256::digest(weights).iter().map(|b| format!("{b:02x}")).collect();
        Ok(TextEncoder { dev: dev.clone(), tokenizer, bert, model_hash })
    }

    pub fn device(&self) -> &Device {
        &self.dev
    }

    /// SHA-256 of model.safetensors, in hex: the key of cached features.
    pub fn model_hash(&self) -> &str {
        &self.model_hash
    }

    /// Token ids with [CLS] and [SEP], cut to [`MAX_TOKENS`] with a warning.
    pub fn tokenize(&self, sentence: &str) -> Result<Vec<u32>, TextError> {
        self.tokenizer.encode(sentence)
    }

    /// Encodes sentences as one padded batch (run in chunks of at most 128 sentences).
    pub fn encode(&self, sentences: &[&str]) -> Result<Encoded, TextError> {
        if sentences.is_empty() {
            return Err(TextError("text encoder: encode was given no sentences".into()));
        }
        let ids = sentences.iter().map(|s| self.tokenize(s)).collect::<Result<Vec<_>, _>>()?;
        let len = ids.iter().map(Vec::len).max().unwrap_or(0);
        let dev = &self.dev;
        let mut tokens = Vec::new();
        let mut pooled = Vec::with_capacity(sentences.len());
        for chunk in ids.chunks(CHUNK) {
            let b = chunk.len();
            let mut flat = vec![0u32; b * len];
            let mut keep = vec![0f32; b * len];
            let mut mean = vec![0f32; b * len];
            for (i, s) in chunk.iter().enumerate() {
                flat[i * len..i * len + s.len()].copy_from_slice(s);
                keep[i * len..i * len + s.len()].fill(1.0);
                mean[i * len..i * len + s.len()].fill(1.0 / s.len() as f32);
            }
            let lengths: Vec<u32> = chunk.iter().map(|s| s.len() as u32).collect();
            let x = self.bert.forward(dev, &dev.ids(&flat), b, len, &dev.ids(&lengths));
            let x = dev.mul(&x, &dev.tensor(&[b, len, 1], &keep));
            // Mean pooling as a batched product: [B, 1, L] weights (1/length on valid tokens).
            let sums = dev.matmul(&dev.tensor(&[b, 1, len], &mean), &x, Default::default()).to_vec();
            pooled.extend(sums.chunks(HIDDEN).map(l2_normalise));
            tokens.push(x);
        }
        let tokens = if tokens.len() == 1 {
            tokens.swap_remove(0)
        } else {
            dev.concat(&tokens.iter().collect::<Vec<_>>(), 0)
        };
        let lengths: Vec<usize> = ids.iter().map(Vec::len).collect();
        let valid = dev.ids(&lengths.iter().map(|&n| n as u32).collect::<Vec<_>>());
        Ok(Encoded { tokens, lengths, valid, pooled })
    }
}

/// As sentence-transformers' Normalize: x / max(|x|, 1e-12).
fn l2_normalise(x: &[f32]) -> Vec<f32> {
    let norm = x.iter().map(|&v| (v as f64).powi(2)).sum::<f64>().sqrt().max(1e-12);
    x.iter().map(|&v| (v as f64 / norm) as f32).collect()
}

/// The encoder is built for one architecture; a config.json that says otherwise is refused.
fn check_config(text: &[u8], path: &Path) -> Result<(), TextError> {
    let cfg: serde_json::Value = serde_json::from_slice(text).map_err(|e| TextError::corrupt(path, e))?;
    let sizes = [
        ("hidden_size", HIDDEN),
        ("num_hidden_layers", LAYERS),
        ("num_attention_heads", HEADS),
        ("intermediate_size", FFN),
        ("vocab_size", bert::VOCAB),
        ("max_position_embeddings", bert::POSITIONS),
    ];
    for (key, want) in sizes {
        if cfg[key].as_u64() != Some(want as u64) {
            return Err(TextError::corrupt(path, format!("{key} is {}, the encoder is built for {want}", cfg[key])));
        }
    }
    if cfg["hidden_act"] != "gelu" {
        return Err(TextError::corrupt(path, format!("hidden_act is {}, the encoder is built for \"gelu\"", cfg["hidden_act"])));
    }
    if cfg["layer_norm_eps"].as_f64() != Some(1e-12) {
        return Err(TextError::corrupt(path, format!("layer_norm_eps is {}, the encoder is built for 1e-12", cfg["layer_norm_eps"])));
    }
    Ok(())
}
