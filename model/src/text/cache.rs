//! A dataset's sentence features, computed once and kept in a safetensors file next to the
//! data, keyed by the model file's hash and the sentence text.

use super::{TextEncoder, TextError, HIDDEN};
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// File name of the cache in a dataset's folder.
const CACHE_NAME: &str = "text-features.safetensors";
const FORMAT: &str = "duet-text-features-1";

/// Where the features of the dataset in `data_dir` are cached.
pub fn cache_file(data_dir: &Path) -> PathBuf {
    data_dir.join(CACHE_NAME)
}

/// One sentence's features on the host.
#[derive(Clone, Debug, PartialEq)]
pub struct SentenceFeatures {
    /// Token features [len, HIDDEN], row-major.
    pub tokens: Vec<f32>,
    pub len: usize,
    /// The pooled, L2-normalised embedding [HIDDEN].
    pub pooled: Vec<f32>,
}

/// Features of the requested sentences, in order.
pub struct Cached {
    pub features: Vec<SentenceFeatures>,
    /// How many distinct sentences had to be encoded (0 when the cache held them all).
    pub computed: usize,
}

impl TextEncoder {
    /// Features of `sentences`, read from the cache file `path` where it holds them for this
    /// model; the others are encoded and the file is rewritten with old and new entries. A
    /// cache of another model, or one that cannot be read, is rebuilt with a warning.
    pub fn cached_features(&self, path: &Path, sentences: &[&str]) -> Result<Cached, TextError> {
        let mut entries = if path.exists() {
            match read(path, self.model_hash()) {
                Ok(e) => e,
                Err(why) => {
                    eprintln!("warning: rebuilding the text feature cache {}: {why}", path.display());
                    HashMap::new()
                }
            }
        } else {
            HashMap::new()
        };
        let mut missing: Vec<&str> = sentences.iter().copied().filter(|s| !entries.contains_key(*s)).collect();
        missing.sort_unstable();
        missing.dedup();
        let computed = missing.len();
        if computed > 0 {
            let enc = self.encode(&missing)?;
            for (s, f) in missing.iter().zip(enc.into_features()) {
                entries.insert(s.to_string(), f);
            }
            write(path, self.model_hash(), &entries)?;
        }
        let features = sentences.iter().map(|s| entries[*s].clone()).collect();
        Ok(Cached { features, computed })
    }
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// Entries are stored as tensors `tokens.<i>` [len, HIDDEN] and `pooled.<i>` [HIDDEN], with the
/// sentences, in order of i, as a JSON list in the metadata.
fn write(path: &Path, model_hash: &str, entries: &HashMap<String, SentenceFeatures>) -> Result<(), TextError> {
    let failed = |e: &dyn std::fmt::Display| TextError(format!("cannot write the text feature cache {}: {e}", path.display()));
    let sorted: BTreeMap<&String, &SentenceFeatures> = entries.iter().collect();
    let mut data: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::with_capacity(2 * sorted.len());
    for (i, f) in sorted.values().enumerate() {
        data.push((format!("tokens.{i}"), Dtype::F32, vec![f.len, HIDDEN], f32_bytes(&f.tokens)));
        data.push((format!("pooled.{i}"), Dtype::F32, vec![HIDDEN], f32_bytes(&f.pooled)));
    }
    let views = data
        .iter()
        .map(|(name, dt, shape, bytes)| TensorView::new(*dt, shape.clone(), bytes).map(|v| (name.clone(), v)))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| failed(&e))?;
    let sentences: Vec<&String> = sorted.keys().copied().collect();
    let meta = HashMap::from([
        ("format".to_string(), FORMAT.to_string()),
        ("model_sha256".to_string(), model_hash.to_string()),
        ("sentences".to_string(), serde_json::to_string(&sentences).map_err(|e| failed(&e))?),
    ]);
    // Write beside and rename, so an interrupted run never leaves a half-written cache.
    let partial = path.with_extension("safetensors.partial");
    safetensors::serialize_to_file(views, Some(meta), &partial).map_err(|e| failed(&e))?;
    std::fs::rename(&partial, path).map_err(|e| failed(&e))
}

/// The cache's entries, or why it cannot be used with this model.
fn read(path: &Path, model_hash: &str) -> Result<HashMap<String, SentenceFeatures>, String> {
    let bytes = std::fs::read(path).map_err(|e| e.to_string())?;
    let (_, header) = SafeTensors::read_metadata(&bytes).map_err(|e| format!("not a safetensors file ({e})"))?;
    let meta = header.metadata().clone().unwrap_or_default();
    if meta.get("format").map(String::as_str) != Some(FORMAT) {
        return Err(format!("not a {FORMAT} file"));
    }
    if meta.get("model_sha256").map(String::as_str) != Some(model_hash) {
        return Err("it was computed with another model file".into());
    }
    let sentences: Vec<String> = serde_json::from_str(meta.get("sentences").map_or("", |s| s.as_str()))
        .map_err(|e| format!("bad sentence list ({e})"))?;
    let file = SafeTensors::deserialize(&bytes).map_err(|e| e.to_string())?;
    let floats = |name: &str, shape_ok: &dyn Fn(&[usize]) -> bool| -> Result<(Vec<f32>, Vec<usize>), String> {
        let t = file.tensor(name).map_err(|_| format!("tensor {name} is missing"))?;
        if t.dtype() != Dtype::F32 || !shape_ok(t.shape()) {
            return Err(format!("tensor {name} is {:?} {:?}", t.dtype(), t.shape()));
        }
        let v = t.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
        Ok((v, t.shape().to_vec()))
    };
    let mut entries = HashMap::with_capacity(sentences.len());
    for (i, s) in sentences.into_iter().enumerate() {
        let (tokens, shape) = floats(&format!("tokens.{i}"), &|sh| sh.len() == 2 && sh[1] == HIDDEN)?;
        let (pooled, _) = floats(&format!("pooled.{i}"), &|sh| sh == [HIDDEN])?;
        entries.insert(s, SentenceFeatures { tokens, len: shape[0], pooled });
    }
    Ok(entries)
}
