//! The synthetic interaction set: determinism by seed, the manifest and normalisation files,
//! and plausibility of the motion (rigid bones, feet on the floor, sane speeds, reactions that
//! follow the contact).

use std::path::PathBuf;

use model::motion::classes::{CLASSES, NUM_CLASSES};
use model::motion::dataset::{self, SampleArrays};
use glam::DVec3;
use model::motion::skeleton::{bone_lengths, JOINT_NAMES, L_WRIST, NUM_JOINTS, PARENTS, R_WRIST};
use model::motion::synth::{self, SynthConfig};
use model::motion::{features, normalize};

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("duet-{name}-{}", std::process::id()));
    std::fs::remove_dir_all(&d).ok();
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn same_seed_same_data_other_seed_other_data() {
    let (a, b, c) = (temp_dir("synth-a"), temp_dir("synth-b"), temp_dir("synth-c"));
    let cfg = SynthConfig { counts: [30, 8, 8], seed: 5 };
    let ma = synth::write_dataset(&a, &cfg, false).unwrap();
    let mb = synth::write_dataset(&b, &cfg, false).unwrap();
    let mc = synth::write_dataset(&c, &SynthConfig { seed: 6, ..cfg.clone() }, false).unwrap();
    assert_eq!(ma, mb);
    assert_eq!(ma.hash.len(), 64);
    assert_ne!(ma.hash, mc.hash);
    let e = &ma.samples[7];
    for f in ["features.npy", "state.npy", "joints.npy", "meta.json"] {
        assert_eq!(std::fs::read(a.join(&e.path).join(f)).unwrap(), std::fs::read(b.join(&e.path).join(f)).unwrap(), "{f}");
    }
    assert_eq!(std::fs::read(a.join("norm.json")).unwrap(), std::fs::read(b.join("norm.json")).unwrap());
    for d in [a, b, c] {
        std::fs::remove_dir_all(d).ok();
    }
}

