//! Mutation test of the motion readers: a few hundred corrupted copies of a valid sample's files
//! (bit flips, truncations, insertions, deletions, huge or non-finite values) go through the
//! `render` and `bvh` commands in-process. None may panic or take more than a couple of seconds,
//! and every failure must be an error that names the corrupted file. Huge values in joints and
//! features must be refused: drawing a value near 1e38 once took minutes.

use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use model::motion::cli::{run_bvh, run_render, BvhArgs, RenderArgs};
use model::motion::dataset::{self, SampleArrays, SampleMeta};
use model::motion::{bvh, npy, synth};

const MUTANTS_PER_TARGET: usize = 40;
/// Per command; a valid 6-frame sample renders in well under 0.1 s.
const LIMIT: Duration = Duration::from_secs(2);

struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

const HUGE_F32: [f32; 8] = [1e38, -3e38, f32::MAX, 1e30, 5e3, f32::NAN, f32::INFINITY, f32::NEG_INFINITY];
const HUGE_TEXT: [&str; 5] = ["1e38", "-3e38", "1e300", "5000", "-1e30"];

/// Where a .npy file's data starts (format 1.0, as duet writes it).
fn npy_data_start(bytes: &[u8]) -> usize {
    10 + u16::from_le_bytes([bytes[8], bytes[9]]) as usize
}

/// A mutated copy of `bytes` and a description of the change; `huge` says whether it planted a
/// value far out of range in the data (which must then be refused).
fn mutate(bytes: &[u8], path: &Path, rng: &mut Rng) -> (Vec<u8>, String, bool) {
    let mut b = bytes.to_vec();
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
    match rng.below(5) {
        0 => {
            let flips = 1 + rng.below(3);
            let mut at = Vec::new();
            for _ in 0..flips {
                let (i, bit) = (rng.below(b.len()), rng.below(8));
                b[i] ^= 1 << bit;
                at.push(format!("{i}.{bit}"));
            }
            (b, format!("bit flips at {}", at.join(", ")), false)
        }
        1 => {
            let n = rng.below(b.len());
            b.truncate(n);
            (b, format!("truncated to {n} bytes"), false)
        }
        2 => {
            let (i, n) = (rng.below(b.len() + 1), 1 + rng.below(8));
            let ins: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
            b.splice(i..i, ins);
            (b, format!("{n} bytes inserted at {i}"), false)
        }
        3 => {
            let i = rng.below(b.len());
            let n = (1 + rng.below(8)).min(b.len() - i);
            b.drain(i..i + n);
            (b, format!("{n} bytes deleted at {i}"), false)
        }
        _ if ext == "npy" => {
            // Half of them at the first value: the root's x (joints, state) or the yaw velocity
            // (features), which moves the whole figure and its floor grid.
            let start = npy_data_start(&b);
            let i = if rng.below(2) == 0 { start } else { start + 4 * rng.below((b.len() - start) / 4) };
            let v = HUGE_F32[rng.below(HUGE_F32.len())];
            b[i..i + 4].copy_from_slice(&v.to_le_bytes());
            (b, format!("value {v} at byte {i}"), true)
        }
        _ if ext == "bvh" => {
            // Any number token: an offset, the frame count or time, or a channel value.
            let text = String::from_utf8(b).unwrap();
            let numbers: Vec<(usize, &str)> =
                text.split_inclusive(char::is_whitespace).scan(0, |at, t| Some((std::mem::replace(at, *at + t.len()), t))).filter(|(_, t)| t.trim().parse::<f64>().is_ok()).collect();
            let (i, t) = numbers[rng.below(numbers.len())];
            let v = HUGE_TEXT[rng.below(HUGE_TEXT.len())];
            let out = format!("{}{v}{}", &text[..i], &text[i + t.trim_end().len()..]);
            (out.into_bytes(), format!("number at byte {i} set to {v}"), false)
        }
        _ => mutate(bytes, path, rng),
    }
}

type Command = Box<dyn FnOnce() -> anyhow::Result<()> + Send>;

