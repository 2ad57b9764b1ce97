//! `engine-cli data probe`: the linear probe learns the classes of a small synthetic set, falls
//! to chance when the test labels are shuffled, and refuses a set without a val split.

use model::motion::dataset;
use model::motion::probe;
use model::motion::synth::{self, SynthConfig};

fn temp_dir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("duet-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn the_probe_learns_the_classes_and_falls_to_chance_on_shuffled_labels() {
    let d = temp_dir("probe");
    synth::write_dataset(&d, &SynthConfig { counts: [520, 104, 156], seed: 5 }, false).unwrap();
    let r = probe::run(&d).unwrap();
    assert_eq!((r.train_samples, r.val_samples, r.test_samples), (520, 104, 156));
    assert_eq!(r.classes.len(), 26);
    assert_eq!(r.classes.iter().map(|c| c.test_samples).sum::<usize>(), 156);
    // 26 classes: chance is 4%; 20 training samples per class already tell most apart.
    assert!(r.test_accuracy > 0.4 && r.test_accuracy < 1.0, "{r:?}");
    let errors: usize = r.confusions.iter().map(|c| c.2).sum();
    assert!(errors > 0 && errors <= 156 - (r.test_accuracy * 156.0).round() as usize, "{:?}", r.confusions);

    // The same samples with the test labels shuffled among themselves: about chance.
    let mut m = dataset::read_manifest(&d).unwrap();
    let test: Vec<usize> = (0..m.samples.len()).filter(|&i| m.samples[i].split == "test").collect();
    let ids: Vec<usize> = test.iter().map(|&i| m.samples[i].class_id).collect();
    for (k, &i) in test.iter().enumerate() {
        m.samples[i].class_id = ids[(k * 7 + 3) % ids.len()];
    }
    std::fs::write(d.join("manifest.json"), serde_json::to_string(&m).unwrap()).unwrap();
    let shuffled = probe::run(&d).unwrap();
    assert!(shuffled.test_accuracy < 0.15, "shuffled labels: {}", shuffled.test_accuracy);
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn a_set_without_a_val_split_is_refused() {
    let d = temp_dir("probe-noval");
    synth::write_dataset(&d, &SynthConfig { counts: [52, 0, 26], seed: 5 }, false).unwrap();
    let e = probe::run(&d).unwrap_err().to_string();
    assert!(e.contains("val") && e.contains(&d.display().to_string()), "{e}");
    let _ = std::fs::remove_dir_all(&d);
}
