//! NTU RGB+D `.skeleton` files (Kinect v2: 25 joints, 30 fps, camera coordinates in metres)
//! and the conversion of a folder of them into an interaction data set.
//!
//! Layout: a frame-count line; per frame a body-count line (0 allowed); per body a line of 10
//! values (bodyID, clippedEdges, handLeftConfidence, handLeftState, handRightConfidence,
//! handRightState, isRestricted, leanX, leanY, trackingState), a joint-count line, then one
//! line of 12 values per joint (x y z, depthX depthY, colorX colorY, orientation w x y z,
//! trackingState).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use glam::DVec3;
use indicatif::{ProgressBar, ProgressStyle};
use sha2::{Digest, Sha256};

use super::bounds;
use super::classes::{class_of_ntu_action, CLASSES};
use super::dataset::{self, Manifest, SampleArrays, SampleEntry, SampleMeta};
use super::normalize;
use super::skeleton::{self, Pose, NUM_JOINTS};

pub const KINECT_JOINTS: usize = 25;
pub const NTU_FPS: f64 = 30.0;
pub const TARGET_FPS: f64 = 20.0;

/// One tracked body: its id (kept as text; it is a 17-digit integer) and joints per frame.
#[derive(Clone, Debug)]
pub struct Body {
    pub id: String,
    pub frames: Vec<Option<[DVec3; KINECT_JOINTS]>>,
}

impl Body {
    pub fn tracked_frames(&self) -> usize {
        self.frames.iter().flatten().count()
    }

    /// Sum over joints of the positional variance across tracked frames.
    pub fn motion(&self) -> f64 {
        let tracked: Vec<&[DVec3; KINECT_JOINTS]> = self.frames.iter().flatten().collect();
        if tracked.len() < 2 {
            return 0.0;
        }
        let n = tracked.len() as f64;
        (0..KINECT_JOINTS)
            .map(|j| {
                let mean = tracked.iter().map(|f| f[j]).sum::<DVec3>() / n;
                tracked.iter().map(|f| (f[j] - mean).length_squared()).sum::<f64>() / n
            })
            .sum()
    }
}

/// A parsed `.skeleton` file: the frame count and every body that appears, in order of first
/// appearance.
#[derive(Clone, Debug)]
pub struct Recording {
    pub frames: usize,
    pub bodies: Vec<Body>,
}

struct Lines<'a> {
    lines: Vec<&'a str>,
    pos: usize,
    name: &'a str,
}

impl<'a> Lines<'a> {
    /// The next line's whitespace-separated fields and its 1-based line number.
    fn fields(&mut self, what: &str) -> Result<(Vec<&'a str>, usize)> {
        let line = self.pos + 1;
        let text = self
            .lines
            .get(self.pos)
            .with_context(|| format!("{}:{line}: file ends where {what} was expected (truncated?)", self.name))?;
        self.pos += 1;
        Ok((text.split_whitespace().collect(), line))
    }

    fn count(&mut self, what: &str) -> Result<(usize, usize)> {
        let (f, line) = self.fields(what)?;
        match f.as_slice() {
            [v] => v.parse().map(|n| (n, line)).with_context(|| format!("{}:{line}: expected {what}, found '{v}'", self.name)),
            _ => bail!("{}:{line}: expected {what} alone on the line, found {} values", self.name, f.len()),
        }
    }
}

/// Parses `.skeleton` text; `name` (usually the path) prefixes error messages.
pub fn parse(text: &str, name: &str) -> Result<Recording> {
    let mut lines = Lines { lines: text.lines().collect(), pos: 0, name };
    let (frames, _) = lines.count("the frame count")?;
    if frames > lines.lines.len() {
        bail!("{name}:1: claims {frames} frames but the file has only {} lines", lines.lines.len());
    }
    let mut bodies: Vec<Body> = Vec::new();
    let mut index: HashMap<String, usize> = HashMap::new();
    for f in 0..frames {
        let (n_bodies, line) = lines.count(&format!("the body count of frame {}", f + 1))?;
        if n_bodies > 8 {
            bail!("{name}:{line}: frame {} claims {n_bodies} bodies (Kinect tracks at most 6)", f + 1);
        }
        for b in 0..n_bodies {
            let (info, line) = lines.fields(&format!("the info line of body {} in frame {}", b + 1, f + 1))?;
            if info.len() != 10 {
                bail!("{name}:{line}: body info line has {} values, expected 10", info.len());
            }
            let id = info[0];
            if id.parse::<u64>().is_err() {
                bail!("{name}:{line}: bodyID '{id}' is not an unsigned integer");
            }
            let (n_joints, line) = lines.count("the joint count")?;
            if n_joints != KINECT_JOINTS {
                bail!("{name}:{line}: body has {n_joints} joints, expected {KINECT_JOINTS}");
            }
            let mut joints = [DVec3::ZERO; KINECT_JOINTS];
            for (j, joint) in joints.iter_mut().enumerate() {
                let (v, line) = lines.fields(&format!("joint {} of body {} in frame {}", j + 1, b + 1, f + 1))?;
                if v.len() != 12 {
                    bail!("{name}:{line}: joint line has {} values, expected 12", v.len());
                }
                let xyz = v[..3]
                    .iter()
                    .map(|s| s.parse::<f64>().ok().filter(|x| x.is_finite()))
                    .collect::<Option<Vec<f64>>>()
                    .with_context(|| format!("{name}:{line}: joint position is not three numbers"))?;
                *joint = DVec3::new(xyz[0], xyz[1], xyz[2]);
            }
            let k = *index.entry(id.to_string()).or_insert_with(|| {
                bodies.push(Body { id: id.to_string(), frames: vec![None; frames] });
                bodies.len() - 1
            });
            bodies[k].frames[f] = Some(joints);
        }
    }
    Ok(Recording { frames, bodies })
}

