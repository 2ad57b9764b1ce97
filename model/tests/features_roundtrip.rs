//! joints -> 263-d features + initial state -> joints reproduces the joints (within 1e-4 m),
//! on synthetic interactions of every class and on a real CMU motion capture clip.

use std::path::Path;

use glam::DVec3;
use model::motion::classes::NUM_CLASSES;
use model::motion::features::{decode, encode, FEATURE_DIM};
use model::motion::skeleton::{Pose, NUM_JOINTS};
use model::motion::{bvh, synth};

const CMU_CLIP: &str = "/usr/share/assimp/models/BVH/01_01.bvh";

fn max_error(a: &[Pose], b: &[Pose]) -> f64 {
    assert_eq!(a.len(), b.len(), "frame counts differ");
    a.iter()
        .zip(b)
        .flat_map(|(p, q)| p.iter().zip(q.iter()).map(|(u, v)| (*u - *v).length()))
        .fold(0.0, f64::max)
}

fn round_trip(joints: &[Pose]) -> f64 {
    let enc = encode(joints).expect("encode");
    assert_eq!(enc.features.len(), joints.len() - 1, "T frames give T-1 feature frames");
    assert!(enc.features.iter().flatten().all(|v| v.is_finite()), "features are finite");
    max_error(joints, &decode(&enc.features, &enc.state))
}

#[test]
fn synthetic_interactions_of_every_class_round_trip() {
    for class in 0..NUM_CLASSES {
        let s = synth::make_sample(7, 0, class).expect("sample");
        assert_eq!(s.entry.class_id, class);
        for (slot, joints) in s.arrays.joints.iter().enumerate() {
            let err = round_trip(joints);
            assert!(err < 1e-4, "class {class} slot {slot}: round trip error {err} m");
            // The stored features are the ones the pipeline computes from the stored joints.
            let enc = encode(joints).unwrap();
            assert_eq!(enc.features, s.arrays.features[slot]);
            assert_eq!(enc.state, s.arrays.state[slot]);
        }
    }
}

#[test]
fn cmu_clip_round_trips_after_floor_alignment_and_resampling() {
    assert!(
        Path::new(CMU_CLIP).exists(),
        "{CMU_CLIP} is missing: run scripts/setup.sh (it installs Debian's assimp-testmodels)"
    );
    let joints = bvh::load_cmu(Path::new(CMU_CLIP), 20.0).expect("load CMU clip");
    // 2752 frames at 120 fps last 22.93 s: 459 frames at 20 fps.
    assert_eq!(joints.len(), 459);
    let lowest = joints.iter().flatten().map(|v| v.y).fold(f64::INFINITY, f64::min);
    assert!(lowest.abs() < 1e-9, "the pipeline puts the lowest joint on the floor, got {lowest}");
    let hips = joints[0][0].y;
    assert!((0.85..1.15).contains(&hips), "CMU hips stand about 1 m high after scaling, got {hips}");
    let err = round_trip(&joints);
    assert!(err < 1e-4, "CMU round trip error {err} m");
}

#[test]
fn features_do_not_depend_on_where_a_person_stands_or_faces() {
    let s = synth::make_sample(3, 0, 2).unwrap();
    let joints = &s.arrays.joints[0];
    let turn = glam::DQuat::from_rotation_y(1.3);
    let moved: Vec<Pose> = joints.iter().map(|p| p.map(|v| turn * v + DVec3::new(4.0, 0.0, -2.5))).collect();
    let (a, b) = (encode(joints).unwrap(), encode(&moved).unwrap());
    let diff = a
        .features
        .iter()
        .flatten()
        .zip(b.features.iter().flatten())
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    assert!(diff < 1e-4, "features changed by {diff} under a rigid move on the floor");
    assert!((a.state[0] - b.state[0]).abs() > 1.0, "the state carries the position");
    assert!(max_error(&moved, &decode(&b.features, &b.state)) < 1e-4);
}

