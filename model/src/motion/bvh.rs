//! BVH motion capture files: a reader (any channel order, Euler angles in degrees), the mapping
//! of CMU's 31-joint skeleton onto the 22 joints, and a writer for a 22-joint person.

use std::path::Path;

use anyhow::{bail, Context, Result};
use glam::{DMat3, DQuat, DVec3, EulerRot};

use super::features::between;
use super::skeleton::{self, Pose, JOINT_NAMES, NUM_JOINTS, PARENTS};

/// CMU's BVH units to metres (the hips then stand about 1 m high).
pub const CMU_SCALE: f64 = 0.056444;

/// The longest frame time (seconds) a BVH file may give.
pub const MAX_FRAME_TIME: f64 = 1.0;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Channel {
    Xposition,
    Yposition,
    Zposition,
    Xrotation,
    Yrotation,
    Zrotation,
}

impl Channel {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "Xposition" => Self::Xposition,
            "Yposition" => Self::Yposition,
            "Zposition" => Self::Zposition,
            "Xrotation" => Self::Xrotation,
            "Yrotation" => Self::Yrotation,
            "Zrotation" => Self::Zrotation,
            _ => return None,
        })
    }

    fn name(self) -> &'static str {
        match self {
            Self::Xposition => "Xposition",
            Self::Yposition => "Yposition",
            Self::Zposition => "Zposition",
            Self::Xrotation => "Xrotation",
            Self::Yrotation => "Yrotation",
            Self::Zrotation => "Zrotation",
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Joint {
    pub name: String,
    pub parent: Option<usize>,
    pub offset: DVec3,
    pub channels: Vec<Channel>,
    pub end_site: Option<DVec3>,
}

/// A parsed BVH file: joints in file order (parents first) and per-frame channel values.
#[derive(Clone, Debug, PartialEq)]
pub struct Bvh {
    pub joints: Vec<Joint>,
    pub frame_time: f64,
    pub frames: Vec<Vec<f64>>,
}

struct Tokens<'a> {
    items: Vec<(&'a str, usize)>,
    pos: usize,
    name: &'a str,
}

impl<'a> Tokens<'a> {
    fn next(&mut self, what: &str) -> Result<(&'a str, usize)> {
        let t = self.items.get(self.pos).copied();
        self.pos += 1;
        t.with_context(|| format!("{}: file ends where {what} was expected", self.name))
    }

    fn expect(&mut self, word: &str) -> Result<usize> {
        let (t, line) = self.next(&format!("'{word}'"))?;
        if t != word {
            bail!("{}:{line}: expected '{word}', found '{t}'", self.name);
        }
        Ok(line)
    }

    fn number(&mut self, what: &str) -> Result<f64> {
        let (t, line) = self.next(what)?;
        t.parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .with_context(|| format!("{}:{line}: expected {what}, found '{t}'", self.name))
    }

    fn vec3(&mut self) -> Result<DVec3> {
        Ok(DVec3::new(self.number("an offset")?, self.number("an offset")?, self.number("an offset")?))
    }
}

fn parse_joint(tok: &mut Tokens, joints: &mut Vec<Joint>, parent: Option<usize>) -> Result<()> {
    let (name, _) = tok.next("a joint name")?;
    tok.expect("{")?;
    tok.expect("OFFSET")?;
    let offset = tok.vec3()?;
    let (word, line) = tok.next("'CHANNELS'")?;
    if word != "CHANNELS" {
        bail!("{}:{line}: expected 'CHANNELS' for joint {name}, found '{word}'", tok.name);
    }
    let n = tok.number("a channel count")?;
    if !(0.0..=6.0).contains(&n) || n.fract() != 0.0 {
        bail!("{}:{line}: joint {name} has {n} channels (0 to 6 allowed)", tok.name);
    }
    let mut channels = Vec::new();
    for _ in 0..n as usize {
        let (c, line) = tok.next("a channel name")?;
        channels.push(
            Channel::parse(c)
                .with_context(|| format!("{}:{line}: unknown channel '{c}'", tok.name))?,
        );
    }
    let index = joints.len();
    joints.push(Joint { name: name.to_string(), parent, offset, channels, end_site: None });
    loop {
        let (word, line) = tok.next("'JOINT', 'End' or '}'")?;
        match word {
            "JOINT" => parse_joint(tok, joints, Some(index))?,
            "End" => {
                tok.expect("Site")?;
                tok.expect("{")?;
                tok.expect("OFFSET")?;
                joints[index].end_site = Some(tok.vec3()?);
                tok.expect("}")?;
            }
            "}" => return Ok(()),
            other => bail!("{}:{line}: expected 'JOINT', 'End' or '}}', found '{other}'", tok.name),
        }
    }
}

/// Parses BVH text; `name` (usually the path) prefixes error messages.
pub fn parse(text: &str, name: &str) -> Result<Bvh> {
    let lines: Vec<&str> = text.lines().collect();
    let motion_line = lines
        .iter()
        .position(|l| l.trim() == "MOTION")
        .with_context(|| format!("{name}: no MOTION section"))?;
    let items = lines[..motion_line]
        .iter()
        .enumerate()
        .flat_map(|(i, l)| l.split_whitespace().map(move |t| (t, i + 1)))
        .collect();
    let mut tok = Tokens { items, pos: 0, name };
    tok.expect("HIERARCHY")?;
    tok.expect("ROOT")?;
    let mut joints = Vec::new();
    parse_joint(&mut tok, &mut joints, None)?;
    if let Some((t, line)) = tok.items.get(tok.pos) {
        bail!("{name}:{line}: unexpected '{t}' after the hierarchy");
    }
    let n_channels: usize = joints.iter().map(|j| j.channels.len()).sum();

    let mut rest = lines.iter().enumerate().skip(motion_line + 1).filter(|(_, l)| !l.trim().is_empty());
    let (i, l) = rest.next().with_context(|| format!("{name}: no 'Frames:' line"))?;
    let n_frames: usize = l
        .trim()
        .strip_prefix("Frames:")
        .and_then(|v| v.trim().parse().ok())
        .with_context(|| format!("{name}:{}: expected 'Frames: N', found '{}'", i + 1, l.trim()))?;
    let (i, l) = rest.next().with_context(|| format!("{name}: no 'Frame Time:' line"))?;
    let frame_time: f64 = l
        .trim()
        .strip_prefix("Frame Time:")
        .and_then(|v| v.trim().parse().ok())
        // Resampling to 20 fps makes up to 20 T frames per frame: a frame time of 1e30 s would
        // never finish. BVH files use 1/120 to 1/20 s.
        .filter(|v: &f64| *v > 0.0 && *v <= MAX_FRAME_TIME)
        .with_context(|| format!("{name}:{}: expected 'Frame Time: T' (0 < T <= {MAX_FRAME_TIME} s), found '{}'", i + 1, l.trim()))?;
    let mut frames = Vec::with_capacity(n_frames.min(lines.len()));
    for (i, l) in rest {
        let values = l
            .split_whitespace()
            .map(|v| v.parse::<f64>().ok().filter(|x| x.is_finite()))
            .collect::<Option<Vec<f64>>>()
            .with_context(|| format!("{name}:{}: motion line has a value that is not a number", i + 1))?;
        if values.len() != n_channels {
            bail!("{name}:{}: motion line has {} values, the hierarchy has {n_channels} channels", i + 1, values.len());
        }
        frames.push(values);
    }
    if frames.len() != n_frames {
        bail!("{name}: header says {n_frames} frames, file has {}", frames.len());
    }
    Ok(Bvh { joints, frame_time, frames })
}

pub fn read(path: &Path) -> Result<Bvh> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    parse(&text, &path.display().to_string())
}

