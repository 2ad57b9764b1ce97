//! `bench train-step`'s second part: milliseconds per training step of the whole denoiser (forward,
//! backward, AdamW) on the GPU and the CPU, with the PyTorch peer's workload: B interactions
//! (2B person sequences) of 60 valid frames and 20 text tokens each: the paper's loss, as the peer
//! trains, then with `train`'s default root-path term and weight average on top.

use engine::optim::Ema;
use engine::{Device, Tape, Tensor};
use model::denoiser::{Arch, Config, Denoiser, SplitMix, TextBatch, MOTION_DIM, STATE_DIM, TEXT_IN};
use model::diffusion::{self, Clean};
use model::train::Trainer;
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    /// Model size.
    #[arg(long, default_value = "small", value_parser = model::denoiser::Config::NAMES)]
    pub(crate) config: String,
    /// The denoiser: the twin, the twin without motion cross-attention, or one transformer over both persons.
    #[arg(long, default_value = "twin", value_parser = model::denoiser::Arch::NAMES)]
    pub(crate) arch: String,
    /// Interactions per step.
    #[arg(long, default_value_t = 32)]
    pub(crate) batch: usize,
    #[arg(long, default_value_t = 60)]
    pub(crate) frames: usize,
    #[arg(long, default_value_t = 20)]
    pub(crate) tokens: usize,
    /// Timed steps per backend (after one warm-up step); the median is reported.
    #[arg(long, default_value_t = 5)]
    pub(crate) steps: usize,
    #[arg(long, default_value = "both", value_parser = crate::BACKENDS)]
    pub(crate) backend: String,
}

fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut r = SplitMix::new(seed);
    (0..n).map(|_| r.normal() as f32).collect()
}

/// (forward ms, backward ms, AdamW ms) of one step, each synced.
fn step(tr: &mut Trainer, clean: &Clean, text: &TextBatch, t: &[u32], k: u32) -> [f64; 3] {
    let dev = tr.model.device().clone();
    let t0 = Instant::now();
    let tape = Tape::new(&dev);
    let (loss, v) = tr.loss(&tape, &tr.model.params.tensors, clean, text, t, k);
    let _ = loss.value().to_scalar();
    let t1 = Instant::now();
    let grads = tape.backward(&loss);
    let g: Vec<Option<Tensor>> = v.iter().map(|x| grads.get(x).cloned()).collect();
    dev.sync();
    let t2 = Instant::now();
    tr.adam.update(&dev, &g, 2e-4);
    if let Some(ema) = &tr.ema {
        ema.update(&dev, &tr.model.params.tensors, k as u64);
    }
    dev.sync();
    let t3 = Instant::now();
    [t1 - t0, t2 - t1, t3 - t2].map(|d| d.as_secs_f64() * 1e3)
}

pub fn run(args: &Args, profile: bool) -> Result<(), String> {
    let cfg = Config::named(&args.config).map_err(|e| e.to_string())?;
    let arch = args.arch.parse::<Arch>().map_err(|e| e.to_string())?;
    let backends = crate::backends(&args.backend);
    let (b, f, l) = (args.batch, args.frames, args.tokens);
    let texts = b * arch.texts_per_pair();
    let p = arch.persons();
    println!("denoiser training step: {arch} {} ({:.2} M parameters), {b} interactions x {f} frames, {l} text tokens", cfg.name, Denoiser::build(&Device::cpu(), &cfg, arch).params.count() as f64 / 1e6);
    let mut results = Vec::new();
    for backend in backends {
        let dev = match Device::open(backend) {
            Ok(d) => d,
            Err(e) => {
                println!("{backend:?}: skipped ({e})");
                continue;
            }
        };
        let mut tr = Trainer::new(Denoiser::new(&dev, &cfg, arch, 1), 1);
        let clean = Clean {
            motion: dev.tensor(&[p * b, f, MOTION_DIM], &values(p * b * f * MOTION_DIM, 1)),
            state: dev.tensor(&[p * b, STATE_DIM], &values(p * b * STATE_DIM, 2)),
            lengths: vec![f; p * b],
        };
        let text = TextBatch { tokens: dev.tensor(&[texts, l, TEXT_IN], &values(texts * l * TEXT_IN, 3)), lengths: vec![l; texts] };
        let t: Vec<u32> = (0..b as u32).map(|i| (i * 31) % diffusion::STEPS as u32).collect();
        step(&mut tr, &clean, &text, &t, 0);
        let median = |tr: &mut Trainer| {
            let mut times: Vec<[f64; 3]> = (1..=args.steps as u32).map(|k| step(tr, &clean, &text, &t, k)).collect();
            times.sort_by(|x, y| x.iter().sum::<f64>().total_cmp(&y.iter().sum::<f64>()));
            times[times.len() / 2]
        };
        let m = median(&mut tr);
        let total: f64 = m.iter().sum();
        if profile {
            engine::trace::start_ops();
            let t0 = Instant::now();
            step(&mut tr, &clean, &text, &t, 0);
            let wall = t0.elapsed().as_secs_f64();
            let ops = engine::trace::take_ops();
            let what = if dev.is_gpu() { "recording (the kernels run asynchronously)" } else { "running" };
            println!("{backend:?} ops of one step, time {what}; {:.1} ms in ops of a {:.1} ms step:", ops.iter().map(|o| o.seconds).sum::<f64>() * 1e3, wall * 1e3);
            for o in ops {
                println!("  {:<22} {:>5} calls {:>9.2} ms {:>5.1}%", o.name, o.calls, o.seconds * 1e3, 100.0 * o.seconds / wall);
            }
        }
        println!("{:<5} {:>8.1} ms/step  (forward {:.1}, backward {:.1}, AdamW {:.1})  on {}", format!("{backend:?}"), total, m[0], m[1], m[2], dev.describe());
        // What `train` runs by default on top of the peer's workload: the path term in the
        // loss, the average updated after AdamW.
        tr.weights.path = model::train::DEFAULT_PATH_WEIGHT;
        tr.ema = Some(Ema::new(&dev, &tr.model.params.tensors, model::train::DEFAULT_EMA));
        step(&mut tr, &clean, &text, &t, 0);
        let d = median(&mut tr);
        let with_defaults: f64 = d.iter().sum();
        println!(
            "{:<5} {:>8.1} ms/step  with train's defaults (--path-weight {}, --ema {}): {:+.1}% (forward {:.1}, backward {:.1}, AdamW and average {:.1})",
            format!("{backend:?}"),
            with_defaults,
            model::train::DEFAULT_PATH_WEIGHT,
            model::train::DEFAULT_EMA,
            100.0 * (with_defaults / total - 1.0),
            d[0],
            d[1],
            d[2]
        );
        results.push((backend, total));
    }
    if let [(_, g), (_, c)] = results[..] {
        println!("gpu/cpu time ratio {:.2}", g / c);
    }
    Ok(())
}
