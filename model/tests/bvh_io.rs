//! BVH: reading CMU clips (any channel order), the CMU -> 22-joint mapping, and the writer,
//! whose files read back to the same joints.

use std::path::{Path, PathBuf};

use model::motion::skeleton::{bone_lengths, Pose, JOINT_NAMES, NUM_JOINTS};
use model::motion::{bvh, synth};

const CMU_CLIP: &str = "/usr/share/assimp/models/BVH/01_01.bvh";

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("duet-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn max_error(a: &[Pose], b: &[Pose]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).flat_map(|(p, q)| p.iter().zip(q).map(|(u, v)| (*u - *v).length())).fold(0.0, f64::max)
}

#[test]
fn cmu_clip_parses_and_maps_onto_bones_of_non_zero_length() {
    assert!(Path::new(CMU_CLIP).exists(), "{CMU_CLIP} is missing: run scripts/setup.sh");
    let clip = bvh::read(Path::new(CMU_CLIP)).unwrap();
    assert_eq!(clip.joints.len(), 31);
    assert_eq!(clip.frames.len(), 2752);
    assert!((clip.fps() - 120.0).abs() < 0.01);
    let joints = bvh::cmu_to_joints(&clip, CMU_CLIP).unwrap();
    for (f, pose) in joints.iter().enumerate().step_by(50) {
        let lengths = bone_lengths(pose);
        for j in 1..NUM_JOINTS {
            assert!(lengths[j] > 0.02, "frame {f}: bone to {} is {} m long", JOINT_NAMES[j], lengths[j]);
        }
    }
    // Rigid CMU bones stay rigid through the mapping.
    let first = bone_lengths(&joints[0]);
    for pose in &joints {
        let l = bone_lengths(pose);
        for j in [4, 5, 7, 8, 18, 19, 20, 21] {
            assert!((l[j] - first[j]).abs() < 1e-6, "{} changes length", JOINT_NAMES[j]);
        }
    }
}

#[test]
fn channel_order_is_honoured() {
    // The same pose written with ZXY and with XYZ channel orders gives the same positions.
    let text = |order: &str, values: &str| {
        format!(
            "HIERARCHY\nROOT Hips\n{{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition {order}\n JOINT Leg\n {{\n  OFFSET 0 -1 0\n  CHANNELS 3 {order}\n  End Site\n  {{\n   OFFSET 0 -1 0\n  }}\n }}\n}}\nMOTION\nFrames: 1\nFrame Time: 0.05\n0 1 0 {values} 0 0 0\n"
        )
    };
    // ZXY channels of (90, 90, 0) and XYZ channels holding the same rotation must agree.
    let q = glam::DQuat::from_rotation_z(90f64.to_radians()) * glam::DQuat::from_rotation_x(90f64.to_radians());
    let (x, y, z) = q.to_euler(glam::EulerRot::XYZ);
    let zxy = bvh::parse(&text("Zrotation Xrotation Yrotation", "90 90 0"), "zxy").unwrap();
    let xyz = bvh::parse(&text("Xrotation Yrotation Zrotation", &format!("{} {} {}", x.to_degrees(), y.to_degrees(), z.to_degrees())), "xyz").unwrap();
    let (a, b) = (zxy.positions(0), xyz.positions(0));
    assert!((a[1] - b[1]).length() < 1e-9);
    assert!((a[1] - (glam::DVec3::Y + q * glam::DVec3::NEG_Y)).length() < 1e-9);
}

