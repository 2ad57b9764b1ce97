//! NTU RGB+D `.skeleton` reading on files the test writes: two bodies, missing frames, a third
//! noisy body, 17-digit body ids, truncated and malformed files, and a folder conversion.

use std::path::PathBuf;

use glam::DVec3;
use model::motion::skeleton::Pose;
use model::motion::{dataset, ntu, synth};

const ID_A: &str = "72057594037931101";
const ID_B: &str = "72057594037931102";
const ID_NOISE: &str = "72057594037931999";

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("duet-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Kinect v2 joints for a 22-joint pose (hands, tips and thumbs extrapolated from the forearm).
fn kinect(p: &Pose) -> [DVec3; 25] {
    let hand = |w: usize, e: usize| p[w] + (p[w] - p[e]) * 0.3;
    let (hl, hr) = (hand(20, 18), hand(21, 19));
    [
        p[0], p[6], p[12], p[15], p[16], p[18], p[20], hl, p[17], p[19], p[21], hr, p[1], p[4], p[7], p[10], p[2], p[5],
        p[8], p[11], (p[9] + p[12]) * 0.5, hl + DVec3::Y * 0.05, hl + DVec3::X * 0.03, hr + DVec3::Y * 0.05, hr - DVec3::X * 0.03,
    ]
}

fn skeleton_text(frames: &[Vec<(&str, [DVec3; 25])>]) -> String {
    let mut s = format!("{}\n", frames.len());
    for f in frames {
        s += &format!("{}\n", f.len());
        for (id, joints) in f {
            s += &format!("{id} 0 1 2 1 2 0 0.01132 -0.2345 2\n25\n");
            for v in joints {
                s += &format!("{:.7} {:.7} {:.7} 250.1 200.2 900.3 500.4 0.9 0.1 0.2 0.3 2\n", v.x, v.y, v.z);
            }
        }
    }
    s
}

/// A recording of a synthetic interaction at "30 fps": body A misses frames 5..=8, no body is
/// seen in frame 12, and a jittery third body appears in frames 20..26.
fn recording(class: usize) -> (String, [Vec<Pose>; 2]) {
    let s = synth::make_sample(11, 0, class).unwrap();
    let persons = s.arrays.joints;
    let mut seed = 12345u64;
    let mut noise = || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        (seed % 1000) as f64 / 1000.0
    };
    let frames: Vec<Vec<(&str, [DVec3; 25])>> = (0..persons[0].len())
        .map(|f| {
            let mut bodies = Vec::new();
            if f == 12 {
                return bodies;
            }
            if !(5..=8).contains(&f) {
                bodies.push((ID_A, kinect(&persons[0][f])));
            }
            bodies.push((ID_B, kinect(&persons[1][f])));
            if (20..26).contains(&f) {
                bodies.push((ID_NOISE, std::array::from_fn(|_| DVec3::new(noise() * 3.0, noise() * 2.0, 2.0 + noise()))));
            }
            bodies
        })
        .collect();
    (skeleton_text(&frames), persons)
}

/// Joints that map one to one between Kinect and the 22-joint chain.
const DIRECT: [usize; 18] = [0, 1, 2, 4, 5, 6, 7, 8, 10, 11, 12, 15, 16, 17, 18, 19, 20, 21];

#[test]
fn reads_bodies_with_missing_frames_and_picks_the_two_main_ones() {
    let (text, persons) = recording(2);
    let rec = ntu::parse(&text, "push.skeleton").unwrap();
    assert_eq!(rec.frames, persons[0].len());
    assert_eq!(rec.bodies.len(), 3);
    assert_eq!(rec.bodies[0].id, ID_A, "17-digit body ids are kept exactly");
    assert_eq!(rec.bodies[2].id, ID_NOISE);
    assert_eq!(rec.bodies[0].tracked_frames(), persons[0].len() - 5);
    assert_eq!(rec.bodies[2].tracked_frames(), 6);
    let [a, b] = ntu::main_bodies(&rec, "push.skeleton").unwrap();
    assert_eq!((a.id.as_str(), b.id.as_str()), (ID_A, ID_B), "the short noisy body is not picked");

    // Missing frames are interpolated linearly between the neighbours.
    let filled = ntu::fill_missing(a);
    let want = kinect(&persons[0][4])[3].lerp(kinect(&persons[0][9])[3], 2.0 / 5.0);
    assert!((filled[6][3] - want).length() < 1e-6);
    let held = ntu::fill_missing(&rec.bodies[2]);
    assert!((held[0][0] - held[20][0]).length() < 1e-12, "before its first frame a body holds it");

    // 30 fps -> 20 fps; frame k of the output is input frame 1.5 k; the floor is shared.
    let out = ntu::interaction(&rec, "push.skeleton").unwrap();
    let n = persons[0].len();
    assert_eq!(out[0].len(), ((n - 1) as f64 / 1.5).floor() as usize + 1);
    let lowest = out.iter().flatten().flatten().map(|v| v.y).fold(f64::INFINITY, f64::min);
    assert!(lowest.abs() < 1e-9);
    let input_low = persons.iter().flatten().flatten().map(|v| v.y).fold(f64::INFINITY, f64::min);
    for (k, f) in [(0usize, 0usize), (2, 3), (20, 30)] {
        for j in DIRECT {
            for p in 0..2 {
                let mut want = persons[p][f][j];
                want.y -= input_low;
                assert!((out[p][k][j] - want).length() < 1e-5, "person {p} frame {k} joint {j}");
            }
        }
    }
}

