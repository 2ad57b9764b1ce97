//! Checkpoints: bit-exact round trip through the run-directory layout, path resolution, and
//! clear errors for truncated or mismatched files.

use duet_tests::*;
use engine::checkpoint::{read_safetensors, resolve_checkpoint, save_checkpoint, write_safetensors, Metadata};
use engine::optim::{AdamConfig, AdamW};
use engine::{Device, Tensor};

fn tmp(name: &str) -> ScratchDir {
    ScratchDir::new(&format!("ckpt-{name}"))
}

fn named(dev: &Device) -> Vec<(String, Tensor)> {
    vec![
        ("blocks.0.self_attn.q.weight".to_string(), dev.tensor(&[3, 5], &random(15, 1, 1.0))),
        ("blocks.0.self_attn.q.bias".to_string(), dev.tensor(&[5], &random(5, 2, 1.0))),
        ("motion_out.weight".to_string(), dev.tensor(&[5, 2], &[f32::MIN_POSITIVE, -0.0, 1e-30, f32::MAX, 3.25, -7.5, 0.1, 0.2, 0.3, 1.0 / 3.0])),
    ]
}

fn round_trip_is_bit_exact(dev: &Device) {
    let run = tmp(if dev.is_gpu() { "rt-gpu" } else { "rt-cpu" });
    let params = named(dev);
    let tensors: Vec<Tensor> = params.iter().map(|(_, t)| t.clone()).collect();
    let mut opt = AdamW::new(dev, &tensors, AdamConfig::default());
    let grads: Vec<Option<Tensor>> = tensors.iter().map(|t| Some(dev.tensor(t.shape(), &random(t.numel(), 7, 1.0)))).collect();
    opt.update(dev, &grads, 1e-3);
    let mut meta = Metadata::new();
    meta.insert("arch".into(), "twin".into());
    let refs: Vec<(String, &Tensor)> = params.iter().map(|(n, t)| (n.clone(), t)).collect();
    let moments: Vec<(String, &Tensor)> = params.iter().zip(&opt.m).map(|((n, _), m)| (format!("adam.m.{n}"), m)).collect();
    let mut tmeta = Metadata::new();
    tmeta.insert("step".into(), opt.step.to_string());
    let paths = save_checkpoint(&run, 1, &refs, &meta, &moments, &tmeta).unwrap();
    assert_eq!(std::fs::read_to_string(run.join("latest")).unwrap().trim(), "ckpt-1");
    // Every accepted form of the path resolves to the same files.
    assert_eq!(resolve_checkpoint(&run).unwrap(), paths);
    assert_eq!(resolve_checkpoint(&paths.dir).unwrap(), paths);
    assert_eq!(resolve_checkpoint(&paths.model).unwrap(), paths);
    // Load into fresh tensors: bits equal.
    let fresh: Vec<(String, Tensor)> = params.iter().map(|(n, t)| (n.clone(), dev.zeros(t.shape()))).collect();
    let file = read_safetensors(&paths.model).unwrap();
    assert_eq!(file.metadata.get("arch").map(String::as_str), Some("twin"));
    file.load_into(dev, &fresh, false).unwrap();
    for ((n, a), (_, b)) in params.iter().zip(&fresh) {
        let (x, y) = (a.to_vec(), b.to_vec());
        assert!(x.iter().zip(&y).all(|(p, q)| p.to_bits() == q.to_bits()), "{n} differs after the round trip");
    }
    let train = read_safetensors(&paths.train).unwrap();
    assert_eq!(train.metadata.get("step").map(String::as_str), Some("1"));
    let m0 = train.get("adam.m.motion_out.weight").unwrap().1.to_vec();
    assert_eq!(m0.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), opt.m[2].to_vec().iter().map(|v| v.to_bits()).collect::<Vec<_>>());
    // A later checkpoint moves `latest`; the earlier one stays.
    save_checkpoint(&run, 2, &refs, &meta, &moments, &tmeta).unwrap();
    assert_eq!(resolve_checkpoint(&run).unwrap().dir, run.join("ckpt-2"));
    assert!(run.join("ckpt-1/model.safetensors").is_file());
}
test_device!(round_trip_is_bit_exact, round_trip_is_bit_exact_cpu, round_trip_is_bit_exact_gpu);

