//! `engine-cli quality`'s figures: right on motion whose answers are known (the synthetic data,
//! a jittered copy of it, a hand-placed pair), and the whole command on a tiny trained model.

use glam::DVec3;
use model::motion::features::{decode, encode};
use model::motion::skeleton::Pose;
use model::motion::synth;
use model::quality::{measure_one, QualityArgs};
use model::sample::GenerationArgs;

fn encoded(joints: &[Vec<Pose>; 2]) -> ([Vec<[f32; 263]>; 2], [[f32; 4]; 2]) {
    let (a, b) = (encode(&joints[0]).unwrap(), encode(&joints[1]).unwrap());
    ([a.features, b.features], [a.state, b.state])
}

#[test]
fn clean_motion_has_rigid_bones_and_jitter_raises_acceleration_and_spread() {
    let s = synth::make_sample(2, 0, 5).unwrap();
    let (feats, state) = encoded(&s.arrays.joints);
    let clean = measure_one(&feats, &state);
    assert!(clean.bone_spread_mean < 1e-4 && clean.fit_residual < 1e-4, "{clean:?}");
    assert!(clean.joint_accel > 0.1 && clean.joint_accel < 10.0 && clean.joint_speed > 0.01, "{clean:?}");
    // 2 cm of jitter per joint and frame: at 20 fps that is metres per second squared.
    let mut r = 9u64;
    let mut jitter = || {
        r = r.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((r >> 33) as f64 / (1u64 << 31) as f64 - 0.5) * 0.04
    };
    let shaky: [Vec<Pose>; 2] = std::array::from_fn(|p| s.arrays.joints[p].iter().map(|pose| pose.map(|v| v + DVec3::new(jitter(), jitter(), jitter()))).collect());
    let (feats, state) = encoded(&shaky);
    let rough = measure_one(&feats, &state);
    assert!(rough.joint_accel > 5.0 * clean.joint_accel, "jitter: acceleration {} vs {}", rough.joint_accel, clean.joint_accel);
    assert!(rough.bone_spread_mean > 0.01 && rough.fit_residual > 0.002, "{rough:?}");
}

#[test]
fn placement_figures_follow_the_states() {
    // Two persons standing still 2 m apart on x; person 1 faces +x (towards person 2), person 2
    // faces +z (90 degrees away from person 1).
    let stand = synth::make_sample(1, 0, 9).unwrap().arrays.joints[0][0];
    let facing = DVec3::Y.cross((stand[2] - stand[1]) + (stand[17] - stand[16])).normalize();
    let place = |yaw: f64, x: f64| -> Vec<Pose> {
        let turn = glam::DQuat::from_rotation_arc(facing, DVec3::new(yaw.sin(), 0.0, yaw.cos()));
        let pose = stand.map(|v| turn * (v - DVec3::new(stand[0].x, 0.0, stand[0].z)) + DVec3::new(x, 0.0, 0.0));
        vec![pose; 20]
    };
    let joints = [place(std::f64::consts::FRAC_PI_2, 0.0), place(0.0, 2.0)];
    let (feats, state) = encoded(&joints);
    let f = measure_one(&feats, &state);
    assert!((f.start_distance - 2.0).abs() < 1e-3, "{f:?}");
    assert!((f.facing_deg - 45.0).abs() < 1.0, "facing 0 and 90 degrees average to 45: {f:?}");
    assert_eq!(f.interpenetration, 0.0);
    assert!(f.joint_speed < 1e-4 && f.foot_skate < 1e-4, "{f:?}");
    // The same pair 5 cm apart: every frame interpenetrates.
    let close = [place(std::f64::consts::FRAC_PI_2, 0.0), place(0.0, 0.05)];
    let (feats, state) = encoded(&close);
    assert_eq!(measure_one(&feats, &state).interpenetration, 1.0);
    assert!(decode(&feats[0], &state[0]).len() == 20);
}

#[test]
fn quality_runs_on_a_trained_model_and_reports_every_class_it_sampled() {
    let root = std::env::temp_dir().join(format!("duet-quality-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let data = root.join("data");
    synth::write_dataset(&data, &synth::SynthConfig { counts: [6, 1, 30], seed: 4 }, false).unwrap();
    let run = root.join("run");
    model::train::run(model::train::TrainArgs { config: "tiny".into(), steps: 2, batch: 2, val_every: 0, ckpt_every: 2, ..model::train::TrainArgs::with_defaults(&data, &run) }).unwrap();
    let args = QualityArgs { checkpoint: run.clone(), data: data.clone(), samples: 8, classes: vec![], sampling: GenerationArgs::ddim(4, 3), json: true };
    let r = model::quality::report(&args).unwrap();
    assert_eq!(r.overall.generated.count, 8);
    assert_eq!(r.overall.data.count, 30, "the data's figures cover the whole test split");
    assert_eq!(r.classes.iter().map(|c| c.generated.count).sum::<usize>(), 8);
    // 8 items spread over the classes: 8 classes of one each.
    assert!(r.classes.len() == 8 && r.classes.iter().all(|c| c.generated.count == 1), "{:?}", r.classes.iter().map(|c| (&c.class, c.generated.count)).collect::<Vec<_>>());
    assert!(r.overall.data.bone_spread_max < 1e-4 && r.overall.data.joint_accel > 0.1);
    // An untrained model's motion is nothing like the data.
    assert!(r.overall.generated.bone_spread_mean > 10.0 * r.overall.data.bone_spread_mean);
    // Real motion (the train split's items of the class) scores a placement gap of its own.
    let real = r.placement_of_real_motion;
    assert!(real.worst_distance_gap > 0.0 && real.worst_distance_gap < 3.0 && real.mean_facing_gap.is_finite(), "{real:?}");

    // --classes: only those classes' items, generated and in the data's figures.
    let two: Vec<String> = r.classes[..2].iter().map(|c| c.class.clone()).collect();
    let some = model::quality::report(&QualityArgs { samples: 4, classes: two.clone(), ..args.clone() }).unwrap();
    assert_eq!(some.classes.iter().map(|c| c.class.clone()).collect::<Vec<_>>(), two);
    assert_eq!(some.overall.generated.count, 4);
    assert_eq!(some.overall.data.count, some.classes.iter().map(|c| c.data.count).sum::<usize>(), "the data's figures cover those classes only");
    let err = model::quality::report(&QualityArgs { classes: vec!["dancing".into()], ..args.clone() }).unwrap_err().to_string();
    assert!(err.contains("'dancing'"), "{err}");

    // More samples than test items: the items repeat, each class as often as the round robin says.
    let more = model::quality::report(&QualityArgs { samples: 70, ..args }).unwrap();
    assert_eq!(more.overall.generated.count, 70);
    let counts: Vec<usize> = more.classes.iter().map(|c| c.generated.count).collect();
    assert!(counts.iter().max().unwrap() - counts.iter().min().unwrap() <= 1, "{counts:?}");
    let _ = std::fs::remove_dir_all(&root);
}
