//! Joint positions <-> HumanML3D's 263-d per-frame features plus duet's 4-d initial state.
//!
//! T input frames give F = T - 1 feature frames. Per frame t (0-based, describing input frame t
//! and the step t -> t+1):
//! - `[0]` root yaw velocity: `asin(q.y)` of `q = r[t+1] * r[t]^-1`, where `r[t]` is the rotation
//!   that turns the person's heading onto +z (so it holds half the yaw step, sign as HumanML3D);
//! - `[1..3]` root x/z velocity `r[t+1] * (root[t+1] - root[t])`;
//! - `[3]` root height;
//! - `[4..67]` joints 1..21 relative to the root in x/z, rotated by `r[t]` (height kept);
//! - `[67..193]` joints 1..21 as 6-d rotations (first two matrix columns): the rotation of the
//!   bone ending at the joint relative to its parent bone, from IK against [`REST_DIRECTIONS`];
//! - `[193..259]` all 22 joints' velocities `r[t] * (p[t+1] - p[t])`;
//! - `[259..263]` foot contacts of joints 7, 10 (left) and 8, 11 (right): squared step < 0.002 m².
//!
//! The heading comes from the hips and shoulders and is smoothed with a Gaussian of sigma 20
//! frames, as in HumanML3D. Differences from the HumanML3D reference code, all deliberate: the
//! hip and shoulder "across" vectors are both taken right-minus-left (the reference mixes signs in
//! its IK), the IK works in the heading frame with each arm chain continuing from spine3's bone
//! (the reference restarts arm chains at the root), a yaw step across +-180 degrees keeps its sign,
//! and motions are not retargeted to one standard skeleton (body size is information here).
//!
//! The initial state is `[x, z, cos θ, sin θ]`: the root's x/z at input frame 0 and the heading
//! θ, the yaw that turns +z onto the person's facing direction, as its cosine and sine (continuous
//! everywhere, where the quaternion's (w, y) that the paper stores jump at ±180°). Features are
//! invariant to where a person stands and faces; the state places the person back, so the two
//! persons of an interaction keep their relative placement.

use anyhow::{bail, Result};
use glam::{DMat3, DQuat, DVec3};

use super::skeleton::{
    rest_direction, Pose, FOOT_LEFT, FOOT_RIGHT, L_HIP, L_SHOULDER, NUM_JOINTS, PARENTS, R_HIP,
    R_SHOULDER,
};

pub const FEATURE_DIM: usize = 263;
pub const STATE_DIM: usize = 4;
pub const FOOT_CONTACT_THRESHOLD: f64 = 0.002;
const HEADING_SMOOTH_SIGMA: f64 = 20.0;

pub type FeatureFrame = [f32; FEATURE_DIM];

/// One person's motion in the model's representation.
#[derive(Clone, Debug, PartialEq)]
pub struct PersonFeatures {
    pub features: Vec<FeatureFrame>,
    pub state: [f32; STATE_DIM],
}

/// Unit vectors in the heading (facing) direction per frame, smoothed over time.
fn headings(joints: &[Pose]) -> Vec<DVec3> {
    let mut raw: Vec<Option<DVec3>> = joints
        .iter()
        .map(|p| {
            let across = (p[R_HIP] - p[L_HIP]) + (p[R_SHOULDER] - p[L_SHOULDER]);
            DVec3::Y.cross(across).try_normalize()
        })
        .collect();
    // A frame with no usable across vector (lying exactly sideways) borrows its neighbour's.
    let first = raw.iter().flatten().next().copied().unwrap_or(DVec3::Z);
    let mut last = first;
    for h in raw.iter_mut() {
        match h {
            Some(v) => last = *v,
            None => *h = Some(last),
        }
    }
    let raw: Vec<DVec3> = raw.into_iter().flatten().collect();
    // scipy.ndimage.gaussian_filter1d(sigma=20, mode='nearest'), truncate 4.
    let radius = (4.0 * HEADING_SMOOTH_SIGMA + 0.5) as i64;
    let weights: Vec<f64> = (-radius..=radius)
        .map(|k| (-(k * k) as f64 / (2.0 * HEADING_SMOOTH_SIGMA * HEADING_SMOOTH_SIGMA)).exp())
        .collect();
    let n = raw.len() as i64;
    (0..n)
        .map(|t| {
            let mut acc = DVec3::ZERO;
            for (w, k) in weights.iter().zip(-radius..=radius) {
                acc += *w * raw[(t + k).clamp(0, n - 1) as usize];
            }
            acc.try_normalize().unwrap_or(raw[t as usize])
        })
        .collect()
}