fn axis_rotation(c: Channel, degrees: f64) -> DQuat {
    let a = degrees.to_radians();
    match c {
        Channel::Xrotation => DQuat::from_rotation_x(a),
        Channel::Yrotation => DQuat::from_rotation_y(a),
        Channel::Zrotation => DQuat::from_rotation_z(a),
        _ => DQuat::IDENTITY,
    }
}

impl Bvh {
    pub fn fps(&self) -> f64 {
        1.0 / self.frame_time
    }

    pub fn joint_index(&self, name: &str) -> Option<usize> {
        self.joints.iter().position(|j| j.name == name)
    }

    /// World positions of all joints in one frame. Rotations compose in channel order; position
    /// channels add to the offset.
    pub fn positions(&self, frame: usize) -> Vec<DVec3> {
        let values = &self.frames[frame];
        let mut k = 0;
        let mut rot = Vec::with_capacity(self.joints.len());
        let mut pos = Vec::with_capacity(self.joints.len());
        for j in &self.joints {
            let mut t = j.offset;
            let mut r = DQuat::IDENTITY;
            for &c in &j.channels {
                let v = values[k];
                k += 1;
                match c {
                    Channel::Xposition => t.x += v,
                    Channel::Yposition => t.y += v,
                    Channel::Zposition => t.z += v,
                    _ => r *= axis_rotation(c, v),
                }
            }
            let (p, g) = match j.parent {
                Some(parent) => (pos[parent] + rot[parent] * t, rot[parent] * r),
                None => (t, r),
            };
            pos.push(p);
            rot.push(g);
        }
        pos
    }

