//! The 22-joint kinematic chain (SMPL order, as HumanML3D uses it) and small helpers on poses.
//!
//! Coordinates: metres, y up, floor at y = 0. A person in the rest pose faces +z with the left
//! side towards +x.

use glam::DVec3;

pub const NUM_JOINTS: usize = 22;

/// Joint positions of one frame.
pub type Pose = [DVec3; NUM_JOINTS];

pub const JOINT_NAMES: [&str; NUM_JOINTS] = [
    "pelvis", "l_hip", "r_hip", "spine1", "l_knee", "r_knee", "spine2", "l_ankle", "r_ankle",
    "spine3", "l_foot", "r_foot", "neck", "l_collar", "r_collar", "head", "l_shoulder",
    "r_shoulder", "l_elbow", "r_elbow", "l_wrist", "r_wrist",
];

/// Parent of each joint; the root's entry is unused. Parents always precede their children.
pub const PARENTS: [usize; NUM_JOINTS] =
    [0, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19];

pub const ROOT: usize = 0;
pub const L_HIP: usize = 1;
pub const R_HIP: usize = 2;
pub const L_ANKLE: usize = 7;
pub const R_ANKLE: usize = 8;
pub const SPINE3: usize = 9;
pub const L_FOOT: usize = 10;
pub const R_FOOT: usize = 11;
pub const NECK: usize = 12;
pub const HEAD: usize = 15;
pub const L_SHOULDER: usize = 16;
pub const R_SHOULDER: usize = 17;
pub const L_ELBOW: usize = 18;
pub const R_ELBOW: usize = 19;
pub const L_WRIST: usize = 20;
pub const R_WRIST: usize = 21;

/// Foot joints used for contact labels, as in HumanML3D: (ankle, foot) per side.
pub const FOOT_LEFT: [usize; 2] = [L_ANKLE, L_FOOT];
pub const FOOT_RIGHT: [usize; 2] = [R_ANKLE, R_FOOT];

/// HumanML3D's rest directions (`t2m_raw_offsets`): the direction of the bone from a joint's
/// parent to the joint in the rest pose. The IK rotations are measured against these.
pub const REST_DIRECTIONS: [[f64; 3]; NUM_JOINTS] = [
    [0.0, 0.0, 0.0],
    [1.0, 0.0, 0.0],
    [-1.0, 0.0, 0.0],
    [0.0, 1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, 1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, 1.0, 0.0],
    [0.0, 0.0, 1.0],
    [0.0, 0.0, 1.0],
    [0.0, 1.0, 0.0],
    [1.0, 0.0, 0.0],
    [-1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0],
    [0.0, -1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, -1.0, 0.0],
];

pub fn rest_direction(joint: usize) -> DVec3 {
    DVec3::from_array(REST_DIRECTIONS[joint])
}

/// Lengths of the 21 bones (joint j's entry is the bone parent(j) -> j; entry 0 is 0).
pub fn bone_lengths(pose: &Pose) -> [f64; NUM_JOINTS] {
    let mut out = [0.0; NUM_JOINTS];
    for j in 1..NUM_JOINTS {
        out[j] = (pose[j] - pose[PARENTS[j]]).length();
    }
    out
}

/// Resamples a clip by linear interpolation from `src_fps` to `dst_fps`, keeping the first frame.
pub fn resample(frames: &[Pose], src_fps: f64, dst_fps: f64) -> Vec<Pose> {
    if frames.len() < 2 || (src_fps - dst_fps).abs() < 1e-9 {
        return frames.to_vec();
    }
    let duration = (frames.len() - 1) as f64 / src_fps;
    let count = (duration * dst_fps + 1e-9).floor() as usize + 1;
    (0..count)
        .map(|k| {
            let t = k as f64 * src_fps / dst_fps;
            let i = (t.floor() as usize).min(frames.len() - 2);
            let a = t - i as f64;
            let mut pose = frames[i];
            for (j, p) in pose.iter_mut().enumerate() {
                *p = frames[i][j].lerp(frames[i + 1][j], a);
            }
            pose
        })
        .collect()
}

/// Lowest joint height over all frames of all given clips (the floor HumanML3D assumes).
pub fn lowest_point(clips: &[&[Pose]]) -> f64 {
    clips
        .iter()
        .flat_map(|c| c.iter())
        .flat_map(|p| p.iter())
        .map(|v| v.y)
        .fold(f64::INFINITY, f64::min)
}

/// Shifts all clips vertically so that their lowest joint lies on the floor (y = 0). Persons of
/// one interaction are shifted together so that they keep sharing a world frame.
pub fn place_on_floor(clips: &mut [Vec<Pose>]) {
    let refs: Vec<&[Pose]> = clips.iter().map(|c| c.as_slice()).collect();
    let floor = lowest_point(&refs);
    if !floor.is_finite() {
        return;
    }
    for clip in clips.iter_mut() {
        for pose in clip.iter_mut() {
            for p in pose.iter_mut() {
                p.y -= floor;
            }
        }
    }
}