#[test]
fn manifest_and_norm_describe_the_data() {
    let dir = temp_dir("synth-manifest");
    let m = synth::write_dataset(&dir, &SynthConfig { counts: [52, 26, 26], seed: 9 }, false).unwrap();
    assert_eq!(dataset::read_manifest(&dir).unwrap(), m);
    assert_eq!((m.fps, m.joints, m.feature_dim, m.state_dim), (20.0, 22, 263, 4));
    assert_eq!(m.classes.len(), NUM_CLASSES);
    assert_eq!(m.classes.iter().filter(|c| c.symmetric).count(), 9);
    let count = |s: &str| m.samples.iter().filter(|e| e.split == s).count();
    assert_eq!((count("train"), count("val"), count("test")), (52, 26, 26));
    let mut actor_slots = [0; 2];
    for e in &m.samples {
        let c = &CLASSES[e.class_id];
        assert_eq!((e.class_name.as_str(), e.symmetric), (c.name, c.symmetric));
        assert_eq!(e.sentence_actor, c.active);
        assert_eq!(e.sentence_receiver, c.passive);
        assert_eq!(e.actor_slot.is_none(), c.symmetric, "{}", e.id);
        if let Some(s) = e.actor_slot {
            actor_slots[s as usize] += 1;
        }
        assert!((40..=100).contains(&e.frames), "{}: {} frames", e.id, e.frames);
        assert_ne!(e.performers[0], e.performers[1]);
        let pool = match e.split.as_str() {
            "train" => 0..30,
            "val" => 30..35,
            _ => 35..40,
        };
        assert!(e.performers.iter().all(|p| pool.contains(&(*p as usize))), "{}: performers {:?} outside the {} split", e.id, e.performers, e.split);
        let s = SampleArrays::read(&dir.join(&e.path), Some(e.frames)).unwrap();
        assert_eq!(s.joints[1].len(), e.frames + 1);
    }
    assert!(actor_slots[0] > 10 && actor_slots[1] > 10, "actor slots {actor_slots:?} should be about 50/50");
    // Ranks 0.. within each class and split.
    for class in 0..NUM_CLASSES {
        let mut ranks: Vec<usize> = m.samples.iter().filter(|e| e.split == "train" && e.class_id == class).map(|e| e.annotation_rank).collect();
        ranks.sort();
        assert_eq!(ranks, vec![0, 1], "class {class}");
    }
    // Normalisation over the train split only.
    let norm = normalize::read(&dir).unwrap();
    assert_eq!(norm.dataset_hash, m.hash);
    assert_eq!(norm.train_samples, 52);
    assert!(norm.feature_std.iter().chain(&norm.state_std).all(|s| *s >= norm.std_floor));
    let train_frames: usize = m.samples.iter().filter(|e| e.split == "train").map(|e| e.frames).sum();
    assert_eq!(norm.train_frames, train_frames);
    let mut mean3 = 0.0;
    for e in m.samples.iter().filter(|e| e.split == "train") {
        let s = SampleArrays::read(&dir.join(&e.path), None).unwrap();
        mean3 += s.features.iter().flatten().map(|f| f[3] as f64).sum::<f64>();
    }
    mean3 /= 2.0 * train_frames as f64;
    assert!((norm.feature_mean[3] as f64 - mean3).abs() < 1e-4, "root height mean");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn motion_is_physically_plausible() {
    for index in 0..8 * NUM_CLASSES {
        let s = synth::make_sample(21, 0, index).unwrap();
        let name = format!("{} ({})", s.entry.id, s.entry.class_name);
        let a = &s.arrays;
        assert!(a.features.iter().flatten().flatten().chain(a.state.iter().flatten()).all(|v| v.is_finite()), "{name}: NaN");
        for (p, joints) in a.joints.iter().enumerate() {
            let rest = bone_lengths(&joints[0]);
            for (f, pose) in joints.iter().enumerate() {
                assert!(pose.iter().all(|v| v.is_finite()), "{name}: NaN joint");
                let l = bone_lengths(pose);
                for j in 1..NUM_JOINTS {
                    assert!((l[j] - rest[j]).abs() <= 0.01 * rest[j], "{name} person {p} frame {f}: bone {} {} vs {}", JOINT_NAMES[j], l[j], rest[j]);
                }
                for j in [7, 8, 10, 11] {
                    assert!(pose[j].y > -0.02, "{name} person {p} frame {f}: {} at {} m", JOINT_NAMES[j], pose[j].y);
                }
                if f > 0 {
                    let speed = (pose[0] - joints[f - 1][0]).length() * 20.0;
                    assert!(speed < 3.0, "{name} person {p} frame {f}: root speed {speed} m/s");
                }
            }
        }
    }
}

#[test]
fn receivers_of_push_punch_and_kick_move_after_contact_not_before() {
    for class in ["punch/slap", "kick", "push"] {
        let id = CLASSES.iter().position(|c| c.name == class).unwrap();
        // Hesitant performances stop short and report no contact; take the first twelve that land.
        let landed: Vec<_> = (0..60).map(|k| synth::make_sample(33, 0, id + k * NUM_CLASSES).unwrap()).filter(|s| s.contact.is_some()).take(12).collect();
        assert_eq!(landed.len(), 12, "{class}: fewer than 12 of 60 performances land");
        for s in landed {
            let actor = s.entry.actor_slot.expect("asymmetric") as usize;
            let (aj, rj) = (&s.arrays.joints[actor], &s.arrays.joints[1 - actor]);
            let c = s.contact.expect("contact frame");
            assert!(c > 5 && c + 10 < rj.len(), "{class}: contact at frame {c} of {}", rj.len());
            let moved = |f: usize| (rj[f][0] - rj[0][0]).length();
            let before = (0..c).map(moved).fold(0.0, f64::max);
            let after = (c..rj.len()).map(moved).fold(0.0, f64::max);
            assert!(before < 0.01, "{class}: receiver's root moved {before} m before contact");
            assert!(after > 0.1, "{class}: receiver's root moved only {after} m after contact");
            // At contact the actor's hand or foot is at the receiver's body: within 12 cm of one
            // of its bones (a kick may land mid-thigh, far from any joint).
            let ends = [L_WRIST, R_WRIST, 7, 8];
            let to_bone = |p: DVec3, j: usize| {
                let (a, b) = (rj[c][PARENTS[j]], rj[c][j]);
                let t = ((p - a).dot(b - a) / (b - a).length_squared().max(1e-12)).clamp(0.0, 1.0);
                (p - (a + (b - a) * t)).length()
            };
            let gap = ends.iter().flat_map(|&e| (1..NUM_JOINTS).map(move |j| to_bone(aj[c][e], j))).fold(f64::INFINITY, f64::min);
            assert!(gap < 0.12, "{class}: actor's nearest hand/foot is {gap} m from the receiver's bones at contact");
            // And the receiver's pose starts changing at the contact, not earlier.
            let pose_change = |f: usize| (0..NUM_JOINTS).map(|j| ((rj[f][j] - rj[f][0]) - (rj[c - 3][j] - rj[c - 3][0])).length()).fold(0.0, f64::max);
            assert!(pose_change(c) < 0.08, "{class}: receiver pose changed before contact");
        }
    }
}

#[test]
fn stored_arrays_decode_to_the_stored_joints() {
    let s = synth::make_sample(2, 1, 40).unwrap();
    for p in 0..2 {
        let back = features::decode(&s.arrays.features[p], &s.arrays.state[p]);
        let err = back.iter().zip(&s.arrays.joints[p]).flat_map(|(a, b)| a.iter().zip(b).map(|(u, v)| (*u - *v).length())).fold(0.0, f64::max);
        assert!(err < 1e-4, "{err}");
    }
}

#[test]
fn data_sets_of_older_formats_are_refused() {
    let d = temp_dir("synth-old");
    let m = synth::write_dataset(&d, &SynthConfig { counts: [2, 1, 1], seed: 3 }, false).unwrap();
    assert_eq!(m.format, dataset::FORMAT);
    let manifest = std::fs::read_to_string(d.join("manifest.json")).unwrap();
    for old in ["duet-interactions/1", "duet-interactions/2"] {
        std::fs::write(d.join("manifest.json"), manifest.replace(dataset::FORMAT, old)).unwrap();
        let e = dataset::read_manifest(&d).unwrap_err().to_string();
        assert!(e.contains("manifest.json") && e.contains(old) && e.contains("data synth"), "{e}");
    }
    std::fs::write(d.join("manifest.json"), manifest).unwrap();
    // The state of every sample holds a unit (cos, sin) heading.
    for s in &m.samples {
        let a = SampleArrays::read(&d.join(&s.path), Some(s.frames)).unwrap();
        for st in a.state {
            assert!((st[2].hypot(st[3]) - 1.0).abs() < 1e-5, "{}: state {st:?}", s.id);
        }
    }
    std::fs::remove_dir_all(d).ok();
}