pub fn read(path: &Path) -> Result<Recording> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    parse(&text, &path.display().to_string())
}

/// The two main bodies: the longest tracked, ties broken by the larger motion; returned in
/// order of first appearance.
pub fn main_bodies<'a>(rec: &'a Recording, name: &str) -> Result<[&'a Body; 2]> {
    let mut ranked: Vec<&Body> = rec.bodies.iter().filter(|b| b.tracked_frames() > 0).collect();
    if ranked.len() < 2 {
        bail!("{name}: {} tracked bodies, a two-person sample needs 2", ranked.len());
    }
    ranked.sort_by(|a, b| b.tracked_frames().cmp(&a.tracked_frames()).then(b.motion().total_cmp(&a.motion())));
    let (a, b) = (ranked[0], ranked[1]);
    let pos = |x: &Body| rec.bodies.iter().position(|y| y.id == x.id).unwrap_or(0);
    Ok(if pos(a) <= pos(b) { [a, b] } else { [b, a] })
}

/// Frames where a body was not tracked are filled by linear interpolation (held at the ends).
pub fn fill_missing(body: &Body) -> Vec<[DVec3; KINECT_JOINTS]> {
    let known: Vec<(usize, [DVec3; KINECT_JOINTS])> =
        body.frames.iter().enumerate().filter_map(|(f, j)| j.map(|j| (f, j))).collect();
    let Some((&first, &last)) = known.first().zip(known.last()) else {
        return vec![[DVec3::ZERO; KINECT_JOINTS]; body.frames.len()];
    };
    (0..body.frames.len())
        .map(|f| match known.iter().position(|&(k, _)| k >= f) {
            None => last.1,
            Some(0) => first.1,
            Some(i) if known[i].0 == f => known[i].1,
            Some(i) => {
                let ((a, ja), (b, jb)) = (known[i - 1], known[i]);
                let t = (f - a) as f64 / (b - a) as f64;
                std::array::from_fn(|j| ja[j].lerp(jb[j], t))
            }
        })
        .collect()
}

/// Where each of the 22 joints sits on the Kinect skeleton: `t` of the way from `a` to `b`.
/// Kinect: 0 SpineBase, 1 SpineMid, 2 Neck, 3 Head, 4-7 left shoulder/elbow/wrist/hand,
/// 8-11 right, 12-15 left hip/knee/ankle/foot, 16-19 right, 20 SpineShoulder.
const KINECT_MAP: [(usize, usize, f64); NUM_JOINTS] = [
    (0, 0, 0.0),
    (12, 12, 0.0),
    (16, 16, 0.0),
    (0, 1, 0.5),
    (13, 13, 0.0),
    (17, 17, 0.0),
    (1, 1, 0.0),
    (14, 14, 0.0),
    (18, 18, 0.0),
    (1, 20, 0.6),
    (15, 15, 0.0),
    (19, 19, 0.0),
    (2, 2, 0.0),
    (20, 4, 0.5),
    (20, 8, 0.5),
    (3, 3, 0.0),
    (4, 4, 0.0),
    (8, 8, 0.0),
    (5, 5, 0.0),
    (9, 9, 0.0),
    (6, 6, 0.0),
    (10, 10, 0.0),
];

pub fn kinect_to_pose(k: &[DVec3; KINECT_JOINTS]) -> Pose {
    std::array::from_fn(|j| {
        let (a, b, t) = KINECT_MAP[j];
        k[a].lerp(k[b], t)
    })
}

/// The two persons of a recording as 22-joint poses at 20 fps, placed on a common floor.
pub fn interaction(rec: &Recording, name: &str) -> Result<[Vec<Pose>; 2]> {
    let bodies = main_bodies(rec, name)?;
    let mut persons = bodies.map(|b| {
        let poses: Vec<Pose> = fill_missing(b).iter().map(kinect_to_pose).collect();
        skeleton::resample(&poses, NTU_FPS, TARGET_FPS)
    });
    if persons[0].len() < 2 {
        bail!("{name}: {} frames at 20 fps, at least 2 are needed", persons[0].len());
    }
    skeleton::place_on_floor(&mut persons);
    bounds::check_joints(&persons, name)?;
    Ok(persons)
}

