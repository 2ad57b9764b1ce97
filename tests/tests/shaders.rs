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

/// Each KernelDef against its entry point as naga reflects it: binding 0 is a uniform struct of
/// the size of the kernel's params struct, bindings 1..=n are the storage buffers in order,
/// read-only exactly where the definition says `Access::Read`, and the entry point uses no
/// other binding (a mismatch would fail only when the pipeline is made, on a GPU).
#[test]
fn kernel_definitions_match_the_wgsl_bindings() {
    use engine::gpu::Access;
    use naga::{AddressSpace, StorageAccess};
    for k in all_kernels() {
        let src = k.source();
        let module = naga::front::wgsl::parse_str(&src).unwrap();
        let info = naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::empty()).validate(&module).unwrap();
        let mut layouter = naga::proc::Layouter::default();
        layouter.update(module.to_ctx()).unwrap();
        let ep = module.entry_points.iter().position(|e| e.name == k.entry).unwrap();
        let uses = info.get_entry_point(ep);
        let mut bound: Vec<(u32, &naga::GlobalVariable)> = module
            .global_variables
            .iter()
            .filter(|(h, _)| !uses[*h].is_empty())
            .filter_map(|(_, g)| g.binding.as_ref().map(|b| {
                assert_eq!(b.group, 0, "kernel {}: {:?} is not in group 0", k.name, g.name);
                (b.binding, g)
            }))
            .collect();
        bound.sort_by_key(|(b, _)| *b);
        let numbers: Vec<u32> = bound.iter().map(|(b, _)| *b).collect();
        assert_eq!(numbers, (0..=k.buffers.len() as u32).collect::<Vec<_>>(), "kernel {}: the entry point uses bindings {numbers:?}, the definition declares params + {} buffers", k.name, k.buffers.len());
        let (_, params) = bound[0];
        assert_eq!(params.space, AddressSpace::Uniform, "kernel {}: binding 0 ({:?}) is not a uniform", k.name, params.name);
        let size = layouter[params.ty].size as usize;
        assert_eq!(k.params, size, "kernel {}: params struct of {} bytes, WGSL {:?} is {size}", k.name, k.params, params.name);
        for ((binding, g), access) in bound[1..].iter().zip(k.buffers) {
            let AddressSpace::Storage { access: declared } = g.space else { panic!("kernel {}: binding {binding} ({:?}) is not a storage buffer", k.name, g.name) };
            let read_only = !declared.contains(StorageAccess::STORE);
            assert_eq!(read_only, *access == Access::Read, "kernel {}: binding {binding} ({:?}) is {declared:?} in the WGSL, {access:?} in the definition", k.name, g.name);
        }
    }
}