    /// Positions of named joints per frame, scaled; errors name a missing joint.
    pub fn named_positions(&self, names: &[&str], scale: f64, name: &str) -> Result<Vec<Vec<DVec3>>> {
        let idx = names
            .iter()
            .map(|n| self.joint_index(n).with_context(|| format!("{name}: BVH has no joint '{n}'")))
            .collect::<Result<Vec<_>>>()?;
        Ok((0..self.frames.len())
            .map(|f| {
                let p = self.positions(f);
                idx.iter().map(|&i| p[i] * scale).collect()
            })
            .collect())
    }
}

/// Where each of the 22 joints sits on CMU's skeleton: a point `t` of the way from joint `a` to
/// joint `b`. CMU's LowerBack, Neck, shoulders and hip joints have zero offsets, so spine1 and
/// the collars are placed half way along real (non-zero) bones instead.
const CMU_MAP: [(&str, &str, f64); NUM_JOINTS] = [
    ("Hips", "Hips", 0.0),
    ("LeftUpLeg", "LeftUpLeg", 0.0),
    ("RightUpLeg", "RightUpLeg", 0.0),
    ("Hips", "Spine", 0.5),
    ("LeftLeg", "LeftLeg", 0.0),
    ("RightLeg", "RightLeg", 0.0),
    ("Spine", "Spine", 0.0),
    ("LeftFoot", "LeftFoot", 0.0),
    ("RightFoot", "RightFoot", 0.0),
    ("Spine1", "Spine1", 0.0),
    ("LeftToeBase", "LeftToeBase", 0.0),
    ("RightToeBase", "RightToeBase", 0.0),
    ("Neck1", "Neck1", 0.0),
    ("Spine1", "LeftArm", 0.5),
    ("Spine1", "RightArm", 0.5),
    ("Head", "Head", 0.0),
    ("LeftArm", "LeftArm", 0.0),
    ("RightArm", "RightArm", 0.0),
    ("LeftForeArm", "LeftForeArm", 0.0),
    ("RightForeArm", "RightForeArm", 0.0),
    ("LeftHand", "LeftHand", 0.0),
    ("RightHand", "RightHand", 0.0),
];

/// Converts a CMU BVH clip to 22-joint poses in metres at the file's own frame rate.
pub fn cmu_to_joints(bvh: &Bvh, name: &str) -> Result<Vec<Pose>> {
    let mut names: Vec<&str> = Vec::new();
    for (a, b, _) in CMU_MAP {
        for n in [a, b] {
            if !names.contains(&n) {
                names.push(n);
            }
        }
    }
    let frames = bvh.named_positions(&names, CMU_SCALE, name)?;
    let at = |n: &str| names.iter().position(|m| *m == n).unwrap_or(0);
    Ok(frames
        .iter()
        .map(|p| {
            let mut pose = [DVec3::ZERO; NUM_JOINTS];
            for (j, (a, b, t)) in CMU_MAP.iter().enumerate() {
                pose[j] = p[at(a)].lerp(p[at(b)], *t);
            }
            pose
        })
        .collect())
}

