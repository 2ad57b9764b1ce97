//! The shipped default model (weights/default): it loads, as stored (F16), and samples motion
//! that moves like the data on both backends — smooth, skeleton-true, the two persons apart.

use duet_tests::*;
use engine::Device;
use model::denoiser::Arch;
use model::diffusion::{Diffusion, Sampler};
use model::quality::measure_one;
use model::sample::{self, Options, Wanted};
use model::text::TextEncoder;

fn the_default_model_samples_smooth_well_placed_motion(dev: &Device) {
    let path = sample::default_model().unwrap_or_else(|e| panic!("{e}"));
    let (m, norm, cond_drop) = sample::load_model(dev, &path).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
    assert!(m.arch == Arch::Twin && m.cfg.name == "small", "{}: a {} {} model, not the twin small", path.display(), m.arch, m.cfg.name);
    assert!(cond_drop > 0.0, "the default model must be trained with --cond-drop so that --guidance works");
    let enc = TextEncoder::load(&model::train::default_text_model(), &Device::cpu()).unwrap_or_else(|e| panic!("{e}"));
    let e = enc.encode(&["a person pushes the other person", "a person is pushed by the other person"]).unwrap();
    let feats = e.into_features();
    let wanted: Vec<Wanted> = (0..4).map(|_| Wanted { texts: vec![&feats[0], &feats[1]], frames: 60, given: None }).collect();
    let opts = Options { seed: 0, sampler: Sampler::Ddim { steps: 50 }, guidance: None, batch: 4, passes: 1 };
    let out = sample::generate(&m, &Diffusion::new(dev), &norm, &wanted, &opts).unwrap();
    for (k, g) in out.iter().enumerate() {
        let q = measure_one(&g.features, &g.state);
        let what = format!("{} push {k}: acceleration {:.2} m/s², bone spread {:.3}, start distance {:.2} m", dev.describe(), q.joint_accel, q.bone_spread_mean, q.start_distance);
        eprintln!("{what}");
        // The data: 1.25 m/s², 0, 1.31 m for push (min 0.82 over all classes); a model that
        // leaves noise in the output is at ~100 m/s², one that ignores the placement at ~0.3 m.
        assert!(q.joint_accel < 6.0 && q.bone_spread_mean < 0.1, "{what}: not smooth, skeleton-true motion");
        assert!((0.6..2.5).contains(&q.start_distance), "{what}: the two persons are not placed apart as in the data");
    }
}
test_device!(the_default_model_samples_smooth_well_placed_motion, the_default_model_samples_smooth_well_placed_motion_cpu, the_default_model_samples_smooth_well_placed_motion_gpu);

#[test]
fn the_default_model_swaps_roles_with_the_actor_person() {
    // The test: push, kick and give something, seeds 0-9, the active sentence on person 1
    // and then on person 2; the shipped role evaluator (trained on the data's true actor slots,
    // not the generator) must find the named actor in at least 8 of 10 per class and direction.
    let args = model::eval::role_swap::RoleSwapArgs {
        checkpoint: None,
        evaluator: None,
        classes: vec!["push".into(), "kick".into(), "give something".into()],
        seeds: 10,
        frames: 60,
        sampling: model::sample::GenerationArgs::ddim(50, 10),
    };
    let rates = model::eval::role_swap::swap_rates(&args).unwrap_or_else(|e| panic!("{e:#}"));
    assert_eq!(rates.len(), 3);
    for r in &rates {
        eprintln!("{}: actor = 1 found in {}/10, actor = 2 in {}/10", r.class, r.found_as_1, r.found_as_2);
    }
    for r in &rates {
        assert!(r.found_as_1 >= 8 && r.found_as_2 >= 8, "{}: the named actor acts in {}/10 (person 1) and {}/10 (person 2) seeds, fewer than 8", r.class, r.found_as_1, r.found_as_2);
    }
}
