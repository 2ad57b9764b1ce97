//! Checkpoints in safetensors. A run directory `runs/NAME/` holds `ckpt-STEP/model.safetensors`
//! (parameters by readable names, metadata such as the architecture and config) and
//! `ckpt-STEP/train.safetensors` (optimizer moments; step, RNG and data-order state in its
//! metadata), plus a `latest` file naming the newest ckpt directory. Every write goes to a
//! temporary name first and is renamed into place; a directory being replaced is kept as
//! `ckpt-STEP.old` until its successor is in place; `latest` moves last, so an interrupted run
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

/// Writes `tensors` (read back from their device) and `metadata` to `path` atomically, as F32.
pub fn write_safetensors(path: &Path, tensors: &[(String, &Tensor)], metadata: &Metadata) -> Result<(), Error> {
    let host: Vec<(String, Vec<usize>, Vec<f32>)> = tensors.iter().map(|(n, t)| (n.clone(), t.shape().to_vec(), t.to_vec())).collect();
    write_host(path, &host, metadata, false)
}

/// Writes host tensors and `metadata` to `path` atomically, as F32 or (`f16`) rounded to F16
/// (half the size; [`read_safetensors`] widens them back).
pub fn write_host(path: &Path, tensors: &[(String, Vec<usize>, Vec<f32>)], metadata: &Metadata, f16: bool) -> Result<(), Error> {
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|(_, _, v)| if f16 { v.iter().flat_map(|&x| half::f16::from_f32(x).to_le_bytes()).collect() } else { v.iter().flat_map(|x| x.to_le_bytes()).collect() })
        .collect();
    let dtype = if f16 { safetensors::Dtype::F16 } else { safetensors::Dtype::F32 };
    let views = tensors
        .iter()
        .zip(&bytes)
        .map(|((n, s, _), b)| Ok((n.clone(), safetensors::tensor::TensorView::new(dtype, s.clone(), b).map_err(|e| file_err(path, format!("tensor {n}: {e}")))?)))
        .collect::<Result<Vec<_>, Error>>()?;
    let bytes = safetensors::serialize(views, Some(metadata.clone())).map_err(|e| file_err(path, e))?;
    write_atomic(path, &with_sorted_header(&bytes))
}

/// A safetensors file with its JSON header's keys in sorted order: `safetensors::serialize`
/// writes the metadata in the map's hash order, which changes from one process to the next, so
/// the same model exported twice gave two different files. A header that is not JSON is kept as
/// written: safetensors 0.8 writes `{},"__metadata__":{}}` for a file without tensors (an
/// optimizer state with none), which has nothing to sort.
fn with_sorted_header(file: &[u8]) -> Vec<u8> {
    let n = u64::from_le_bytes(file[..8].try_into().expect("an 8-byte header length")) as usize;
    // serde_json's objects are sorted maps.
    let Ok(header) = serde_json::from_slice::<serde_json::Value>(&file[8..8 + n]) else {
        return file.to_vec();
    };
    let mut json = serde_json::to_vec(&header).expect("a JSON value serialises");
    // The data stays 8-byte aligned, the header padded with spaces as safetensors pads it.
    json.resize(json.len().next_multiple_of(8), b' ');
    [&(json.len() as u64).to_le_bytes()[..], &json, &file[8 + n..]].concat()
}

/// Writes to `path.tmp`, syncs, then renames over `path`.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), Error> {
    use std::io::Write;
    let tmp = path.with_extension(format!("{}tmp", path.extension().map(|e| format!("{}.", e.to_string_lossy())).unwrap_or_default()));
    let mut f = std::fs::File::create(&tmp).map_err(|e| file_err(&tmp, e))?;
    f.write_all(bytes).and_then(|_| f.sync_all()).map_err(|e| file_err(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| file_err(path, e))
}

/// Reads every tensor of a safetensors file; all must be F32 or F16 (widened to f32).
pub fn read_safetensors(path: &Path) -> Result<TensorFile, Error> {
    parse_safetensors(&std::fs::read(path).map_err(|e| file_err(path, e))?, path)
}

