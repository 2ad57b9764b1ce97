//! `engine-cli export`: a checkpoint's model file alone, for shipping (e.g. the default model):
//! no optimizer state, optionally rounded to F16 (half the size; loaders widen it back to f32).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use engine::checkpoint;

use crate::denoiser::Denoiser;
use crate::train;

#[derive(Args, Clone, Debug)]
pub struct ExportArgs {
    /// A run folder (its latest checkpoint), a ckpt-STEP folder or a model.safetensors file.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The model file to write (e.g. weights/default/model.safetensors).
    #[arg(long)]
    pub out: PathBuf,
    /// Store the weights as F16.
    #[arg(long)]
    pub f16: bool,
}

pub fn run(args: ExportArgs) -> Result<()> {
    let paths = checkpoint::resolve_checkpoint(&args.checkpoint)?;
    let file = checkpoint::read_safetensors(&paths.model)?;
    let name = paths.model.display().to_string();
    train::check_format(&file.metadata, &name)?;
    Denoiser::check_meta(&file.metadata).with_context(|| name.clone())?;
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let mut meta = file.metadata.clone();
    meta.insert("exported_from".into(), paths.dir.display().to_string());
    checkpoint::write_host(&args.out, &file.tensors, &meta, args.f16)?;
    let params: usize = file.tensors.iter().map(|(_, _, v)| v.len()).sum();
    let bytes = std::fs::metadata(&args.out).map(|m| m.len()).unwrap_or(0);
    println!("wrote {} ({params} parameters as {}, {:.1} MB)", args.out.display(), if args.f16 { "F16" } else { "F32" }, bytes as f64 / 1e6);
    Ok(())
}