/// Shortest rotation taking unit vector `u` onto unit vector `v` (a half turn about some axis
/// perpendicular to `u` when they are opposite).
pub fn between(u: DVec3, v: DVec3) -> DQuat {
    let d = u.dot(v);
    if d < -1.0 + 1e-12 {
        return DQuat::from_axis_angle(u.any_orthonormal_vector(), std::f64::consts::PI);
    }
    let c = u.cross(v);
    DQuat::from_xyzw(c.x, c.y, c.z, 1.0 + d).normalize()
}

fn yaw_quat(yaw: f64) -> DQuat {
    DQuat::from_rotation_y(yaw)
}

/// Computes features and initial state of one person (at least 2 frames, all finite).
pub fn encode(joints: &[Pose]) -> Result<PersonFeatures> {
    if joints.len() < 2 {
        bail!("a motion needs at least 2 frames to give features, got {}", joints.len());
    }
    if let Some(t) = joints.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
        bail!("joint positions of frame {t} are not finite");
    }
    let t_len = joints.len();
    // yaw[t]: facing direction = Ry(yaw) * +z; r[t] = Ry(-yaw).
    let yaw: Vec<f64> = headings(joints).iter().map(|h| h.x.atan2(h.z)).collect();
    let r: Vec<DQuat> = yaw.iter().map(|&a| yaw_quat(-a)).collect();

    let mut out = Vec::with_capacity(t_len - 1);
    for t in 0..t_len - 1 {
        let p = &joints[t];
        let next = &joints[t + 1];
        let mut f = [0f32; FEATURE_DIM];
        let mut step = r[t + 1] * r[t].inverse();
        if step.w < 0.0 {
            step = -step;
        }
        f[0] = step.y.asin() as f32;
        let v = r[t + 1] * (next[0] - p[0]);
        f[1] = v.x as f32;
        f[2] = v.z as f32;
        f[3] = p[0].y as f32;
        let root_xz = DVec3::new(p[0].x, 0.0, p[0].z);
        for j in 1..NUM_JOINTS {
            let q = r[t] * (p[j] - root_xz);
            f[4 + 3 * (j - 1)..7 + 3 * (j - 1)].copy_from_slice(&[q.x as f32, q.y as f32, q.z as f32]);
        }
        // IK in the heading frame: global[j] is the rotation of the bone parent(j) -> j.
        let mut global = [DQuat::IDENTITY; NUM_JOINTS];
        for j in 1..NUM_JOINTS {
            let rest = rest_direction(j);
            global[j] = match (r[t] * (p[j] - p[PARENTS[j]])).try_normalize() {
                Some(dir) => between(rest, dir),
                None => global[PARENTS[j]],
            };
            let local = global[PARENTS[j]].inverse() * global[j];
            let m = DMat3::from_quat(local);
            let six = [m.x_axis.x, m.x_axis.y, m.x_axis.z, m.y_axis.x, m.y_axis.y, m.y_axis.z];
            for (k, s) in six.iter().enumerate() {
                f[67 + 6 * (j - 1) + k] = *s as f32;
            }
        }
        for j in 0..NUM_JOINTS {
            let lv = r[t] * (next[j] - p[j]);
            f[193 + 3 * j..196 + 3 * j].copy_from_slice(&[lv.x as f32, lv.y as f32, lv.z as f32]);
        }
        for (k, j) in FOOT_LEFT.iter().chain(FOOT_RIGHT.iter()).enumerate() {
            let contact = (next[*j] - p[*j]).length_squared() < FOOT_CONTACT_THRESHOLD;
            f[259 + k] = if contact { 1.0 } else { 0.0 };
        }
        out.push(f);
    }
    let state = [joints[0][0].x as f32, joints[0][0].z as f32, yaw[0].cos() as f32, yaw[0].sin() as f32];
    Ok(PersonFeatures { features: out, state })
}

/// The heading (yaw about +y, 0 facing +z) that an initial state stores; a generated (cos, sin)
/// pair need not have unit length, only its direction counts.
pub fn state_yaw(state: &[f32; STATE_DIM]) -> f64 {
    (state[3] as f64).atan2(state[2] as f64)
}

