//! all-MiniLM-L6-v2 on the engine: reference ids and embeddings (checked against two
//! independent implementations), GPU against CPU, padding, errors, and the feature cache.

use duet_tests::*;
use engine::Device;
use model::text::{cache_file, TextEncoder, HIDDEN, MODEL_DIR};
use std::path::PathBuf;
use std::sync::OnceLock;

/// The model folder: $DUET_TEXT_MODEL, or the one scripts/setup.sh fills in the workspace.
fn model_dir() -> PathBuf {
    std::env::var_os("DUET_TEXT_MODEL")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..").join(MODEL_DIR))
}

/// Loads once per backend; a missing model FAILS the test with the setup hint.
fn encoder(gpu_backend: bool) -> &'static TextEncoder {
    static CPU: OnceLock<TextEncoder> = OnceLock::new();
    static GPU: OnceLock<TextEncoder> = OnceLock::new();
    let (cell, dev): (_, fn() -> Device) = if gpu_backend { (&GPU, gpu) } else { (&CPU, cpu) };
    cell.get_or_init(|| TextEncoder::load(&model_dir(), &dev()).unwrap_or_else(|e| panic!("{e}")))
}

fn temp_dir(name: &str) -> ScratchDir {
    ScratchDir::new(&format!("text-{name}"))
}

fn cos(a: &[f32], b: &[f32]) -> f32 {
    let dot = |x: &[f32], y: &[f32]| x.iter().zip(y).map(|(&p, &q)| p as f64 * q as f64).sum::<f64>();
    (dot(a, b) / (dot(a, a) * dot(b, b)).sqrt()) as f32
}

const FOOD: &str = "A man is eating food.";
const BREAD: &str = "A man is eating a piece of bread.";
const PUSHES: &str = "a person pushes the other person";
const PUSHED: &str = "a person is pushed by the other person";
const HANDS: &str = "two people shake hands";

#[test]
fn token_ids_match_the_reference() {
    let enc = encoder(false);
    check_reference_ids(&|s| enc.tokenize(s).unwrap());
}

#[test]
fn embeddings_match_the_reference_on_cpu() {
    let e = encoder(false).encode(&[FOOD, BREAD, PUSHES, PUSHED, HANDS]).unwrap();
    let p = &e.pooled;
    let want = [0.03324157, 0.00440606, -0.00627694, 0.04837871, -0.13870225];
    println!("first values {:?}", &p[0][..5]);
    assert_close("embedding[0][..5]", &p[0][..5], &want, 1e-5, 0.0);
    let norm: f32 = p[0].iter().map(|x| x * x).sum::<f32>().sqrt();
    assert!((norm - 1.0).abs() < 1e-5, "pooled norm {norm}");
    let cases = [(0, 1, 0.7553), (2, 3, 0.9596), (2, 4, 0.4617), (3, 4, 0.4147)];
    for (i, j, want) in cases {
        let c = cos(&p[i], &p[j]);
        println!("cos(s{i}, s{j}) = {c:.5} (reference {want})");
        assert!((c - want).abs() <= 1e-3, "cos(s{i}, s{j}) = {c}, reference {want}");
    }
    assert_eq!(e.lengths[0], 8);
    assert_eq!(e.tokens.shape(), [5, *e.lengths.iter().max().unwrap(), HIDDEN]);
}

#[test]
fn encoder_matches_the_cpu_on_gpu() {
    let sentences = [FOOD, BREAD, PUSHES, PUSHED, HANDS, "a person kicks the other person in the leg"];
    let c = encoder(false).encode(&sentences).unwrap();
    let g = encoder(true).encode(&sentences).unwrap();
    assert_eq!(g.lengths, c.lengths);
    assert_eq!(g.valid.to_vec(), c.valid.to_vec());
    assert_close("token features", &g.tokens.to_vec(), &c.tokens.to_vec(), 1e-6, 1e-4);
    for (i, (pg, pc)) in g.pooled.iter().zip(&c.pooled).enumerate() {
        assert_close(&format!("pooled[{i}]"), pg, pc, 1e-6, 1e-4);
    }
}

fn a_padded_batch_equals_one_sentence_at_a_time(dev: &Device) {
    let enc = encoder(dev.is_gpu());
    let sentences = [HANDS, BREAD, PUSHES];
    let batch = enc.encode(&sentences).unwrap();
    let rows = batch.token_rows();
    // Padded rows are zeroed, so text cross-attention never sees stale values.
    let all = batch.tokens.to_vec();
    let len = batch.tokens.dim(1);
    assert!(all[batch.lengths[0] * HIDDEN..len * HIDDEN].iter().all(|&x| x == 0.0));
    for (i, s) in sentences.iter().enumerate() {
        let one = enc.encode(&[s]).unwrap();
        let name = format!("{} sentence {i}", dev.describe());
        assert_close(&format!("{name} tokens"), &rows[i], &one.token_rows()[0], 1e-6, 1e-4);
        assert_close(&format!("{name} pooled"), &batch.pooled[i], &one.pooled[0], 1e-6, 1e-5);
    }
}
test_device!(a_padded_batch_equals_one_sentence_at_a_time, a_padded_batch_equals_one_sentence_at_a_time_cpu, a_padded_batch_equals_one_sentence_at_a_time_gpu);

