//! The evaluators on the GPU give the CPU's logits, features and training gradients.

use duet_tests::{assert_close, cpu, gpu};
use engine::{Device, Tape};
use model::eval::evaluator::{EvalConfig, Evaluator, Kind};
use model::motion::normalize::Norm;
use model::motion::synth;
use model::sample::Generated;

/// Three synthetic pairs of different lengths and a normalisation that is not the identity.
fn pairs() -> (Vec<Generated>, Norm) {
    let pairs: Vec<Generated> = [3, 12, 20]
        .iter()
        .map(|&class| {
            let s = synth::make_sample(4, 0, class).unwrap();
            Generated { features: s.arrays.features, state: s.arrays.state }
        })
        .collect();
    let norm = Norm {
        feature_mean: (0..263).map(|i| (i % 7) as f32 * 0.01).collect(),
        feature_std: (0..263).map(|i| 0.5 + (i % 5) as f32 * 0.1).collect(),
        state_mean: vec![0.0; 4],
        state_std: vec![1.0; 4],
        pair_frame: true,
        std_floor: 0.01,
        train_samples: 1,
        train_frames: 1,
        dataset_hash: "test".into(),
    };
    (pairs, norm)
}

/// Features, logits and the gradient of a fixed loss on the input layer, on `dev`.
fn run(dev: &Device, kind: Kind) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let ev = Evaluator::build(dev, kind, &EvalConfig::named("tiny").unwrap());
    ev.params.init(dev, 9, true);
    let (pairs, norm) = pairs();
    let refs: Vec<&Generated> = pairs.iter().collect();
    let tape = Tape::new(dev);
    let v = ev.params.bind(&tape);
    let (feats, logits) = ev.forward(&tape, &v, &ev.batch(&refs, &norm));
    let labels: Vec<u32> = (0..refs.len() as u32).map(|i| i % kind.outputs() as u32).collect();
    let loss = tape.sum_all(&tape.cross_entropy(&logits, &dev.ids(&labels)));
    let grads = tape.backward(&loss);
    let input_grad = grads.get(&v[0]).expect("the input layer gets a gradient").to_vec();
    (feats.value().to_vec(), logits.value().to_vec(), input_grad)
}

#[test]
fn evaluators_give_the_cpu_results_on_the_gpu() {
    let (c, g) = (cpu(), gpu());
    for kind in Kind::ALL {
        let (fc, lc, gc) = run(&c, kind);
        let (fg, lg, gg) = run(&g, kind);
        assert_close(&format!("{} features", kind.name()), &fg, &fc, 1e-4, 1e-3);
        assert_close(&format!("{} logits", kind.name()), &lg, &lc, 1e-4, 1e-3);
        assert_close(&format!("{} input-layer gradient", kind.name()), &gg, &gc, 1e-4, 1e-3);
        assert!(lc.iter().any(|x| x.abs() > 1e-3), "{}: logits all zero", kind.name());
    }
}
