//! Helpers shared by the integration tests: the shared GPU device, one test per backend
//! ([`test_device!`]), random inputs, the f64 [`oracle`] and the per-tensor tolerance check of
//! DESIGN.md (max|got - want| <= atol + rtol * max|want|), with normalised MSE against the oracle.

pub mod oracle;

use engine::Device;
use std::sync::OnceLock;

/// Makes one test per backend from a body taking `&Device` (candle's `test_device!`):
/// `test_device!(body, body_cpu, body_gpu)` defines the tests `body_cpu`, which runs (and can
/// pass) on a machine without any adapter, and `body_gpu`, which fails there with the hint.
#[macro_export]
macro_rules! test_device {
    ($body:ident, $cpu:ident, $gpu:ident) => {
        #[test]
        fn $cpu() {
            $body(&$crate::cpu());
        }

        #[test]
        fn $gpu() {
            $body(&$crate::gpu());
        }
    };
}

/// The GPU device of this test process (lavapipe on CI). Panics, so the test FAILS, when there
/// is no adapter, saying how to install one.
pub fn gpu() -> Device {
    static GPU: OnceLock<Device> = OnceLock::new();
    GPU.get_or_init(|| {
        // Keep Mesa's shader cache out of the user's home.
        if std::env::var_os("MESA_SHADER_CACHE_DIR").is_none() {
            std::env::set_var("MESA_SHADER_CACHE_DIR", std::env::temp_dir().join("duet-mesa-cache"));
        }
        match Device::gpu() {
            Ok(d) => {
                eprintln!("GPU tests run on: {}", d.describe());
                d
            }
            Err(e) => panic!("GPU test needs an adapter: {e}"),
        }
    })
    .clone()
}

pub fn cpu() -> Device {
    Device::cpu()
}

/// A fresh folder under the system's temp dir, named after the test and this process, removed
/// again when the test ends (also when it fails), so test runs do not pile up folders in /tmp.
pub struct ScratchDir(std::path::PathBuf);

impl ScratchDir {
    pub fn new(name: &str) -> ScratchDir {
        let d = std::env::temp_dir().join(format!("duet-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap_or_else(|e| panic!("cannot create {}: {e}", d.display()));
        ScratchDir(d)
    }
}

impl std::ops::Deref for ScratchDir {
    type Target = std::path::Path;
    fn deref(&self) -> &std::path::Path {
        &self.0
    }
}

impl AsRef<std::path::Path> for ScratchDir {
    fn as_ref(&self) -> &std::path::Path {
        &self.0
    }
}

impl Drop for ScratchDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Deterministic uniform values in [-scale, scale] (xorshift64*).
pub fn random(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E3779B97F4A7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s >> 12;
            s ^= s << 25;
            s ^= s >> 27;
            let r = s.wrapping_mul(0x2545F4914F6CDD1D);
            ((r >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * scale
        })
        .collect()
}

/// Checks max|got - want| <= atol + rtol * max|want| for one tensor, printing the figures.
pub fn assert_close(name: &str, got: &[f32], want: &[f32], atol: f32, rtol: f32) {
    assert_eq!(got.len(), want.len(), "{name}: {} values vs {} expected", got.len(), want.len());
    let scale = want.iter().fold(0f32, |a, &b| a.max(b.abs()));
    let (mut worst, mut at) = (0f32, 0);
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let d = (g - w).abs();
        if d > worst || d.is_nan() {
            worst = if d.is_nan() { f32::INFINITY } else { d };
            at = i;
        }
    }
    let bound = atol + rtol * scale;
    assert!(
        worst <= bound,
        "{name}: max|got - want| = {worst:.3e} at {at} (got {}, want {}) > {bound:.3e} (atol {atol:e} + rtol {rtol:e} * max|want| {scale:.3e})",
        got[at],
        want[at]
    );
}

/// The normalised MSE that f32 results must stay within against the f64 oracle, as ggml's
/// test-backend-ops asserts.
pub const MAX_NMSE: f64 = 1e-7;

/// Checks one tensor against the f64 oracle: max|got - want| <= atol + rtol * max|want| and
/// NMSE = Σ (got - want)² / Σ want² <= [`MAX_NMSE`] (not defined, so not checked, when the
/// oracle is all zeros); prints both figures on failure.
pub fn assert_oracle(name: &str, got: &[f32], want: &[f64], atol: f64, rtol: f64) {
    assert_eq!(got.len(), want.len(), "{name}: {} values vs {} expected", got.len(), want.len());
    let scale = want.iter().fold(0f64, |a, &b| a.max(b.abs()));
    let (mut worst, mut at, mut err2, mut ref2) = (0f64, 0, 0f64, 0f64);
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let d = (g as f64 - w).abs();
        if d > worst || d.is_nan() {
            worst = if d.is_nan() { f64::INFINITY } else { d };
            at = i;
        }
        err2 += d * d;
        ref2 += w * w;
    }
    let nmse = if ref2 > 0.0 { err2 / ref2 } else { 0.0 };
    let bound = atol + rtol * scale;
    let show = || {
        format!(
            "{name}: max|got - want| = {worst:.3e} at {at} (got {}, want {}) vs bound {bound:.3e} (atol {atol:e} + rtol {rtol:e} * max|want| {scale:.3e}); NMSE {nmse:.3e} vs {MAX_NMSE:e}",
            got.get(at).copied().unwrap_or(f32::NAN),
            want.get(at).copied().unwrap_or(f64::NAN)
        )
    };
    assert!(worst <= bound && nmse <= MAX_NMSE && !nmse.is_nan(), "{}", show());
}

/// Sentences whose all-MiniLM-L6-v2 token ids [`check_reference_ids`] knows (the last two: a
/// sentence past [`model::text::MAX_TOKENS`] and its first half).
pub fn reference_sentences() -> Vec<String> {
    let long = "a person walks forward and then turns around and walks back ".repeat(4);
    let start = long[..long.len() / 2].to_string();
    vec!["A man is eating food.".into(), "two people shake hands".into(), long, start]
}

/// Checks a tokenizer's ids for [`reference_sentences`] against the reference (Hugging Face's
/// tokenizer), wherever it runs (natively, or in the web page).
pub fn check_reference_ids(tokenize: &dyn Fn(&str) -> Vec<u32>) {
    use model::text::MAX_TOKENS;
    let s = reference_sentences();
    assert_eq!(tokenize(&s[0]), [101, 1037, 2158, 2003, 5983, 2833, 1012, 102]);
    // No padding from the file's baked-in Fixed(128).
    assert_eq!(tokenize(&s[1]).len(), 6);
    let ids = tokenize(&s[2]);
    assert_eq!(ids.len(), MAX_TOKENS);
    assert_eq!((ids[0], ids[MAX_TOKENS - 1]), (101, 102));
    // The cut keeps the start of the sentence.
    let start = tokenize(&s[3]);
    assert_eq!(ids[..start.len() - 1], start[..start.len() - 1]);
}
