//! A 22-joint body driven by a few posture parameters, with two-bone IK for hands and feet.
//! Forward kinematics keeps every bone at its rest length, so synthetic motion has exactly
//! constant bone lengths.

use glam::{DQuat, DVec3};

use crate::motion::features::between;
use crate::motion::skeleton::{Pose, NUM_JOINTS, PARENTS};

/// Rest offsets (metres, facing +z, left = +x, arms hanging) of an average adult.
const REST_OFFSETS: [[f64; 3]; NUM_JOINTS] = [
    [0.0, 0.0, 0.0],
    [0.075, -0.085, 0.0],
    [-0.075, -0.085, 0.0],
    [0.0, 0.11, -0.01],
    [0.0, -0.38, 0.0],
    [0.0, -0.38, 0.0],
    [0.0, 0.13, 0.0],
    [0.0, -0.40, -0.02],
    [0.0, -0.40, -0.02],
    [0.0, 0.06, 0.02],
    [0.0, -0.06, 0.13],
    [0.0, -0.06, 0.13],
    [0.0, 0.21, -0.02],
    [0.07, 0.12, -0.01],
    [-0.07, 0.12, -0.01],
    [0.0, 0.10, 0.04],
    [0.11, 0.03, -0.01],
    [-0.11, 0.03, -0.01],
    [0.0, -0.27, 0.0],
    [0.0, -0.27, 0.0],
    [0.0, -0.25, 0.0],
    [0.0, -0.25, 0.0],
];

/// How far below a joint the body surface reaches (feet: sole; others: flesh), for the floor.
fn clearance(j: usize) -> f64 {
    match j {
        7 | 8 => 0.08,
        10 | 11 => 0.02,
        15 => 0.10,
        _ => 0.06,
    }
}

#[derive(Clone, Debug)]
pub struct Body {
    pub offsets: [DVec3; NUM_JOINTS],
}

impl Body {
    pub fn new(scale: f64, arm_ratio: f64) -> Self {
        let mut offsets = [DVec3::ZERO; NUM_JOINTS];
        for (j, o) in offsets.iter_mut().enumerate() {
            let limb = if (16..NUM_JOINTS).contains(&j) { arm_ratio } else { 1.0 };
            *o = DVec3::from_array(REST_OFFSETS[j]) * scale * limb;
        }
        Self { offsets }
    }
}

/// One arm or leg: relaxed angles, and an optional end-effector target blended in by `reach`.
#[derive(Clone, Copy, Debug, Default)]
pub struct Limb {
    /// Forward swing (radians) of the upper limb.
    pub swing: f64,
    /// Sideways spread (radians, away from the body).
    pub spread: f64,
    /// Elbow or knee bend (radians).
    pub bend: f64,
    /// World position the wrist or ankle reaches for.
    pub target: DVec3,
    /// 0 = relaxed pose, 1 = exactly at the target (when reachable).
    pub reach: f64,
}

/// Posture of one frame. Angles in radians; the root's height follows from the floor.
#[derive(Clone, Copy, Debug, Default)]
pub struct PoseSpec {
    pub x: f64,
    pub z: f64,
    /// Facing direction (sin h, 0, cos h).
    pub heading: f64,
    /// Whole-body forward tilt about the pelvis (negative: falling backwards).
    pub tilt: f64,
    pub lean: f64,
    pub side: f64,
    pub twist: f64,
    pub head_pitch: f64,
    pub head_yaw: f64,
    pub head_roll: f64,
    /// 0 = standing, 1 = deep squat.
    pub crouch: f64,
    pub gait_phase: f64,
    pub gait_amp: f64,
    /// Direction of travel relative to the facing direction.
    pub gait_dir: f64,
    pub arms: [Limb; 2],
    pub legs: [Limb; 2],
}

impl PoseSpec {
    pub fn forward(&self) -> DVec3 {
        DVec3::new(self.heading.sin(), 0.0, self.heading.cos())
    }

    /// The person's left (+x when facing +z).
    pub fn left(&self) -> DVec3 {
        DVec3::new(self.heading.cos(), 0.0, -self.heading.sin())
    }

    pub fn ground(&self) -> DVec3 {
        DVec3::new(self.x, 0.0, self.z)
    }
}

/// Elbow (or knee) position for a two-bone chain from `a` towards `target`, bending towards `pole`.
fn two_bone(a: DVec3, target: DVec3, l1: f64, l2: f64, pole: DVec3) -> (DVec3, DVec3) {
    let to = target - a;
    let dir = to.try_normalize().unwrap_or(DVec3::NEG_Y);
    let d = to.length().clamp((l1 - l2).abs() + 1e-4, l1 + l2 - 1e-4);
    let along = (l1 * l1 - l2 * l2 + d * d) / (2.0 * d);
    let h = (l1 * l1 - along * along).max(0.0).sqrt();
    let side = (pole - dir * pole.dot(dir)).try_normalize().unwrap_or(dir.any_orthonormal_vector());
    let mid = a + dir * along + side * h;
    (mid, a + dir * d)
}

fn floor_of(p: &Pose) -> f64 {
    (0..NUM_JOINTS).map(|j| p[j].y - clearance(j)).fold(f64::INFINITY, f64::min)
}