/// Subject and action numbers from a name like `S001C001P001R001A050`.
pub fn parse_name(stem: &str) -> Option<(u32, u32)> {
    let num = |tag: char| -> Option<u32> {
        let i = stem.find(tag)?;
        stem.get(i + 1..i + 4)?.parse().ok()
    };
    Some((num('P')?, num('A')?))
}

/// NTU RGB+D 120 cross-subject training subjects; the last four serve as validation here.
const TRAIN_SUBJECTS: [u32; 53] = [
    1, 2, 4, 5, 8, 9, 13, 14, 15, 16, 17, 18, 19, 25, 27, 28, 31, 34, 35, 38, 45, 46, 47, 49, 50, 52, 53, 54,
    55, 56, 57, 58, 59, 70, 74, 78, 80, 81, 82, 83, 84, 85, 86, 89, 91, 92, 93, 94, 95, 97, 98, 100, 103,
];
const VAL_SUBJECTS: [u32; 4] = [97, 98, 100, 103];

pub fn split_of_subject(subject: u32) -> &'static str {
    if VAL_SUBJECTS.contains(&subject) {
        "val"
    } else if TRAIN_SUBJECTS.contains(&subject) {
        "train"
    } else {
        "test"
    }
}

/// What a folder conversion did.
#[derive(Debug, Default)]
pub struct Report {
    pub converted: usize,
    /// Files of actions outside the 26 classes.
    pub other_class: usize,
    /// Files whose names do not follow the NTU pattern.
    pub bad_name: usize,
    /// Files that could not be read, with the reason.
    pub failed: Vec<String>,
}

/// Converts every `.skeleton` file of the 26 classes in `src` into a data set in `out`.
pub fn convert_dir(src: &Path, out: &Path, show_progress: bool) -> Result<(Manifest, Report)> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(src)
        .with_context(|| format!("cannot list {}", src.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "skeleton"))
        .collect();
    files.sort();
    if files.is_empty() {
        bail!("{}: no .skeleton files", src.display());
    }
    let bar = if show_progress { ProgressBar::new(files.len() as u64) } else { ProgressBar::hidden() };
    bar.set_style(
        ProgressStyle::with_template("ntu {bar:40} {pos}/{len} files  {elapsed} elapsed, ETA {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut report = Report::default();
    let mut entries: Vec<SampleEntry> = Vec::new();
    let mut hasher = Sha256::new();
    for path in &files {
        bar.inc(1);
        let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("").to_string();
        let Some((subject, action)) = parse_name(&stem) else {
            report.bad_name += 1;
            continue;
        };
        let Some(class) = class_of_ntu_action(action) else {
            report.other_class += 1;
            continue;
        };
        let persons = match read(path).and_then(|r| interaction(&r, &path.display().to_string())) {
            Ok(p) => p,
            Err(e) => {
                report.failed.push(format!("{e:#}"));
                continue;
            }
        };
        let arrays = SampleArrays::from_joints(persons).with_context(|| path.display().to_string())?;
        let info = &CLASSES[class];
        let split = split_of_subject(subject);
        let entry = SampleEntry {
            path: format!("{split}/{stem}"),
            id: stem.clone(),
            split: split.to_string(),
            class_id: class,
            class_name: info.name.to_string(),
            symmetric: info.symmetric,
            sentence_actor: info.active.to_string(),
            sentence_receiver: info.passive.to_string(),
            actor_slot: None,
            annotation_rank: 0,
            performers: [subject, subject],
            frames: arrays.frames(),
        };
        dataset::hash_entry(&mut hasher, &entry);
        let dir = out.join(&entry.path);
        arrays.write(&dir, &mut hasher)?;
        let caption = if info.symmetric { info.active.to_string() } else { format!("{} (role unknown)", info.name) };
        let meta = SampleMeta {
            id: entry.id.clone(),
            class_name: entry.class_name.clone(),
            sentences: [caption.clone(), caption],
            actor_slot: None,
        };
        dataset::write_json(&dir.join("meta.json"), &meta)?;
        entries.push(entry);
        report.converted += 1;
    }
    bar.finish_and_clear();
    if entries.is_empty() {
        bail!("{}: none of {} files gave a sample of the 26 classes", src.display(), files.len());
    }
    // Train first, then val, then test, as in the synthetic set.
    let order = |s: &str| ["train", "val", "test"].iter().position(|x| *x == s).unwrap_or(3);
    entries.sort_by_key(|e| order(&e.split));
    dataset::assign_ranks(&mut entries, 0);
    let manifest = Manifest::new("ntu", None, TARGET_FPS, dataset::hex(&hasher.finalize()), entries);
    dataset::write_json(&out.join("manifest.json"), &manifest)?;
    if manifest.samples.iter().any(|e| e.split == "train") {
        normalize::write(out, &manifest)?;
    }
    Ok((manifest, report))
}
