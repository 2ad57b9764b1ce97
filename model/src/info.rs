//! `engine-cli info`: what a checkpoint is (format, architecture, config, step) and the settings
//! it was trained with, read from the files' headers without loading any weights. Scripts ask it
//! whether a run can be resumed with today's flags.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use engine::checkpoint;
use serde::Serialize;

use crate::denoiser::Denoiser;
use crate::train;

#[derive(Args, Clone, Debug)]
pub struct InfoArgs {
    /// A run folder (its latest checkpoint), a ckpt-STEP folder or a model.safetensors file.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Print JSON instead of `key: value` lines.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Serialize)]
pub struct Info {
    /// The model file described.
    pub model: PathBuf,
    /// The model file's metadata, without the normalisation statistics (a long list of numbers)
    /// and with the config as its own map.
    pub meta: BTreeMap<String, String>,
    pub config: serde_json::Value,
    /// The training settings of train.safetensors beside it (empty for an exported model).
    pub training: BTreeMap<String, String>,
}

pub fn read(args: &InfoArgs) -> Result<Info> {
    let paths = checkpoint::resolve_checkpoint(&args.checkpoint)?;
    let name = paths.model.display().to_string();
    let meta = checkpoint::read_metadata(&paths.model)?;
    train::check_format(&meta, &name)?;
    let (cfg, _) = Denoiser::check_meta(&meta).with_context(|| name.clone())?;
    let training = if paths.train.is_file() { checkpoint::read_metadata(&paths.train)?.into_iter().collect() } else { BTreeMap::new() };
    let meta = meta.into_iter().filter(|(k, _)| k != "norm" && k != "config").collect();
    Ok(Info { model: paths.model, meta, config: serde_json::to_value(cfg)?, training })
}

/// The lines `info` prints: `key: value`, the config's fields as `config.KEY` and the training
/// settings as `train.KEY`.
pub fn lines(info: &Info) -> Vec<String> {
    let mut out = vec![format!("model: {}", info.model.display())];
    out.extend(info.meta.iter().map(|(k, v)| format!("{k}: {v}")));
    if let Some(cfg) = info.config.as_object() {
        out.extend(cfg.iter().map(|(k, v)| format!("config.{k}: {}", v.as_str().map_or_else(|| v.to_string(), str::to_string))));
    }
    out.extend(info.training.iter().map(|(k, v)| format!("train.{k}: {v}")));
    out
}

pub fn run(args: InfoArgs) -> Result<()> {
    let info = read(&args)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&info)?);
    } else {
        lines(&info).iter().for_each(|l| println!("{l}"));
    }
    Ok(())
}
