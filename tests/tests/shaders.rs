//! Every WGSL file is used by a kernel, and every kernel's module validates with naga.

use engine::gpu::{all_kernels, SHADER_FILES};

#[test]
fn every_kernel_module_validates_with_naga() {
    for k in all_kernels() {
        let src = k.source();
        let module = naga::front::wgsl::parse_str(&src).unwrap_or_else(|e| panic!("kernel {} ({:?}): {}", k.name, k.files, e.emit_to_string(&src)));
        let mut v = naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::empty());
        v.validate(&module).unwrap_or_else(|e| panic!("kernel {} ({:?}): {}", k.name, k.files, e.emit_to_string(&src)));
        assert!(module.entry_points.iter().any(|e| e.name == k.entry), "kernel {}: no entry point {}", k.name, k.entry);
    }
}

#[test]
fn every_shader_file_is_embedded_and_used() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shaders");
    let mut on_disk: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".wgsl"))
        .collect();
    on_disk.sort();
    let mut embedded: Vec<String> = SHADER_FILES.iter().map(|(n, _)| n.to_string()).collect();
    embedded.sort();
    assert_eq!(on_disk, embedded, "shaders/ and engine's SHADER_FILES disagree");
    let kernels = all_kernels();
    for (name, _) in SHADER_FILES {
        assert!(kernels.iter().any(|k| k.files.contains(name)), "{name} is used by no kernel");
    }
}

#[test]
fn kernels_stay_within_webgpu_default_limits() {
    let limits = engine::gpu::WEBGPU_STORAGE_BUFFERS_PER_STAGE;
    for k in all_kernels() {
        assert!(k.buffers.len() <= limits as usize, "kernel {} binds {} storage buffers", k.name, k.buffers.len());
    }
}
