//! The motion-data subcommands of `engine-cli`: `data synth|synth-solo|ntu|normalize|probe`,
//! `render`, `bvh`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};

use super::dataset::{self, SampleMeta};
use super::features::{self, FeatureFrame, FEATURE_DIM, STATE_DIM};
use super::skeleton::{Pose, NUM_JOINTS};
use super::synth::SynthConfig;
use super::{bounds, bvh, normalize, npy, ntu, probe, render, synth};

#[derive(Subcommand)]
pub enum DataCommand {
    /// Generate the synthetic 26-class two-person interaction set.
    Synth {
        /// Output folder (created; existing samples are overwritten).
        #[arg(long)]
        out: PathBuf,
        /// Interactions in the train split (performers 0-29).
        #[arg(long, default_value_t = 4000)]
        train: usize,
        /// Interactions in the val split (performers 30-34).
        #[arg(long, default_value_t = 600)]
        val: usize,
        /// Interactions in the test split (performers 35-39).
        #[arg(long, default_value_t = 600)]
        test: usize,
        /// Seed of everything random: performers, samples, roles, annotation ranks.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Generate the synthetic single-person text-motion set that pretrains the denoiser (one
    /// person per sample, several phrasings per motion, none naming anyone else). It has no
    /// norm.json: training normalises it with an interaction set's.
    SynthSolo {
        /// Output folder (created; existing samples are overwritten).
        #[arg(long)]
        out: PathBuf,
        /// Samples in the train split (performers 40-69, none of the interaction set's).
        #[arg(long, default_value_t = 3000)]
        train: usize,
        /// Samples in the val split (performers 70-74).
        #[arg(long, default_value_t = 300)]
        val: usize,
        /// Samples in the test split (performers 75-79).
        #[arg(long, default_value_t = 300)]
        test: usize,
        /// Seed of everything random: performers, motions, phrasings.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Convert a folder of NTU RGB+D .skeleton files (the 26 two-person classes).
    Ntu {
        /// Folder with S###C###P###R###A###.skeleton files.
        #[arg(long)]
        skeletons: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Recompute norm.json (mean/std of the train split) of an interaction set folder (a
    /// single-person set has none: it is normalised with an interaction set's).
    Normalize {
        /// Data set folder (holding manifest.json).
        #[arg(long)]
        data: PathBuf,
    },
    /// How separable the classes are by a linear probe (ridge regression on each sample's
    /// feature means and spreads over time): trained on train, strength chosen on val, scored on test.
    Probe {
        /// Data set folder (holding manifest.json).
        #[arg(long)]
        data: PathBuf,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Args)]
pub struct RenderArgs {
    /// A sample folder (joints.npy, or features.npy + state.npy), a .npy file of joints
    /// [P, T, 22, 3] / [T, 22, 3] or features [P, F, 263] (with state.npy beside it), or a BVH.
    /// NaN and values beyond ±1000 (joint coordinates in metres, features, the state's x and z)
    /// are refused.
    #[arg(long)]
    pub motion: PathBuf,
    /// Animated GIF to write.
    #[arg(long, default_value = "preview.gif")]
    pub out: PathBuf,
    /// PNG filmstrip to write (default: the GIF's path with .png).
    #[arg(long)]
    pub strip: Option<PathBuf>,
    /// Caption of each person, in order (default: from meta.json, else "person N").
    #[arg(long)]
    pub caption: Vec<String>,
}

#[derive(Args)]
pub struct BvhArgs {
    /// The same inputs as `render --motion`.
    #[arg(long)]
    pub motion: PathBuf,
    /// Folder for person1.bvh, person2.bvh, ...
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run_data(cmd: DataCommand) -> Result<()> {
    match cmd {
        DataCommand::Synth { out, train, val, test, seed } => {
            std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
            let cfg = SynthConfig { counts: [train, val, test], seed };
            let start = std::time::Instant::now();
            let m = synth::write_dataset(&out, &cfg, true)?;
            println!(
                "wrote {} samples ({train} train / {val} val / {test} test) to {} in {:.1} s\nhash {}\nmean/std of the train split in {}",
                m.samples.len(),
                out.display(),
                start.elapsed().as_secs_f64(),
                m.hash,
                out.join("norm.json").display()
            );
        }
        DataCommand::SynthSolo { out, train, val, test, seed } => {
            std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
            let cfg = SynthConfig { counts: [train, val, test], seed };
            let start = std::time::Instant::now();
            let m = synth::write_solo_dataset(&out, &cfg, true)?;
            println!(
                "wrote {} single-person samples ({train} train / {val} val / {test} test, {} motions) to {} in {:.1} s\nhash {}",
                m.samples.len(),
                m.classes.len(),
                out.display(),
                start.elapsed().as_secs_f64(),
                m.hash
            );
        }
        DataCommand::Ntu { skeletons, out } => {
            std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
            let (m, report) = ntu::convert_dir(&skeletons, &out, true)?;
            for f in &report.failed {
                eprintln!("skipped: {f}");
            }
            println!(
                "converted {} files into {}; skipped {} of other classes, {} with names not like S001C001P001R001A050, {} unreadable\nhash {}",
                report.converted,
                out.display(),
                report.other_class,
                report.bad_name,
                report.failed.len(),
                m.hash
            );
        }
        DataCommand::Normalize { data } => {
            let m = dataset::read_manifest(&data)?;
            let n = normalize::write(&data, &m)?;
            println!("{}: mean/std over {} train samples ({} frames)", data.join("norm.json").display(), n.train_samples, n.train_frames);
        }
        DataCommand::Probe { data, json } => {
            let r = probe::run(&data)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                probe::print(&r);
            }
        }
    }
    Ok(())
}

/// A motion to preview or export, with one caption per person.
pub struct Loaded {
    pub persons: Vec<Vec<Pose>>,
    pub captions: Vec<String>,
    pub title: String,
    /// The file(s) the joint positions come from, for messages.
    pub source: String,
}

fn joints_from_array(a: &npy::Array, name: &str) -> Result<Vec<Vec<Pose>>> {
    let (p, t) = match a.shape.as_slice() {
        [p, t, j, 3] if *j == NUM_JOINTS => (*p, *t),
        [t, j, 3] if *j == NUM_JOINTS => (1, *t),
        s => bail!("{name}: joints must have shape [P, T, 22, 3] or [T, 22, 3], found {s:?}"),
    };
    Ok((0..p)
        .map(|k| {
            (0..t)
                .map(|f| {
                    std::array::from_fn(|j| {
                        let o = ((k * t + f) * NUM_JOINTS + j) * 3;
                        glam::DVec3::new(a.data[o] as f64, a.data[o + 1] as f64, a.data[o + 2] as f64)
                    })
                })
                .collect()
        })
        .collect())
}

/// Decodes features [P, F, 263] with their states [P, 4]; `name` and `state_name` are the files.
/// One person's may also be [F, 263] with its state [4].
fn decode_features(feats: &npy::Array, state: &npy::Array, name: &str, state_name: &str) -> Result<Vec<Vec<Pose>>> {
    let (p, f, d, s) = match (feats.shape.as_slice(), state.shape.as_slice()) {
        ([p, f, d], s) => (p, f, d, s.to_vec()),
        ([f, d], [STATE_DIM]) => (&1, f, d, vec![1, STATE_DIM]),
        _ => bail!("{name}: features must have shape [P, F, 263] (or [F, 263] with a state of [4]), found {:?} with state {:?} in {state_name}", feats.shape, state.shape),
    };
    if *d != FEATURE_DIM || s != [*p, STATE_DIM] {
        bail!("{name}: features {:?} and state {:?} in {state_name} do not match [P, F, 263] and [P, 4]", feats.shape, state.shape);
    }
    let frames: Vec<Vec<FeatureFrame>> = (0..*p)
        .map(|k| (0..*f).map(|t| std::array::from_fn(|i| feats.data[(k * f + t) * FEATURE_DIM + i])).collect())
        .collect();
    let states: Vec<[f32; STATE_DIM]> = state.data.chunks_exact(STATE_DIM).map(|s| [s[0], s[1], s[2], s[3]]).collect();
    bounds::check_features(&frames, name)?;
    bounds::check_states(&states, state_name)?;
    Ok(frames.iter().zip(&states).map(|(f, s)| features::decode(f, s)).collect())
}

/// Loads any input `render --motion` accepts. Every joint position is checked against
/// [`bounds`], so huge values are refused instead of taking minutes to draw.
pub fn load_motion(path: &Path) -> Result<Loaded> {
    let name = path.display().to_string();
    let mut title = path.file_name().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
    let mut captions = Vec::new();
    // The joint positions, and the file they come from for error messages.
    let (persons, source) = if path.is_dir() {
        let meta_path = path.join("meta.json");
        if meta_path.exists() {
            let text = std::fs::read_to_string(&meta_path).with_context(|| format!("cannot read {}", meta_path.display()))?;
            let meta: SampleMeta = serde_json::from_str(&text).with_context(|| format!("{}: not a valid meta.json", meta_path.display()))?;
            captions = meta.sentences.to_vec();
            title = format!("{}  [{}]", meta.id, meta.class_name);
        }
        let joints_path = path.join("joints.npy");
        if joints_path.exists() {
            let source = joints_path.display().to_string();
            (joints_from_array(&npy::read(&joints_path)?, &source)?, source)
        } else if path.join("features.npy").exists() {
            // Any number of persons: a pair, or one person of a single-person set.
            let (feats_path, state_path) = (path.join("features.npy"), path.join("state.npy"));
            let (feats_name, state_name) = (feats_path.display().to_string(), state_path.display().to_string());
            let decoded = decode_features(&npy::read(&feats_path)?, &npy::read(&state_path)?, &feats_name, &state_name)?;
            (decoded, format!("joints decoded from {feats_name} and {state_name}"))
        } else {
            bail!("{name}: folder has neither joints.npy nor features.npy");
        }
    } else {
        match path.extension().and_then(|e| e.to_str()) {
            Some("npy") => {
                let a = npy::read(path)?;
                if a.shape.last() == Some(&FEATURE_DIM) {
                    let state_path = path.with_file_name("state.npy");
                    let state = npy::read(&state_path).with_context(|| format!("{name}: features need the initial state in {}", state_path.display()))?;
                    let state_name = state_path.display().to_string();
                    (decode_features(&a, &state, &name, &state_name)?, format!("joints decoded from {name} and {state_name}"))
                } else {
                    (joints_from_array(&a, &name)?, name.clone())
                }
            }
            Some("bvh") => (vec![bvh::load(path, synth::FPS)?], name.clone()),
            _ => bail!("{name}: expected a sample folder, a .npy or a .bvh file"),
        }
    };
    if persons.is_empty() || persons.iter().any(|p| p.is_empty()) {
        bail!("{source}: no frames to show");
    }
    bounds::check_joints(&persons, &source)?;
    while captions.len() < persons.len() {
        captions.push(format!("person {}", captions.len() + 1));
    }
    captions.truncate(persons.len());
    Ok(Loaded { persons, captions, title, source })
}

pub fn run_render(args: RenderArgs) -> Result<()> {
    let mut m = load_motion(&args.motion)?;
    if m.persons.len() > render::MAX_PERSONS {
        bail!("{}: {} persons; a preview shows at most {}", m.source, m.persons.len(), render::MAX_PERSONS);
    }
    for (k, c) in args.caption.into_iter().enumerate() {
        if k >= m.captions.len() {
            bail!("--caption given {} times but the motion has {} persons", k + 1, m.captions.len());
        }
        m.captions[k] = c;
    }
    let scene = render::Scene { persons: m.persons, captions: m.captions, title: m.title, given: None };
    let strip = args.strip.unwrap_or_else(|| args.out.with_extension("png"));
    render::write_gif(&scene, &args.out)?;
    render::write_filmstrip(&scene, &strip)?;
    println!("wrote {} and {}", args.out.display(), strip.display());
    Ok(())
}

pub fn run_bvh(args: BvhArgs) -> Result<()> {
    let m = load_motion(&args.motion)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    let paths = bvh::write_interaction(&args.out, &m.persons, synth::FPS)?;
    for p in paths {
        println!("wrote {}", p.display());
    }
    Ok(())
}