/// Forward kinematics of a posture: joint positions with the body resting on the floor. The
/// root height comes from the relaxed pose; hand and foot targets are then reached in the world
/// frame, and the body is lifted if a limb would go below the floor.
pub fn pose(body: &Body, s: &PoseSpec) -> Pose {
    let relaxed = fk(body, s, DVec3::ZERO, false);
    let root = DVec3::new(s.x, -floor_of(&relaxed), s.z);
    let mut p = fk(body, s, root, true);
    let lift = (-floor_of(&p)).max(0.0);
    for v in p.iter_mut() {
        v.y += lift;
    }
    p
}

fn fk(body: &Body, s: &PoseSpec, root: DVec3, with_ik: bool) -> Pose {
    let o = &body.offsets;
    let mut local = [DQuat::IDENTITY; NUM_JOINTS];
    local[0] = DQuat::from_rotation_y(s.heading) * DQuat::from_rotation_x(s.tilt);
    let crouch = s.crouch.clamp(0.0, 1.0);
    let spine = DQuat::from_rotation_y(s.twist / 3.0)
        * DQuat::from_rotation_x((s.lean + 0.35 * crouch) / 3.0)
        * DQuat::from_rotation_z(-s.side / 3.0);
    for j in [3, 6, 9] {
        local[j] = spine;
    }
    local[12] = DQuat::from_rotation_y(s.head_yaw)
        * DQuat::from_rotation_x(s.head_pitch)
        * DQuat::from_rotation_z(-s.head_roll);
    // Legs swing along the direction of travel; the knee bends; feet stay level with the pelvis.
    let travel = DVec3::new(s.gait_dir.sin(), 0.0, s.gait_dir.cos());
    let swing_axis = DVec3::NEG_Y.cross(travel).normalize_or(DVec3::NEG_X);
    let foot_level = DQuat::from_rotation_x(0.9 * crouch);
    for (side, (hip, knee, ankle)) in [(1usize, 4usize, 7usize), (2, 5, 8)].into_iter().enumerate() {
        let phase = s.gait_phase + if side == 0 { 0.0 } else { std::f64::consts::PI };
        let leg = &s.legs[side];
        let swing = 0.45 * s.gait_amp * phase.sin() + leg.swing;
        let bend = 0.7 * s.gait_amp * (phase + 1.2).sin().max(0.0) + leg.bend + 2.0 * crouch;
        let spread = if side == 0 { leg.spread } else { -leg.spread };
        local[hip] = DQuat::from_axis_angle(swing_axis, swing)
            * DQuat::from_rotation_x(-1.1 * crouch)
            * DQuat::from_rotation_z(spread);
        local[knee] = DQuat::from_rotation_x(bend);
        local[ankle] = (local[hip] * local[knee]).inverse() * foot_level;
    }
    for (side, (shoulder, elbow)) in [(16usize, 18usize), (17, 19)].into_iter().enumerate() {
        let arm = &s.arms[side];
        let spread = if side == 0 { arm.spread } else { -arm.spread };
        local[shoulder] = DQuat::from_rotation_z(spread) * DQuat::from_rotation_x(-arm.swing);
        local[elbow] = DQuat::from_rotation_x(-arm.bend);
    }

    let mut g = [DQuat::IDENTITY; NUM_JOINTS];
    let mut p = [DVec3::ZERO; NUM_JOINTS];
    g[0] = local[0];
    p[0] = root;
    for j in 1..NUM_JOINTS {
        let parent = PARENTS[j];
        p[j] = p[parent] + g[parent] * o[j];
        // IK: a limb's first joint re-aims its two bones once its own position is known.
        let ik = match j {
            16 => Some((&s.arms[0], 18, 20, DVec3::new(0.4, -1.0, -0.6))),
            17 => Some((&s.arms[1], 19, 21, DVec3::new(-0.4, -1.0, -0.6))),
            1 => Some((&s.legs[0], 4, 7, DVec3::Z)),
            2 => Some((&s.legs[1], 5, 8, DVec3::Z)),
            _ => None,
        };
        match ik {
            Some((limb, mid_j, end_j, pole)) if with_ik && limb.reach > 0.0 => {
                let (l1, l2) = (o[mid_j].length(), o[end_j].length());
                let relaxed_mid = p[j] + g[parent] * local[j] * o[mid_j];
                let relaxed_end = relaxed_mid + g[parent] * local[j] * local[mid_j] * o[end_j];
                let target = relaxed_end.lerp(limb.target, limb.reach.clamp(0.0, 1.0));
                let (mid, end) = two_bone(p[j], target, l1, l2, g[0] * pole);
                local[j] = between(o[mid_j].normalize(), (g[parent].inverse() * (mid - p[j])).normalize());
                let gj = g[parent] * local[j];
                local[mid_j] = between(o[end_j].normalize(), (gj.inverse() * (end - mid)).normalize());
                if j == 1 || j == 2 {
                    local[end_j] = (gj * local[mid_j]).inverse() * g[0] * foot_level;
                }
            }
            _ => {}
        }
        g[j] = g[parent] * local[j];
    }
    p
}