#[test]
fn truncated_and_malformed_files_name_the_line() {
    let (text, _) = recording(0);
    let lines: Vec<&str> = text.lines().collect();
    let keep = lines.len() / 2;
    let cut = lines[..keep].join("\n");
    let e = ntu::parse(&cut, "cut.skeleton").unwrap_err().to_string();
    assert!(e.contains(&format!("cut.skeleton:{}:", keep + 1)) && e.contains("truncated"), "{e}");

    let mut bad: Vec<String> = lines.iter().map(|s| s.to_string()).collect();
    bad[5] = bad[5].replacen(|c: char| c.is_ascii_digit(), "x", 1);
    let e = ntu::parse(&bad.join("\n"), "bad.skeleton").unwrap_err().to_string();
    assert!(e.contains("bad.skeleton:6:") && e.contains("joint position"), "{e}");

    let mut bad: Vec<String> = lines.iter().map(|s| s.to_string()).collect();
    bad[3] = "24".into();
    let e = ntu::parse(&bad.join("\n"), "joints.skeleton").unwrap_err().to_string();
    assert!(e.contains("joints.skeleton:4:") && e.contains("24 joints"), "{e}");

    let one = skeleton_text(&[vec![(ID_A, [DVec3::ONE; 25])], vec![(ID_A, [DVec3::ONE; 25])]]);
    let rec = ntu::parse(&one, "one.skeleton").unwrap();
    let e = ntu::interaction(&rec, "one.skeleton").unwrap_err().to_string();
    assert!(e.contains("one.skeleton") && e.contains("needs 2"), "{e}");
    assert!(ntu::parse("", "empty.skeleton").unwrap_err().to_string().contains("empty.skeleton:1:"));
}

#[test]
fn folder_conversion_keeps_the_26_classes_and_splits_by_subject() {
    let src = temp_dir("ntu-src");
    let out = temp_dir("ntu-out");
    for (name, class) in [("S001C001P001R001A052", 2), ("S002C003P003R002A058", 8), ("S001C001P001R001A001", 0)] {
        std::fs::write(src.join(format!("{name}.skeleton")), recording(class).0).unwrap();
    }
    std::fs::write(src.join("notes.txt"), "not a skeleton").unwrap();
    let (m, report) = ntu::convert_dir(&src, &out, false).unwrap();
    assert_eq!((report.converted, report.other_class, report.bad_name), (2, 1, 0));
    assert!(report.failed.is_empty());
    assert_eq!(m.source, "ntu");
    let push = m.samples.iter().find(|e| e.id == "S001C001P001R001A052").unwrap();
    assert_eq!((push.class_name.as_str(), push.split.as_str(), push.actor_slot), ("push", "train", None));
    let shake = m.samples.iter().find(|e| e.id == "S002C003P003R002A058").unwrap();
    assert_eq!((shake.class_name.as_str(), shake.split.as_str()), ("shaking hands", "test"));
    assert_eq!(shake.performers, [3, 3]);
    let read = dataset::read_manifest(&out).unwrap();
    assert_eq!(read, m);
    let arrays = dataset::SampleArrays::read(&out.join(&push.path), Some(push.frames)).unwrap();
    assert_eq!(arrays.joints[0].len(), push.frames + 1);
    assert!(out.join("norm.json").exists());
    std::fs::remove_dir_all(&src).ok();
    std::fs::remove_dir_all(&out).ok();
}
