//! The pair frame that the model learns placement in: the two roots at (∓d/2, 0), the whole pair
//! moved rigidly, the same result wherever the pair stood, and a norm.json from before it refused.

use glam::DVec3;
use model::motion::classes::NUM_CLASSES;
use model::motion::features::{decode, pair_frame, state_yaw, STATE_DIM};
use model::motion::{normalize, synth};

type State = [f32; STATE_DIM];

/// An angle wrapped to (-π, π].
fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    a - t * ((a + std::f64::consts::PI) / t).ceil() + t
}

/// Each person's facing relative to the other: the signed angle from its heading to the
/// direction of the other's root.
fn facing(states: &[State; 2]) -> [f64; 2] {
    [0, 1].map(|p| {
        let (me, other) = (states[p], states[1 - p]);
        let towards = (other[0] as f64 - me[0] as f64).atan2(other[1] as f64 - me[1] as f64);
        wrap(towards - state_yaw(&me))
    })
}

/// `states` moved by a turn about +y and a shift.
fn moved(states: &[State; 2], turn: f64, shift: (f64, f64)) -> [State; 2] {
    let (c, s) = (turn.cos(), turn.sin());
    states.map(|st| {
        let (x, z) = (st[0] as f64, st[1] as f64);
        let yaw = state_yaw(&st) + turn;
        [(x * c + z * s + shift.0) as f32, (z * c - x * s + shift.1) as f32, yaw.cos() as f32, yaw.sin() as f32]
    })
}

#[test]
fn the_roots_land_on_the_x_axis_and_the_facings_are_kept() {
    for class in 0..NUM_CLASSES {
        let st = synth::make_sample(5, 0, class).unwrap().arrays.state;
        let d = ((st[0][0] - st[1][0]) as f64).hypot((st[0][1] - st[1][1]) as f64);
        let pf = pair_frame(&st);
        for (p, sign) in [(0, -1.0), (1, 1.0)] {
            assert!((pf[p][0] as f64 - sign * d / 2.0).abs() < 1e-5, "class {class}: person {p} at x {} (d {d})", pf[p][0]);
            assert!(pf[p][1].abs() < 1e-5, "class {class}: person {p} at z {}", pf[p][1]);
            assert!(((pf[p][2] as f64).hypot(pf[p][3] as f64) - 1.0).abs() < 1e-5, "the heading stays a unit (cos, sin)");
        }
        for (a, b) in facing(&st).iter().zip(facing(&pf)) {
            assert!(wrap(a - b).abs() < 1e-4, "class {class}: facing {a} became {b}");
        }
    }
}

#[test]
fn the_frame_does_not_depend_on_where_the_pair_stood() {
    let st = synth::make_sample(5, 0, 3).unwrap().arrays.state;
    let pf = pair_frame(&st);
    for (turn, shift) in [(0.7, (3.0, -2.0)), (-2.9, (-0.4, 5.5)), (std::f64::consts::PI, (0.0, 0.0))] {
        let again = pair_frame(&moved(&st, turn, shift));
        for (a, b) in pf.iter().flatten().zip(again.iter().flatten()) {
            assert!((a - b).abs() < 1e-4, "turn {turn} shift {shift:?}: {pf:?} against {again:?}");
        }
    }
    // Already in the pair frame, it stays where it is.
    for (a, b) in pf.iter().flatten().zip(pair_frame(&pf).iter().flatten()) {
        assert!((a - b).abs() < 1e-5);
    }
}

#[test]
fn the_whole_pair_moves_rigidly() {
    // Every distance between a joint of one person and a joint of the other is kept, at every frame.
    let s = synth::make_sample(5, 0, 7).unwrap();
    let pf = pair_frame(&s.arrays.state);
    let world = [0, 1].map(|p| decode(&s.arrays.features[p], &s.arrays.state[p]));
    let paired = [0, 1].map(|p| decode(&s.arrays.features[p], &pf[p]));
    let mut worst: f64 = 0.0;
    for f in (0..world[0].len()).step_by(7) {
        for j in 0..22 {
            for k in 0..22 {
                let a: DVec3 = world[0][f][j] - world[1][f][k];
                let b: DVec3 = paired[0][f][j] - paired[1][f][k];
                worst = worst.max((a.length() - b.length()).abs());
            }
        }
    }
    assert!(worst < 1e-4, "a distance between the persons changed by {worst} m");
}

#[test]
fn coinciding_roots_put_person_one_facing_along_x() {
    let yaw: f64 = 2.2;
    let st = [[0.3, -1.0, yaw.cos() as f32, yaw.sin() as f32], [0.3, -1.0, 1.0, 0.0]];
    let pf = pair_frame(&st);
    assert!(pf[0][0].abs() < 1e-6 && pf[0][1].abs() < 1e-6);
    assert!((state_yaw(&pf[0]) - std::f64::consts::FRAC_PI_2).abs() < 1e-5, "person 1's heading {}", state_yaw(&pf[0]));
}

#[test]
fn a_norm_json_from_before_the_pair_frame_is_refused() {
    let dir = std::env::temp_dir().join(format!("duet-pair-frame-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let norm = normalize::Norm {
        feature_mean: vec![0.0; 263],
        feature_std: vec![1.0; 263],
        state_mean: vec![0.0; 4],
        state_std: vec![1.0; 4],
        pair_frame: true,
        std_floor: 0.01,
        train_samples: 1,
        train_frames: 1,
        dataset_hash: "h".into(),
    };
    let mut old = serde_json::to_value(&norm).unwrap();
    old.as_object_mut().unwrap().remove("pair_frame");
    std::fs::write(dir.join("norm.json"), old.to_string()).unwrap();
    let err = format!("{:#}", normalize::read(&dir).unwrap_err());
    assert!(err.contains("norm.json") && err.contains("engine-cli data normalize"), "{err}");
    std::fs::write(dir.join("norm.json"), serde_json::to_string(&norm).unwrap()).unwrap();
    assert_eq!(normalize::read(&dir).unwrap(), norm);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn placing_a_pair_by_one_person_moves_it_rigidly() {
    // How a completion goes back to where the given clip stands: person k lands exactly on the
    // target, and the pair keeps its shape (the same pair frame).
    for class in [0, 7, 12] {
        let st = synth::make_sample(6, 0, class).unwrap().arrays.state;
        for (k, target) in [(0, [2.5f32, -1.0, 0.6, -0.8]), (1, [-0.3, 4.0, -1.0, 0.0])] {
            let placed = model::motion::features::place_pair(&st, k, &target);
            assert_eq!(placed[k], target);
            for (a, b) in pair_frame(&st).iter().flatten().zip(pair_frame(&placed).iter().flatten()) {
                assert!((a - b).abs() < 1e-5, "class {class}, person {k}: pair frame {:?} became {:?}", pair_frame(&st), pair_frame(&placed));
            }
        }
        // Placing a person where it already stands changes nothing.
        let same = model::motion::features::place_pair(&st, 1, &st[1]);
        assert!(same.iter().flatten().zip(st.iter().flatten()).all(|(a, b)| (a - b).abs() < 1e-5), "{same:?} vs {st:?}");
    }
}