#[test]
fn a_batch_of_several_chunks_equals_one_sentence_at_a_time() {
    // Over 128 sentences run in chunks, all padded to the longest sentence (the last one).
    let enc = encoder(false);
    let mut sentences: Vec<String> = (0..128).map(|i| format!("person {i}")).collect();
    sentences.push(BREAD.to_string());
    let refs: Vec<&str> = sentences.iter().map(String::as_str).collect();
    let batch = enc.encode(&refs).unwrap();
    assert_eq!(batch.tokens.shape(), [129, batch.lengths[128], HIDDEN]);
    let rows = batch.token_rows();
    for i in [0, 127, 128] {
        let one = enc.encode(&[refs[i]]).unwrap();
        assert_close(&format!("sentence {i} tokens"), &rows[i], &one.token_rows()[0], 1e-6, 1e-4);
        assert_close(&format!("sentence {i} pooled"), &batch.pooled[i], &one.pooled[0], 1e-6, 1e-5);
    }
}

#[test]
fn a_missing_folder_says_to_run_setup() {
    let dir = temp_dir("missing").join("nowhere");
    let err = TextEncoder::load(&dir, &cpu()).err().expect("loading from a missing folder must fail").to_string();
    assert!(err.contains(&dir.display().to_string()) && err.contains("scripts/setup.sh"), "{err}");
}

#[test]
fn a_corrupt_model_file_is_named_with_the_fix() {
    let dir = temp_dir("corrupt");
    for f in ["tokenizer.json", "config.json"] {
        std::fs::copy(model_dir().join(f), dir.join(f)).unwrap();
    }
    let weights = dir.join("model.safetensors");
    std::fs::write(&weights, b"not a safetensors file").unwrap();
    let err = TextEncoder::load(&dir, &cpu()).err().expect("a corrupt model must fail").to_string();
    assert!(err.contains(&weights.display().to_string()) && err.contains("scripts/setup.sh"), "{err}");

    // A valid file lacking the encoder's tensors: the error names the first one missing.
    let bias = [0u8; 4 * HIDDEN];
    let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![HIDDEN], &bias).unwrap();
    safetensors::serialize_to_file([("embeddings.LayerNorm.bias", view)], None, &weights).unwrap();
    let err = TextEncoder::load(&dir, &cpu()).err().expect("an incomplete model must fail").to_string();
    assert!(err.contains("embeddings.word_embeddings.weight") && err.contains("scripts/setup.sh"), "{err}");
}

#[test]
fn the_feature_cache_is_computed_once_and_reused() {
    let enc = encoder(false);
    let dir = temp_dir("cache");
    let path = cache_file(&dir);
    let first = enc.cached_features(&path, &[PUSHES, PUSHED, PUSHES]).unwrap();
    assert_eq!(first.computed, 2);
    assert!(path.is_file());
    let direct = enc.encode(&[PUSHES, PUSHED]).unwrap();
    let rows = direct.token_rows();
    for (i, f) in first.features[..2].iter().enumerate() {
        assert_eq!(f.len, direct.lengths[i]);
        assert_close("cached tokens", &f.tokens, &rows[i], 1e-6, 1e-5);
        assert_close("cached pooled", &f.pooled, &direct.pooled[i], 1e-6, 1e-5);
    }
    assert_eq!(first.features[2], first.features[0]);

    // Reused from the file, and only the new sentence is encoded.
    let again = enc.cached_features(&path, &[PUSHED, PUSHES]).unwrap();
    assert_eq!(again.computed, 0);
    assert_eq!(again.features, [first.features[1].clone(), first.features[0].clone()]);
    let more = enc.cached_features(&path, &[HANDS, PUSHES]).unwrap();
    assert_eq!(more.computed, 1);
    assert_eq!(more.features[1], first.features[0]);
    assert_eq!(enc.cached_features(&path, &[HANDS, PUSHED]).unwrap().computed, 0);

    // A corrupt cache is rebuilt, not trusted.
    std::fs::write(&path, b"garbage").unwrap();
    let rebuilt = enc.cached_features(&path, &[PUSHES]).unwrap();
    assert_eq!((rebuilt.computed, &rebuilt.features[0]), (1, &first.features[0]));
}
