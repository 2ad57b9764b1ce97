//! Checkpoints in safetensors. A run directory `runs/NAME/` holds `ckpt-STEP/model.safetensors`
//! (parameters by readable names, metadata such as the architecture and config) and
//! `ckpt-STEP/train.safetensors` (optimizer moments; step, RNG and data-order state in its
//! metadata), plus a `latest` file naming the newest ckpt directory. Every write goes to a
//! temporary name first and is renamed into place; `latest` moves last, so an interrupted run
//! keeps its previous checkpoint.

use crate::{Device, Error, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

pub type Metadata = HashMap<String, String>;

/// The f32 tensors and metadata of one safetensors file, on the host.
pub struct TensorFile {
    pub path: PathBuf,
    pub tensors: Vec<(String, Vec<usize>, Vec<f32>)>,
    pub metadata: Metadata,
}

fn file_err(path: &Path, msg: impl std::fmt::Display) -> Error {
    Error::File { path: path.to_path_buf(), msg: msg.to_string() }
}

/// Writes `tensors` (read back from their device) and `metadata` to `path` atomically.
pub fn write_safetensors(path: &Path, tensors: &[(String, &Tensor)], metadata: &Metadata) -> Result<(), Error> {
    let host: Vec<(String, Vec<usize>, Vec<f32>)> = tensors.iter().map(|(n, t)| (n.clone(), t.shape().to_vec(), t.to_vec())).collect();
    let views = host
        .iter()
        .map(|(n, s, v)| Ok((n.clone(), safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), bytemuck::cast_slice(v)).map_err(|e| file_err(path, format!("tensor {n}: {e}")))?)))
        .collect::<Result<Vec<_>, Error>>()?;
    let bytes = safetensors::serialize(views, Some(metadata.clone())).map_err(|e| file_err(path, e))?;
    write_atomic(path, &bytes)
}

/// Writes to `path.tmp`, syncs, then renames over `path`.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), Error> {
    use std::io::Write;
    let tmp = path.with_extension(format!("{}tmp", path.extension().map(|e| format!("{}.", e.to_string_lossy())).unwrap_or_default()));
    let mut f = std::fs::File::create(&tmp).map_err(|e| file_err(&tmp, e))?;
    f.write_all(bytes).and_then(|_| f.sync_all()).map_err(|e| file_err(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| file_err(path, e))
}

/// Reads every tensor of a safetensors file; all must be F32.
pub fn read_safetensors(path: &Path) -> Result<TensorFile, Error> {
    let bytes = std::fs::read(path).map_err(|e| file_err(path, e))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| file_err(path, format!("not a valid safetensors file ({e}); it may be truncated")))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| file_err(path, e))?;
    let mut tensors = Vec::new();
    let mut named = st.tensors();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, view) in named {
        if view.dtype() != safetensors::Dtype::F32 {
            return Err(file_err(path, format!("tensor {name} is {:?}, expected F32", view.dtype())));
        }
        let values: Vec<f32> = view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        tensors.push((name, view.shape().to_vec(), values));
    }
    Ok(TensorFile { path: path.to_path_buf(), tensors, metadata: meta.metadata().clone().unwrap_or_default() })
}

impl TensorFile {
    /// Copies the file's tensors into `targets` by name, checking every shape. Unknown or
    /// missing names are errors unless `partial` (initialising from another model); returns the
    /// names that were loaded.
    pub fn load_into(&self, dev: &Device, targets: &[(String, Tensor)], partial: bool) -> Result<Vec<String>, Error> {
        let by_name: HashMap<&str, (&Vec<usize>, &Vec<f32>)> = self.tensors.iter().map(|(n, s, v)| (n.as_str(), (s, v))).collect();
        if !partial {
            let known: std::collections::HashSet<&str> = targets.iter().map(|(n, _)| n.as_str()).collect();
            if let Some((n, _, _)) = self.tensors.iter().find(|(n, _, _)| !known.contains(n.as_str())) {
                return Err(file_err(&self.path, format!("unexpected tensor {n} (not part of this model)")));
            }
        }
        let mut loaded = Vec::new();
        for (name, t) in targets {
            match by_name.get(name.as_str()) {
                Some((shape, values)) => {
                    if shape.as_slice() != t.shape() {
                        return Err(file_err(&self.path, format!("tensor {name} has shape {shape:?}, the model expects {:?}", t.shape())));
                    }
                    dev.write(t, values);
                    loaded.push(name.clone());
                }
                None if partial => {}
                None => return Err(file_err(&self.path, format!("tensor {name} is missing"))),
            }
        }
        Ok(loaded)
    }

    pub fn get(&self, name: &str) -> Option<(&[usize], &[f32])> {
        self.tensors.iter().find(|(n, _, _)| n == name).map(|(_, s, v)| (s.as_slice(), v.as_slice()))
    }
}

/// The files of one checkpoint.
#[derive(Clone, Debug, PartialEq)]
pub struct CheckpointPaths {
    pub dir: PathBuf,
    pub model: PathBuf,
    pub train: PathBuf,
}

pub const LATEST: &str = "latest";

/// Saves checkpoint `step` under `run_dir` and moves `latest` to it.
pub fn save_checkpoint(run_dir: &Path, step: u64, model: &[(String, &Tensor)], model_meta: &Metadata, train: &[(String, &Tensor)], train_meta: &Metadata) -> Result<CheckpointPaths, Error> {
    let name = format!("ckpt-{step}");
    let dir = run_dir.join(&name);
    let partial = run_dir.join(format!("{name}.partial"));
    if partial.exists() {
        std::fs::remove_dir_all(&partial).map_err(|e| file_err(&partial, e))?;
    }
    std::fs::create_dir_all(&partial).map_err(|e| file_err(&partial, e))?;
    write_safetensors(&partial.join("model.safetensors"), model, model_meta)?;
    write_safetensors(&partial.join("train.safetensors"), train, train_meta)?;
    if dir.exists() {
        std::fs::remove_dir_all(&dir).map_err(|e| file_err(&dir, e))?;
    }
    std::fs::rename(&partial, &dir).map_err(|e| file_err(&dir, e))?;
    write_atomic(&run_dir.join(LATEST), format!("{name}\n").as_bytes())?;
    Ok(CheckpointPaths { model: dir.join("model.safetensors"), train: dir.join("train.safetensors"), dir })
}

/// Accepts a run directory (its `latest`), a ckpt directory or a model.safetensors file.
pub fn resolve_checkpoint(path: &Path) -> Result<CheckpointPaths, Error> {
    if path.is_file() {
        let dir = path.parent().unwrap_or(Path::new(".")).to_path_buf();
        return Ok(CheckpointPaths { model: path.to_path_buf(), train: dir.join("train.safetensors"), dir });
    }
    if !path.is_dir() {
        return Err(file_err(path, "no such checkpoint (give a run directory, a ckpt-STEP directory or a model.safetensors file)"));
    }
    let latest = path.join(LATEST);
    let dir = if latest.is_file() {
        let name = std::fs::read_to_string(&latest).map_err(|e| file_err(&latest, e))?;
        path.join(name.trim())
    } else {
        path.to_path_buf()
    };
    let model = dir.join("model.safetensors");
    if !model.is_file() {
        return Err(file_err(&model, "missing: not a checkpoint directory"));
    }
    Ok(CheckpointPaths { train: dir.join("train.safetensors"), model, dir })
}