/// The metadata of a safetensors file, read from its header alone (not the tensors).
pub fn read_metadata(path: &Path) -> Result<Metadata, Error> {
    use std::io::Read;
    let mut f = std::fs::File::open(path).map_err(|e| file_err(path, e))?;
    let mut len = [0u8; 8];
    f.read_exact(&mut len).map_err(|e| file_err(path, format!("not a safetensors file ({e})")))?;
    let len = u64::from_le_bytes(len);
    if len > 100 << 20 {
        return Err(file_err(path, format!("not a safetensors file (a header of {len} bytes)")));
    }
    let mut header = vec![0u8; len as usize];
    f.read_exact(&mut header).map_err(|e| file_err(path, format!("not a valid safetensors file ({e}); it may be truncated")))?;
    let header: serde_json::Value = serde_json::from_slice(&header).map_err(|e| file_err(path, format!("not a valid safetensors header ({e})")))?;
    let meta = header.get("__metadata__").and_then(|m| m.as_object());
    Ok(meta.map(|m| m.iter().filter_map(|(k, v)| Some((k.clone(), v.as_str()?.to_string()))).collect()).unwrap_or_default())
}

/// [`read_safetensors`] of a file's contents (a browser fetches them); `path` names it in errors.
pub fn parse_safetensors(bytes: &[u8], path: &Path) -> Result<TensorFile, Error> {
    let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| file_err(path, format!("not a valid safetensors file ({e}); it may be truncated")))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).map_err(|e| file_err(path, e))?;
    let mut tensors = Vec::new();
    let mut named = st.tensors();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, view) in named {
        let values: Vec<f32> = match view.dtype() {
            safetensors::Dtype::F32 => view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
            safetensors::Dtype::F16 => view.data().chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
            other => return Err(file_err(path, format!("tensor {name} is {other:?}, expected F32 or F16"))),
        };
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
/// The model weights' file in a checkpoint folder (and in an exported model's folder).
pub const MODEL_FILE: &str = "model.safetensors";

/// Saves checkpoint `step` under `run_dir` and moves `latest` to it. The files go to
/// `ckpt-STEP.partial` first; `install_steps` then puts it in place so that a crash at any
/// point leaves a checkpoint that `resolve_checkpoint` finds.
pub fn save_checkpoint(run_dir: &Path, step: u64, model: &[(String, &Tensor)], model_meta: &Metadata, train: &[(String, &Tensor)], train_meta: &Metadata) -> Result<CheckpointPaths, Error> {
    let name = format!("ckpt-{step}");
    write_partial(run_dir, &name, model, model_meta, train, train_meta)?;
    for s in install_steps(run_dir, &name) {
        s.run(run_dir)?;
    }
    let dir = run_dir.join(&name);
    Ok(CheckpointPaths { model: dir.join(MODEL_FILE), train: dir.join("train.safetensors"), dir })
}

/// Writes the checkpoint's files to `NAME.partial`.
fn write_partial(run_dir: &Path, name: &str, model: &[(String, &Tensor)], model_meta: &Metadata, train: &[(String, &Tensor)], train_meta: &Metadata) -> Result<(), Error> {
    let partial = run_dir.join(format!("{name}.partial"));
    // A leftover partial directory is from a crashed save and never the only copy of anything.
    if partial.exists() {
        std::fs::remove_dir_all(&partial).map_err(|e| file_err(&partial, e))?;
    }
    std::fs::create_dir_all(&partial).map_err(|e| file_err(&partial, e))?;
    write_safetensors(&partial.join(MODEL_FILE), model, model_meta)?;
    write_safetensors(&partial.join("train.safetensors"), train, train_meta)?;
    sync_dir(&partial)
}

/// One filesystem change of installing a checkpoint.
#[derive(Debug)]
enum Step {
    Rename(PathBuf, PathBuf),
    RemoveDir(PathBuf),
    Latest(String),
}

impl Step {
    fn run(&self, run_dir: &Path) -> Result<(), Error> {
        match self {
            Step::Rename(from, to) => std::fs::rename(from, to).map_err(|e| file_err(to, format!("renaming {} to it: {e}", from.display())))?,
            Step::RemoveDir(d) => std::fs::remove_dir_all(d).map_err(|e| file_err(d, e))?,
            Step::Latest(name) => write_atomic(&run_dir.join(LATEST), format!("{name}\n").as_bytes())?,
        }
        sync_dir(run_dir)
    }
}

/// The steps that move the complete `NAME.partial` to `NAME`. rename(2) cannot replace a
/// non-empty directory, so an existing `NAME` is first renamed to `NAME.old`, which
/// `resolve_checkpoint` falls back to while `NAME` is missing, and removed only once the new
/// one is in place and `latest` names it.
fn install_steps(run_dir: &Path, name: &str) -> Vec<Step> {
    let dir = run_dir.join(name);
    let partial = run_dir.join(format!("{name}.partial"));
    let old = backup_of(&dir);
    let replacing = dir.exists();
    let mut steps = Vec::new();
    if replacing {
        // `NAME` is complete (it only ever appears by a rename of a complete partial), so an
        // older backup beside it is not needed.
        if old.exists() {
            steps.push(Step::RemoveDir(old.clone()));
        }
        steps.push(Step::Rename(dir.clone(), old.clone()));
    }
    steps.push(Step::Rename(partial, dir));
    steps.push(Step::Latest(name.to_string()));
    if replacing || old.exists() {
        steps.push(Step::RemoveDir(old));
    }
    steps
}

fn backup_of(dir: &Path) -> PathBuf {
    let mut name = dir.file_name().unwrap_or_default().to_os_string();
    name.push(".old");
    dir.with_file_name(name)
}

/// Makes renames and new entries in `dir` durable (a rename is not, until its directory is
/// synced). Only Unix can open a directory for that.
fn sync_dir(dir: &Path) -> Result<(), Error> {
    if !cfg!(unix) {
        return Ok(());
    }
    std::fs::File::open(dir).and_then(|d| d.sync_all()).map_err(|e| file_err(dir, e))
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
    let mut dir = path.to_path_buf();
    if latest.is_file() {
        let name = std::fs::read_to_string(&latest).map_err(|e| file_err(&latest, e))?;
        dir = path.join(name.trim());
        // A save that crashed while replacing the directory `latest` names left the previous one as its backup.
        let backup = backup_of(&dir);
        if !dir.join(MODEL_FILE).is_file() && backup.join(MODEL_FILE).is_file() {
            dir = backup;
        }
    }
    let model = dir.join(MODEL_FILE);
    if !model.is_file() {
        return Err(file_err(&model, "missing: not a checkpoint directory"));
    }
    Ok(CheckpointPaths { train: dir.join("train.safetensors"), model, dir })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tagged(tag: &str) -> Metadata {
        Metadata::from([("tag".to_string(), tag.to_string())])
    }

    fn save(run: &Path, step: u64, tag: &str) {
        save_checkpoint(run, step, &[], &tagged(tag), &[], &tagged(tag)).unwrap();
    }

    /// The tag of the checkpoint the run directory resolves to, read from a complete file.
    fn resolved_tag(run: &Path) -> String {
        let paths = resolve_checkpoint(run).unwrap_or_else(|e| panic!("no checkpoint resolves: {e}"));
        read_safetensors(&paths.train).unwrap();
        read_safetensors(&paths.model).unwrap().metadata["tag"].clone()
    }

    #[test]
    fn the_same_tensors_and_metadata_give_the_same_bytes() {
        let dir = std::env::temp_dir();
        let tensors = vec![("b.weight".to_string(), vec![2], vec![1.5f32, -2.0]), ("a.bias".to_string(), vec![1], vec![0.25f32])];
        let entries: Vec<(String, String)> = (0..16).map(|i| (format!("key{i}"), format!("value \"{i}\""))).collect();
        let mut files = Vec::new();
        for k in 0..2 {
            // A map built anew (its own hash seed), its entries inserted in another order.
            let mut meta = Metadata::new();
            for i in 0..16 {
                let (key, value) = &entries[if k == 0 { i } else { 15 - i }];
                meta.insert(key.clone(), value.clone());
            }
            let path = dir.join(format!("duet-sorted-{}-{k}.safetensors", std::process::id()));
            write_host(&path, &tensors, &meta, false).unwrap();
            files.push((std::fs::read(&path).unwrap(), read_safetensors(&path).unwrap()));
            std::fs::remove_file(&path).unwrap();
        }
        assert!(files[0].0 == files[1].0, "two writes of the same model differ");
        let back = &files[0].1;
        assert_eq!(back.metadata, entries.iter().cloned().collect::<Metadata>());
        let mut got = back.tensors.clone();
        got.sort_by(|a, b| a.0.cmp(&b.0));
        let mut want = tensors.clone();
        want.sort_by(|a, b| a.0.cmp(&b.0));
        assert_eq!(got, want);
    }

    #[test]
    fn f16_files_read_back_as_the_rounded_values() {
        let path = std::env::temp_dir().join(format!("duet-f16-{}.safetensors", std::process::id()));
        let values = vec![0.1f32, -3.25, 65504.0, 1e-6, 0.0, 2.5e-3];
        let tensors = vec![("a.weight".to_string(), vec![2, 3], values.clone())];
        write_host(&path, &tensors, &tagged("half"), true).unwrap();
        let back = read_safetensors(&path).unwrap();
        let want: Vec<f32> = values.iter().map(|&x| half::f16::from_f32(x).to_f32()).collect();
        assert_eq!((back.tensors[0].1.clone(), &back.tensors[0].2), (vec![2, 3], &want));
        assert!(want.iter().zip(&values).all(|(h, x)| (h - x).abs() <= 1e-3 * x.abs() + 1e-7), "{want:?} vs {values:?}");
        assert_eq!(back.metadata["tag"], "half");
        // Two bytes a value against F32's four.
        let full = path.with_extension("f32");
        write_host(&full, &tensors, &tagged("half"), false).unwrap();
        let size = |p: &Path| std::fs::metadata(p).unwrap().len() as i64;
        // (The two headers differ only in "F16"/"F32" and in the offsets 12/24, of one length.)
        assert_eq!(size(&full) - size(&path), 2 * values.len() as i64);
        let _ = std::fs::remove_file(&full);
        let _ = std::fs::remove_file(&path);
    }

    fn leftovers(run: &Path) -> Vec<String> {
        let names = std::fs::read_dir(run).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned());
        names.filter(|n| n.ends_with(".partial") || n.ends_with(".old") || n.ends_with(".tmp")).collect()
    }

    /// A save of step 20 that crashes after each of its steps in turn (replacing the ckpt-20
    /// that `latest` names, or adding ckpt-20 beside ckpt-10) always leaves the old or the new
    /// checkpoint resolvable, and the next save, of the same step or another, goes through.
    #[test]
    fn a_save_interrupted_at_any_step_leaves_a_checkpoint() {
        for replacing in [true, false] {
            for next_step in [20, 30] {
                for crash_after in 0.. {
                    let run = std::env::temp_dir().join(format!("duet-ckpt-crash-{replacing}-{next_step}-{crash_after}-{}", std::process::id()));
                    let _ = std::fs::remove_dir_all(&run);
                    std::fs::create_dir_all(&run).unwrap();
                    save(&run, 10, "ten");
                    let before = if replacing {
                        save(&run, 20, "twenty");
                        "twenty"
                    } else {
                        "ten"
                    };
                    write_partial(&run, "ckpt-20", &[], &tagged("new"), &[], &tagged("new")).unwrap();
                    let steps = install_steps(&run, "ckpt-20");
                    for s in &steps[..crash_after.min(steps.len())] {
                        s.run(&run).unwrap();
                    }
                    let tag = resolved_tag(&run);
                    let done = crash_after >= steps.len();
                    assert!(tag == before || tag == "new", "after {crash_after} of {steps:?}: resolves to {tag}");
                    if done {
                        assert_eq!(tag, "new");
                        assert_eq!(leftovers(&run), Vec::<String>::new());
                    }
                    save(&run, next_step, "next");
                    assert_eq!(resolved_tag(&run), "next", "next save after {crash_after} of {steps:?}");
                    if next_step == 20 {
                        assert_eq!(leftovers(&run), Vec::<String>::new(), "after {crash_after} of {steps:?}");
                    }
                    assert_eq!(read_safetensors(&run.join("ckpt-10/model.safetensors")).unwrap().metadata["tag"], "ten");
                    std::fs::remove_dir_all(&run).unwrap();
                    if done {
                        break;
                    }
                }
            }
        }
    }
}