#[test]
fn written_bvh_reads_back_to_the_same_joints() {
    let dir = temp_dir("bvh");
    let sample = synth::make_sample(5, 0, 3).unwrap();
    let paths = bvh::write_interaction(&dir, &sample.arrays.joints, 20.0).unwrap();
    assert_eq!(paths, vec![dir.join("person1.bvh"), dir.join("person2.bvh")]);
    for (k, path) in paths.iter().enumerate() {
        let (back, fps) = bvh::read_person(path).unwrap();
        assert!((fps - 20.0).abs() < 1e-6);
        let err = max_error(&sample.arrays.joints[k], &back);
        assert!(err < 1e-4, "person {}: BVH round trip error {err} m", k + 1);
        // Only ZXY rotations below the root; the root also has positions.
        let text = std::fs::read_to_string(path).unwrap();
        assert_eq!(text.matches("CHANNELS 3 Zrotation Xrotation Yrotation").count(), NUM_JOINTS - 1);
        assert_eq!(text.matches("CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation").count(), 1);
    }
    // Both files share the world frame: their roots keep the persons' distance.
    let (p1, _) = bvh::read_person(&paths[0]).unwrap();
    let (p2, _) = bvh::read_person(&paths[1]).unwrap();
    let d = (p1[0][0] - p2[0][0]).length();
    let want = (sample.arrays.joints[0][0][0] - sample.arrays.joints[1][0][0]).length();
    assert!((d - want).abs() < 1e-4);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn malformed_bvh_is_reported_with_its_line() {
    let good = "HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 3 Xposition Yposition Zposition\n End Site\n {\n  OFFSET 0 1 0\n }\n}\nMOTION\nFrames: 2\nFrame Time: 0.05\n0 0 0\n1 1 1\n";
    assert_eq!(bvh::parse(good, "good.bvh").unwrap().frames.len(), 2);
    let bad_channel = good.replace("Zposition", "Wposition");
    let e = bvh::parse(&bad_channel, "a.bvh").unwrap_err().to_string();
    assert!(e.contains("a.bvh:5") && e.contains("Wposition"), "{e}");
    let short_line = good.replace("1 1 1", "1 1");
    let e = bvh::parse(&short_line, "b.bvh").unwrap_err().to_string();
    assert!(e.contains("b.bvh:15") && e.contains("2 values"), "{e}");
    let few_frames = good.replace("Frames: 2", "Frames: 3");
    assert!(bvh::parse(&few_frames, "c.bvh").unwrap_err().to_string().contains("3 frames"));
    let cut = &good[..40];
    assert!(bvh::parse(cut, "d.bvh").unwrap_err().to_string().contains("d.bvh"));
    let no_joint = bvh::parse(good, "good.bvh").unwrap();
    let e = bvh::cmu_to_joints(&no_joint, "good.bvh").unwrap_err().to_string();
    assert!(e.contains("no joint 'LeftUpLeg'"), "{e}");
}

#[test]
fn the_rigid_fit_has_constant_bones_and_its_bvh_reads_back_within_a_millimetre() {
    // Synthetic motion with every joint jittered by up to 2 cm per frame, as a generated motion
    // whose bone lengths drift.
    let clean = &synth::make_sample(3, 0, 4).unwrap().arrays.joints[1];
    let mut s = 77u64;
    let mut jitter = || {
        s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((s >> 33) as f64 / (1u64 << 31) as f64 - 0.5) * 0.04
    };
    let raw: Vec<Pose> = clean.iter().map(|p| p.map(|v| v + glam::DVec3::new(jitter(), jitter(), jitter()))).collect();
    let fit = bvh::rigid_fit(&raw);
    assert_eq!(fit.len(), raw.len());
    let first = bone_lengths(&fit[0]);
    for (t, p) in fit.iter().enumerate() {
        let l = bone_lengths(p);
        for j in 1..NUM_JOINTS {
            assert!((l[j] - first[j]).abs() < 1e-9, "frame {t}: bone {} is {} long, {} at frame 0", JOINT_NAMES[j], l[j], first[j]);
        }
    }
    let residual = fit.iter().zip(&raw).flat_map(|(a, b)| a.iter().zip(b).map(|(u, v)| (*u - *v).length())).sum::<f64>() / (raw.len() * NUM_JOINTS) as f64;
    assert!(residual < 0.03, "mean distance of the fit from the raw joints {residual} m");
    let dir = temp_dir("rigid-fit");
    let path = dir.join("p.bvh");
    bvh::write_person(&path, &fit, synth::FPS).unwrap();
    let (back, _) = bvh::read_person(&path).unwrap();
    let err = max_error(&back, &fit);
    assert!(err < 1e-3, "the BVH of the fit reads back {err} m away from it");
    std::fs::remove_dir_all(dir).ok();
}