/// Runs `f` on a thread with a wall-clock limit; `None` if it panicked, `Err` on timeout.
fn run_limited(f: Command) -> Result<Option<anyhow::Result<()>>, Duration> {
    let (tx, rx) = mpsc::channel();
    let start = Instant::now();
    std::thread::spawn(move || {
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
        let _ = tx.send(r.ok());
    });
    rx.recv_timeout(LIMIT).map_err(|_| start.elapsed())
}

/// A valid two-person sample cut to 6 frames: `sample/` (joints.npy, features, state,
/// meta.json), `feats/` (features.npy and state.npy only) and `person1.bvh`.
fn write_valid(dir: &Path) {
    let s = synth::make_sample(3, 0, 2).unwrap();
    let joints = s.arrays.joints.clone().map(|p| p[..6].to_vec());
    let arrays = SampleArrays::from_joints(joints.clone()).unwrap();
    let sample = dir.join("sample");
    arrays.write(&sample, &mut sha2::Sha256::default()).unwrap();
    let meta = SampleMeta { id: "m".into(), class_name: s.entry.class_name.clone(), sentences: [s.entry.sentence_actor.clone(), s.entry.sentence_receiver.clone()], actor_slot: s.entry.actor_slot };
    dataset::write_json(&sample.join("meta.json"), &meta).unwrap();
    std::fs::create_dir_all(dir.join("feats")).unwrap();
    for f in ["features.npy", "state.npy"] {
        std::fs::copy(sample.join(f), dir.join("feats").join(f)).unwrap();
    }
    bvh::write_person(&dir.join("person1.bvh"), &joints[0], synth::FPS).unwrap();
}