#[test]
fn feature_layout_matches_humanml3d() {
    // A person standing still, then walking straight ahead (+z) at 1 m/s.
    let stand: Pose = synth::make_sample(1, 0, 9).unwrap().arrays.joints[0][0];
    let facing = {
        let across = (stand[2] - stand[1]) + (stand[17] - stand[16]);
        DVec3::Y.cross(across).normalize()
    };
    let turn = glam::DQuat::from_rotation_arc(facing, DVec3::Z);
    let base: Pose = stand.map(|v| turn * (v - stand[0] * DVec3::new(1.0, 0.0, 1.0)));
    let joints: Vec<Pose> =
        (0..30).map(|t| base.map(|v| v + DVec3::new(0.0, 0.0, if t < 10 { 0.0 } else { (t - 10) as f64 * 0.05 }))).collect();
    let enc = encode(&joints).unwrap();
    assert_eq!(enc.features[0].len(), FEATURE_DIM);
    let f = &enc.features[20];
    assert!(f[0].abs() < 1e-6, "no yaw velocity");
    assert!(f[1].abs() < 1e-5 && (f[2] - 0.05).abs() < 1e-5, "forward root velocity 0.05 m/frame: {:?}", &f[1..3]);
    assert!((f[3] as f64 - base[0].y).abs() < 1e-6, "root height");
    for j in 0..NUM_JOINTS {
        assert!((f[193 + 3 * j + 2] - 0.05).abs() < 1e-5, "local velocity of joint {j}");
    }
    assert_eq!(&enc.features[5][259..263], &[1.0, 1.0, 1.0, 1.0], "standing feet are in contact");
    assert!((enc.state[2] - 1.0).abs() < 1e-6 && enc.state[3].abs() < 1e-6, "facing +z is the identity heading");
    // 6-d rotations are the first two columns of rotation matrices.
    for j in 0..21 {
        let r = &f[67 + 6 * j..73 + 6 * j];
        let c0 = DVec3::new(r[0] as f64, r[1] as f64, r[2] as f64);
        let c1 = DVec3::new(r[3] as f64, r[4] as f64, r[5] as f64);
        assert!((c0.length() - 1.0).abs() < 1e-5 && (c1.length() - 1.0).abs() < 1e-5 && c0.dot(c1).abs() < 1e-5);
    }
}

#[test]
fn too_short_or_invalid_motion_is_an_error() {
    let pose = [DVec3::ZERO; NUM_JOINTS];
    assert!(encode(&[pose]).unwrap_err().to_string().contains("at least 2 frames"));
    let mut bad = vec![pose; 3];
    bad[1][4].x = f64::NAN;
    assert!(encode(&bad).unwrap_err().to_string().contains("frame 1"));
    assert!(decode(&[], &[0.0, 0.0, 1.0, 0.0]).is_empty());
}

#[test]
fn the_stored_heading_is_continuous_across_a_half_turn() {
    // The same person turned to just either side of ±180°: the states must be close (the
    // quaternion's (w, y) jumped from (0, 1) to (0, -1) there), and decode must place both.
    let joints = &synth::make_sample(3, 0, 2).unwrap().arrays.joints[0];
    let yaw0 = {
        let s = encode(joints).unwrap().state;
        (s[3] as f64).atan2(s[2] as f64)
    };
    let mut states = Vec::new();
    for target in [std::f64::consts::PI - 0.01, -std::f64::consts::PI + 0.01] {
        let turn = glam::DQuat::from_rotation_y(target - yaw0);
        let moved: Vec<Pose> = joints.iter().map(|p| p.map(|v| turn * v)).collect();
        let enc = encode(&moved).unwrap();
        assert!((enc.state[2] as f64 - target.cos()).abs() < 1e-4 && (enc.state[3] as f64 - target.sin()).abs() < 1e-4, "state {:?} for heading {target}", enc.state);
        assert!(max_error(&moved, &decode(&enc.features, &enc.state)) < 1e-4);
        states.push(enc.state);
    }
    let gap = (0..4).map(|i| (states[0][i] - states[1][i]).abs()).fold(0f32, f32::max);
    assert!(gap < 0.03, "headings 0.02 rad apart across ±180° give states {:?} and {:?}", states[0], states[1]);
}