/// Reads a CMU BVH file as 22-joint poses in metres, resampled to `fps` and placed on the floor.
pub fn load_cmu(path: &Path, fps: f64) -> Result<Vec<Pose>> {
    cmu_clip(&read(path)?, fps, &path.display().to_string())
}

fn cmu_clip(bvh: &Bvh, fps: f64, name: &str) -> Result<Vec<Pose>> {
    let joints = cmu_to_joints(bvh, name)?;
    let mut clips = vec![skeleton::resample(&joints, bvh.fps(), fps)];
    skeleton::place_on_floor(&mut clips);
    Ok(clips.remove(0))
}

/// Reads a duet BVH (one naming the 22 joints, see [`read_person`]) or else a CMU BVH
/// ([`load_cmu`]) as poses at `fps`. The file is parsed once, so its own error is reported.
pub fn load(path: &Path, fps: f64) -> Result<Vec<Pose>> {
    let bvh = read(path)?;
    let name = path.display().to_string();
    if bvh.joint_index(JOINT_NAMES[0]).is_some() {
        Ok(skeleton::resample(&person_poses(&bvh, &name)?, bvh.fps(), fps))
    } else {
        cmu_clip(&bvh, fps, &name).with_context(|| format!("{name}: neither a duet BVH (no joint '{}') nor a CMU BVH", JOINT_NAMES[0]))
    }
}

fn children(j: usize) -> Vec<usize> {
    (1..NUM_JOINTS).filter(|&c| PARENTS[c] == j).collect()
}

/// Direction of bone parent(c) -> c when its parent has no rotation (the written rest pose).
fn rest_dir(c: usize) -> DVec3 {
    match c {
        skeleton::HEAD => DVec3::Y,
        skeleton::L_SHOULDER => DVec3::X,
        skeleton::R_SHOULDER => DVec3::NEG_X,
        _ => skeleton::rest_direction(c),
    }
}

/// Frame of a branching joint (pelvis, spine3): y along its main child, x towards its left child.
fn branch_frame(p: &Pose, j: usize, main: usize, left: usize, right: usize) -> DQuat {
    let y = (p[main] - p[j]).try_normalize().unwrap_or(DVec3::Y);
    let lateral = p[left] - p[right];
    let x = (lateral - y * lateral.dot(y)).try_normalize().unwrap_or(y.any_orthonormal_vector());
    DQuat::from_mat3(&DMat3::from_cols(x, y, x.cross(y))).normalize()
}

/// Global joint rotations that point every bone of `p` along its rest direction's image.
fn global_rotations(p: &Pose, offsets: Option<&[DVec3; NUM_JOINTS]>) -> [DQuat; NUM_JOINTS] {
    let mut g = [DQuat::IDENTITY; NUM_JOINTS];
    for j in 0..NUM_JOINTS {
        let parent_rot = if j == 0 { DQuat::IDENTITY } else { g[PARENTS[j]] };
        let kids = children(j);
        g[j] = match j {
            0 => branch_frame(p, 0, 3, skeleton::L_HIP, skeleton::R_HIP),
            skeleton::SPINE3 => branch_frame(p, j, skeleton::NECK, 13, 14),
            _ if kids.is_empty() => parent_rot,
            _ => {
                let c = kids[0];
                let rest = offsets.map_or(rest_dir(c), |o| o[c].normalize_or_zero());
                match (p[c] - p[j]).try_normalize() {
                    Some(dir) => between(parent_rot * rest, dir) * parent_rot,
                    None => parent_rot,
                }
            }
        };
    }
    g
}