#[test]
fn bad_checkpoints_give_clear_errors() {
    let dev = cpu();
    let dir = tmp("bad");
    let params = named(&dev);
    let refs: Vec<(String, &Tensor)> = params.iter().map(|(n, t)| (n.clone(), t)).collect();
    let path = dir.join("model.safetensors");
    write_safetensors(&path, &refs, &Metadata::new()).unwrap();

    // Truncated file.
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.join("cut.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() - 9]).unwrap();
    let e = read_safetensors(&cut).err().expect("a truncated file must not load").to_string();
    assert!(e.contains("cut.safetensors") && e.contains("truncated"), "unclear: {e}");

    // Shape mismatch names the tensor.
    let file = read_safetensors(&path).unwrap();
    let mut wrong: Vec<(String, Tensor)> = params.iter().map(|(n, t)| (n.clone(), dev.zeros(t.shape()))).collect();
    wrong[1].1 = dev.zeros(&[6]);
    let e = file.load_into(&dev, &wrong, false).unwrap_err().to_string();
    assert!(e.contains("blocks.0.self_attn.q.bias") && e.contains("[5]") && e.contains("[6]"), "unclear: {e}");

    // A missing tensor, and an unknown one, are errors unless partial loading is asked for.
    let mut more: Vec<(String, Tensor)> = params.iter().map(|(n, t)| (n.clone(), dev.zeros(t.shape()))).collect();
    more.push(("blocks.0.motion_cross_attn.q.weight".into(), dev.zeros(&[3, 3])));
    let e = file.load_into(&dev, &more, false).unwrap_err().to_string();
    assert!(e.contains("blocks.0.motion_cross_attn.q.weight") && e.contains("missing"), "unclear: {e}");
    assert_eq!(file.load_into(&dev, &more, true).unwrap().len(), 3);
    let fewer = &more[..2];
    let e = file.load_into(&dev, fewer, false).unwrap_err().to_string();
    assert!(e.contains("motion_out.weight") && e.contains("unexpected"), "unclear: {e}");

    // Not a checkpoint at all.
    let e = resolve_checkpoint(&dir.join("nope")).unwrap_err().to_string();
    assert!(e.contains("nope") && e.contains("no such checkpoint"), "unclear: {e}");
}

#[test]
fn an_interrupted_save_keeps_the_previous_checkpoint() {
    let dev = cpu();
    let run = tmp("interrupt");
    let params = named(&dev);
    let refs: Vec<(String, &Tensor)> = params.iter().map(|(n, t)| (n.clone(), t)).collect();
    save_checkpoint(&run, 10, &refs, &Metadata::new(), &[], &Metadata::new()).unwrap();
    // A crash mid-save leaves only a .partial directory behind; `latest` still names ckpt-10.
    std::fs::create_dir_all(run.join("ckpt-20.partial")).unwrap();
    std::fs::write(run.join("ckpt-20.partial/model.safetensors"), b"half").unwrap();
    assert_eq!(resolve_checkpoint(&run).unwrap().dir, run.join("ckpt-10"));
    // The next save of that step replaces the leftovers.
    save_checkpoint(&run, 20, &refs, &Metadata::new(), &[], &Metadata::new()).unwrap();
    assert!(!run.join("ckpt-20.partial").exists());
    read_safetensors(&resolve_checkpoint(&run).unwrap().model).unwrap();
}

#[test]
fn saving_a_step_again_replaces_it() {
    let dev = cpu();
    let run = tmp("resave");
    let first = named(&dev);
    let refs: Vec<(String, &Tensor)> = first.iter().map(|(n, t)| (n.clone(), t)).collect();
    save_checkpoint(&run, 5, &refs, &Metadata::new(), &refs, &Metadata::new()).unwrap();
    // Leftovers of a save of step 5 that crashed after the new files were in place.
    std::fs::create_dir_all(run.join("ckpt-5.old")).unwrap();
    std::fs::write(run.join("ckpt-5.old/model.safetensors"), b"stale").unwrap();
    std::fs::create_dir_all(run.join("ckpt-5.partial")).unwrap();
    let second: Vec<(String, Tensor)> = first.iter().map(|(n, t)| (n.clone(), dev.tensor(t.shape(), &vec![0.5; t.numel()]))).collect();
    let refs: Vec<(String, &Tensor)> = second.iter().map(|(n, t)| (n.clone(), t)).collect();
    let paths = save_checkpoint(&run, 5, &refs, &Metadata::new(), &refs, &Metadata::new()).unwrap();
    assert_eq!(resolve_checkpoint(&run).unwrap(), paths);
    let file = read_safetensors(&paths.model).unwrap();
    assert!(file.tensors.iter().all(|(_, _, v)| v.iter().all(|&x| x == 0.5)), "ckpt-5 still holds the first save");
    assert!(!run.join("ckpt-5.old").exists() && !run.join("ckpt-5.partial").exists());
}
