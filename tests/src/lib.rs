//! Helpers shared by the integration tests: the shared GPU device, random inputs and the
//! per-tensor tolerance check of DESIGN.md (max|gpu - cpu| <= atol + rtol * max|cpu|).

use engine::Device;
use std::sync::OnceLock;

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