/// The clip refitted to one rigid skeleton, the model [`person_to_bvh`] writes: every chain bone
/// keeps its median length over the clip and points from the fitted parent towards the raw
/// joint; the children of the two branching joints (pelvis: hips and spine1; spine3: neck and
/// collars) sit at their mean offsets in the joint's frame. Generated positions drift in bone
/// length; the fit is what joints.npy and the BVH files share.
pub fn rigid_fit(raw: &[Pose]) -> Vec<Pose> {
    if raw.is_empty() {
        return Vec::new();
    }
    let branches = [(0, 3, skeleton::L_HIP, skeleton::R_HIP), (skeleton::SPINE3, skeleton::NECK, 13, 14)];
    let frame_of = |p: &Pose, j: usize| branches.iter().find(|b| b.0 == j).map(|&(j, main, l, r)| branch_frame(p, j, main, l, r));
    let n = raw.len() as f64;
    let mut offsets = [DVec3::ZERO; NUM_JOINTS];
    let mut lengths = [0.0; NUM_JOINTS];
    for c in 1..NUM_JOINTS {
        let j = PARENTS[c];
        if frame_of(&raw[0], j).is_some() {
            offsets[c] = raw.iter().map(|p| frame_of(p, j).unwrap().inverse() * (p[c] - p[j])).sum::<DVec3>() / n;
        } else {
            let mut l: Vec<f64> = raw.iter().map(|p| (p[c] - p[j]).length()).collect();
            l.sort_by(f64::total_cmp);
            lengths[c] = l[l.len() / 2];
        }
    }
    raw.iter()
        .map(|p| {
            let mut f = *p;
            for c in 1..NUM_JOINTS {
                let j = PARENTS[c];
                f[c] = match frame_of(p, j) {
                    // The frame from the fitted joint, so that the fit is rigid around it.
                    Some(_) => {
                        let mut q = *p;
                        q[j] = f[j];
                        f[j] + frame_of(&q, j).unwrap() * offsets[c]
                    }
                    None => f[j] + (p[c] - f[j]).try_normalize().unwrap_or(rest_dir(c)) * lengths[c],
                };
            }
            f
        })
        .collect()
}

/// Builds a BVH for one person: the 22-joint chain, offsets from the clip's mean bone geometry,
/// root position channels plus ZXY rotations on every joint. For a rigid skeleton (constant
/// bone lengths and a rigid pelvis and chest) it reproduces the joint positions exactly.
pub fn person_to_bvh(joints: &[Pose], fps: f64) -> Bvh {
    let globals: Vec<[DQuat; NUM_JOINTS]> = joints.iter().map(|p| global_rotations(p, None)).collect();
    let mut offsets = [DVec3::ZERO; NUM_JOINTS];
    for c in 1..NUM_JOINTS {
        let j = PARENTS[c];
        let n = joints.len().max(1) as f64;
        if children(j).len() > 1 {
            let sum: DVec3 = joints.iter().zip(&globals).map(|(p, g)| g[j].inverse() * (p[c] - p[j])).sum();
            offsets[c] = sum / n;
        } else {
            let len: f64 = joints.iter().map(|p| (p[c] - p[j]).length()).sum::<f64>() / n;
            offsets[c] = rest_dir(c) * len;
        }
    }
    let mut out_joints = Vec::with_capacity(NUM_JOINTS);
    let mut order = Vec::with_capacity(NUM_JOINTS);
    fn visit(j: usize, order: &mut Vec<usize>) {
        order.push(j);
        for c in children(j) {
            visit(c, order);
        }
    }
    visit(0, &mut order);
    for &j in &order {
        let rot = vec![Channel::Zrotation, Channel::Xrotation, Channel::Yrotation];
        let channels = if j == 0 {
            [vec![Channel::Xposition, Channel::Yposition, Channel::Zposition], rot].concat()
        } else {
            rot
        };
        let end_site = children(j).is_empty().then(|| {
            if j == skeleton::HEAD {
                DVec3::new(0.0, 0.1, 0.0)
            } else {
                rest_dir(j) * 0.05
            }
        });
        out_joints.push(Joint {
            name: JOINT_NAMES[j].to_string(),
            parent: (j != 0).then(|| order.iter().position(|&o| o == PARENTS[j]).unwrap_or(0)),
            offset: if j == 0 { DVec3::ZERO } else { offsets[j] },
            channels,
            end_site,
        });
    }
    let frames = joints
        .iter()
        .map(|p| {
            let g = global_rotations(p, Some(&offsets));
            let mut values = vec![p[0].x, p[0].y, p[0].z];
            for &j in &order {
                let local = if j == 0 { g[0] } else { g[PARENTS[j]].inverse() * g[j] };
                let (z, x, y) = local.to_euler(EulerRot::ZXY);
                values.extend_from_slice(&[z.to_degrees(), x.to_degrees(), y.to_degrees()]);
            }
            values
        })
        .collect();
    Bvh { joints: out_joints, frame_time: 1.0 / fps, frames }
}