/// The two initial states in the pair's own frame: the midpoint of the two roots at the origin
/// and the line from person 1 to person 2 along +x (when the two roots coincide, person 1's
/// heading along +x). The model learns placement in this frame rather than in the data's world
/// frame, where each person's position also carries where the pair happened to stand: there,
/// generated pairs stood 0.25 m too close (README, "Motion quality"). Features do not depend on
/// the frame, so this moves the whole pair rigidly.
pub fn pair_frame(states: &[[f32; STATE_DIM]; 2]) -> [[f32; STATE_DIM]; 2] {
    let root = |s: &[f32; STATE_DIM]| (s[0] as f64, s[1] as f64);
    let ((x1, z1), (x2, z2)) = (root(&states[0]), root(&states[1]));
    let (mx, mz, ux, uz) = (0.5 * (x1 + x2), 0.5 * (z1 + z2), x2 - x1, z2 - z1);
    let axis_yaw = if ux.hypot(uz) > 1e-6 { ux.atan2(uz) } else { state_yaw(&states[0]) };
    // Turning by `turn` takes a direction of yaw φ to yaw φ + turn; +x has yaw π/2.
    let turn = std::f64::consts::FRAC_PI_2 - axis_yaw;
    let (c, s) = (turn.cos(), turn.sin());
    states.map(|st| {
        let (x, z) = (st[0] as f64 - mx, st[1] as f64 - mz);
        let yaw = state_yaw(&st) + turn;
        [(x * c + z * s) as f32, (z * c - x * s) as f32, yaw.cos() as f32, yaw.sin() as f32]
    })
}

/// The pair moved rigidly (turned about the vertical and shifted on the floor) so that person
/// `k`'s initial state becomes `target`'s position and heading: how a completion generated in
/// the pair's frame goes back to where the given person's clip stands.
pub fn place_pair(states: &[[f32; STATE_DIM]; 2], k: usize, target: &[f32; STATE_DIM]) -> [[f32; STATE_DIM]; 2] {
    let from = states[k];
    // Turning by `turn` takes yaw φ to φ + turn, and (x, z) to (x c + z s, z c − x s).
    let turn = state_yaw(target) - state_yaw(&from);
    let (c, s) = (turn.cos(), turn.sin());
    let mut out = states.map(|st| {
        let (x, z) = (st[0] as f64 - from[0] as f64, st[1] as f64 - from[1] as f64);
        let yaw = state_yaw(&st) + turn;
        [(x * c + z * s + target[0] as f64) as f32, (z * c - x * s + target[1] as f64) as f32, yaw.cos() as f32, yaw.sin() as f32]
    });
    out[k] = *target;
    out
}

/// The root's ground position (x, 0, z) and heading yaw at each of the F input frames that F
/// feature frames describe, integrated from the initial state.
pub fn root_track(features: &[FeatureFrame], state: &[f32; STATE_DIM]) -> Vec<(DVec3, f64)> {
    let mut yaw = state_yaw(state);
    let mut root = DVec3::new(state[0] as f64, 0.0, state[1] as f64);
    let mut out = Vec::with_capacity(features.len());
    for t in 0..features.len() {
        if t > 0 {
            // r[t] = r[t-1] * Ry(-2 * step): the heading turns by -2 * f[0] per frame.
            let prev = &features[t - 1];
            yaw -= 2.0 * prev[0] as f64;
            root += yaw_quat(yaw) * DVec3::new(prev[1] as f64, 0.0, prev[2] as f64);
        }
        out.push((root, yaw));
    }
    out
}

/// Reconstructs the F + 1 input frames from F feature frames and the initial state: yaw and root
/// velocity are integrated, root-relative positions added, and the last frame follows from the
/// last frame's local velocities. An empty feature list gives no frames.
pub fn decode(features: &[FeatureFrame], state: &[f32; STATE_DIM]) -> Vec<Pose> {
    let n = features.len();
    if n == 0 {
        return Vec::new();
    }
    let mut out = Vec::with_capacity(n + 1);
    let mut heading = yaw_quat(state_yaw(state));
    for (f, (root_xz, yaw)) in features.iter().zip(root_track(features, state)) {
        heading = yaw_quat(yaw);
        let mut pose = [DVec3::ZERO; NUM_JOINTS];
        pose[0] = DVec3::new(root_xz.x, f[3] as f64, root_xz.z);
        for (j, p) in pose.iter_mut().enumerate().skip(1) {
            let o = 4 + 3 * (j - 1);
            let q = DVec3::new(f[o] as f64, f[o + 1] as f64, f[o + 2] as f64);
            *p = heading * q + root_xz;
        }
        out.push(pose);
    }
    let last_f = &features[n - 1];
    let mut last = out[n - 1];
    for (j, p) in last.iter_mut().enumerate() {
        let o = 193 + 3 * j;
        let lv = DVec3::new(last_f[o] as f64, last_f[o + 1] as f64, last_f[o + 2] as f64);
        *p += heading * lv;
    }
    out.push(last);
    out
}