#[test]
fn corrupted_motion_files_fail_fast_with_the_file_named() {
    let start = Instant::now();
    let dir = std::env::temp_dir().join(format!("duet-mutations-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    write_valid(&dir);
    // (the file to corrupt, the --motion path that reads it)
    let targets: [(&str, &str); 8] = [
        ("sample/joints.npy", "sample"),
        ("sample/joints.npy", "sample/joints.npy"),
        ("sample/meta.json", "sample"),
        ("feats/features.npy", "feats"),
        ("feats/features.npy", "feats/features.npy"),
        ("feats/state.npy", "feats"),
        ("feats/state.npy", "feats/features.npy"),
        ("person1.bvh", "person1.bvh"),
    ];
    let mut rng = Rng(0x9E3779B97F4A7C15);
    let (mut runs, mut refused, mut slowest) = (0, 0, Duration::ZERO);
    for (file, motion) in targets {
        let (file, motion): (PathBuf, PathBuf) = (dir.join(file), dir.join(motion));
        let valid = std::fs::read(&file).unwrap();
        for _ in 0..MUTANTS_PER_TARGET {
            let (bytes, what, huge) = mutate(&valid, &file, &mut rng);
            std::fs::write(&file, &bytes).unwrap();
            let out = dir.join("out");
            std::fs::create_dir_all(&out).unwrap();
            let render: Command = Box::new({
                let (motion, out) = (motion.clone(), out.join("preview.gif"));
                move || run_render(RenderArgs { motion, out, strip: None, caption: Vec::new() })
            });
            let bvh: Command = Box::new({
                let motion = motion.clone();
                move || run_bvh(BvhArgs { motion, out })
            });
            for (cmd, f) in [("render", render), ("bvh", bvh)] {
                let case = format!("{cmd} --motion {} with {} ({what})", motion.display(), file.display());
                let t = Instant::now();
                match run_limited(f) {
                    Err(after) => panic!("{case}: still running after {after:?}"),
                    Ok(None) => panic!("{case}: panicked"),
                    // The state's heading values need only be finite: a huge one there may load.
                    Ok(Some(Ok(()))) => assert!(!huge || file.ends_with("state.npy"), "{case}: accepted"),
                    Ok(Some(Err(e))) => {
                        let msg = format!("{e:#}");
                        assert!(msg.contains(&file.display().to_string()), "{case}: the error does not name the file: {msg}");
                        refused += 1;
                    }
                }
                slowest = slowest.max(t.elapsed());
                runs += 1;
            }
        }
        std::fs::write(&file, &valid).unwrap();
    }
    eprintln!("{runs} runs, {refused} refused, slowest {slowest:?}, {:.1} s in all", start.elapsed().as_secs_f64());
    std::fs::remove_dir_all(&dir).ok();
}

/// Sets `data[index]` of a .npy file.
fn poke(path: &Path, index: usize, v: f32) {
    let mut a = npy::read(path).unwrap();
    a.data[index] = v;
    npy::write(path, &a).unwrap();
}

fn render_err(motion: &Path, dir: &Path) -> String {
    let out = dir.join("x.gif");
    let e = run_render(RenderArgs { motion: motion.to_path_buf(), out, strip: None, caption: Vec::new() }).expect_err("must be refused");
    let bvh_err = run_bvh(BvhArgs { motion: motion.to_path_buf(), out: dir.join("bvh") }).expect_err("must be refused");
    assert_eq!(format!("{e:#}"), format!("{bvh_err:#}"), "render and bvh read motion the same way");
    format!("{e:#}")
}

#[test]
fn bad_values_are_refused_naming_file_person_frame_and_joint() {
    let dir = std::env::temp_dir().join(format!("duet-bad-values-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    write_valid(&dir);
    let (joints, feats, state) = (dir.join("sample/joints.npy"), dir.join("feats/features.npy"), dir.join("feats/state.npy"));
    let valid: Vec<Vec<u8>> = [&joints, &feats, &state].iter().map(|p| std::fs::read(p).unwrap()).collect();
    let restore = || {
        for (p, b) in [&joints, &feats, &state].iter().zip(&valid) {
            std::fs::write(p, b).unwrap();
        }
    };
    // joints [2, 6, 22, 3]: person 2, frame 4, l_ankle (joint 7), y.
    poke(&joints, ((6 + 3) * 22 + 7) * 3 + 1, f32::NAN);
    let e = render_err(&dir.join("sample"), &dir);
    assert!(e.contains(&joints.display().to_string()) && e.contains("person 2, frame 4, joint l_ankle") && e.contains("not finite"), "{e}");
    restore();
    // features [2, 5, 263]: person 1, frame 2, feature 100; read as a folder and as a file.
    poke(&feats, 263 + 100, 1e38);
    for motion in [dir.join("feats"), feats.clone()] {
        let t = Instant::now();
        let e = render_err(&motion, &dir);
        assert!(e.contains(&feats.display().to_string()) && e.contains("person 1, frame 2, feature 100 is 1.000e38") && e.contains("plausible"), "{e}");
        assert!(t.elapsed() < Duration::from_secs(1));
    }
    restore();
    // state [2, 4]: person 2's x; the heading values need only be finite.
    poke(&state, 4, -2000.0);
    let e = render_err(&feats, &dir);
    assert!(e.contains(&state.display().to_string()) && e.contains("person 2, state value 0 is -2000"), "{e}");
    restore();
    poke(&state, 3, f32::NAN);
    let e = render_err(&dir.join("feats"), &dir);
    assert!(e.contains(&state.display().to_string()) && e.contains("person 1, state value 3 is NaN"), "{e}");
    restore();
    // Feature values in range that walk person 1 off by 900 m per frame.
    let mut a = npy::read(&feats).unwrap();
    for t in 0..5 {
        a.data[t * 263 + 2] = 900.0;
    }
    npy::write(&feats, &a).unwrap();
    let e = render_err(&feats, &dir);
    assert!(e.contains(&format!("joints decoded from {} and {}", feats.display(), state.display())) && e.contains("person 1, frame 3, joint pelvis"), "{e}");
    restore();
    // A BVH frame time that would resample to 1e31 frames.
    let bvh_path = dir.join("person1.bvh");
    let text = std::fs::read_to_string(&bvh_path).unwrap();
    let line = text.lines().find(|l| l.starts_with("Frame Time:")).unwrap();
    std::fs::write(&bvh_path, text.replace(line, "Frame Time: 1e30")).unwrap();
    let e = render_err(&bvh_path, &dir);
    assert!(e.contains(&bvh_path.display().to_string()) && e.contains("Frame Time"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}