/// BVH text of a parsed or built file.
pub fn to_string(bvh: &Bvh) -> String {
    fn vec(v: DVec3) -> String {
        format!("{:.6} {:.6} {:.6}", v.x, v.y, v.z)
    }
    fn joint(bvh: &Bvh, j: usize, depth: usize, out: &mut String) {
        let pad = "\t".repeat(depth);
        let jt = &bvh.joints[j];
        let kind = if jt.parent.is_none() { "ROOT" } else { "JOINT" };
        out.push_str(&format!("{pad}{kind} {}\n{pad}{{\n", jt.name));
        out.push_str(&format!("{pad}\tOFFSET {}\n", vec(jt.offset)));
        let ch: Vec<&str> = jt.channels.iter().map(|c| c.name()).collect();
        out.push_str(&format!("{pad}\tCHANNELS {} {}\n", ch.len(), ch.join(" ")));
        for (c, _) in bvh.joints.iter().enumerate().filter(|(_, c)| c.parent == Some(j)) {
            joint(bvh, c, depth + 1, out);
        }
        if let Some(e) = jt.end_site {
            out.push_str(&format!("{pad}\tEnd Site\n{pad}\t{{\n{pad}\t\tOFFSET {}\n{pad}\t}}\n", vec(e)));
        }
        out.push_str(&format!("{pad}}}\n"));
    }
    let mut out = String::from("HIERARCHY\n");
    joint(bvh, 0, 0, &mut out);
    out.push_str(&format!("MOTION\nFrames: {}\nFrame Time: {:.7}\n", bvh.frames.len(), bvh.frame_time));
    for f in &bvh.frames {
        let line: Vec<String> = f.iter().map(|v| format!("{v:.6}")).collect();
        out.push_str(&line.join(" "));
        out.push('\n');
    }
    out
}

/// One person as the text of a BVH file (metres, y up).
pub fn person_text(joints: &[Pose], fps: f64) -> String {
    to_string(&person_to_bvh(joints, fps))
}

/// Writes one person as BVH (metres, y up).
pub fn write_person(path: &Path, joints: &[Pose], fps: f64) -> Result<()> {
    std::fs::write(path, person_text(joints, fps))
        .with_context(|| format!("cannot write {}", path.display()))
}

/// Reads a BVH written by [`write_person`] (or any BVH naming the 22 joints) back as poses.
pub fn read_person(path: &Path) -> Result<(Vec<Pose>, f64)> {
    let bvh = read(path)?;
    Ok((person_poses(&bvh, &path.display().to_string())?, bvh.fps()))
}

fn person_poses(bvh: &Bvh, name: &str) -> Result<Vec<Pose>> {
    let frames = bvh.named_positions(&JOINT_NAMES, 1.0, name)?;
    Ok(frames
        .iter()
        .map(|f| {
            let mut p = [DVec3::ZERO; NUM_JOINTS];
            p.copy_from_slice(f);
            p
        })
        .collect())
}

/// Writes `person1.bvh`, `person2.bvh`, ... into `dir`. Root positions are world positions,
/// so the files share one world frame and open side by side in a BVH viewer.
pub fn write_interaction(dir: &Path, persons: &[Vec<Pose>], fps: f64) -> Result<Vec<std::path::PathBuf>> {
    persons
        .iter()
        .enumerate()
        .map(|(k, p)| {
            let path = dir.join(format!("person{}.bvh", k + 1));
            write_person(&path, p, fps)?;
            Ok(path)
        })
        .collect()
}
