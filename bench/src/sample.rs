//! `bench sample`: T=1000 DDPM sampling throughput of the denoiser on the GPU and the CPU:
//! seconds per run, ms per step, dispatches per step and the achieved GFLOP/s, measured on a
//! prefix of the run (`--measure` steps after one warm-up step) and extrapolated to `--steps`;
//! beside them, measured in the same rounds, the reference product's rate and (CPU) the cores'
//! multiply-add peak (peak.rs).

use engine::Device;
use model::denoiser::{Arch, Config, Denoiser, SplitMix, TextBatch, TEXT_IN};
use model::diffusion::{self, Diffusion, Request, Sampler, STEPS};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    /// Model size.
    #[arg(long, default_value = "small", value_parser = model::denoiser::Config::NAMES)]
    config: String,
    #[arg(long, default_value = "twin", value_parser = model::denoiser::Arch::NAMES)]
    arch: String,
    /// Interactions sampled as one batch.
    #[arg(long, default_value_t = 1)]
    count: usize,
    #[arg(long, default_value_t = 60)]
    frames: usize,
    /// Text tokens per person.
    #[arg(long, default_value_t = 20)]
    tokens: usize,
    /// Steps of the run reported (1000: DDPM; fewer: DDIM).
    #[arg(long, default_value_t = 1000)]
    steps: usize,
    /// Steps actually timed (0: all of them); a multiple of 32, the steps whose stylization
    /// inputs the sampler computes at once, so the timed prefix carries its share of that product.
    #[arg(long, default_value_t = 64)]
    measure: usize,
    #[arg(long, default_value = "both", value_parser = crate::BACKENDS)]
    backend: String,
    /// Classifier-free guidance at this scale: both branches run every step, as one batch, and
    /// the FLOP count (the same formula) counts both.
    #[arg(long)]
    guidance: Option<f32>,
    /// Also list the time per op of the timed steps (CPU backend).
    #[arg(long)]
    profile: bool,
    /// Rounds of (the timed steps, then the reference matmul for about as long): the figures
    /// printed are the medians over rounds and the share is the median of each round's own
    /// share, so that the drift of a shared machine's speed (up to 2x within minutes here)
    /// falls on both sides of the ratio alike.
    #[arg(long, default_value_t = 5)]
    rounds: usize,
    /// After each round, time the PyTorch peer (`DIR/bench.py`, e.g. ../shared/peer) on the
    /// same workload and print duet / peer for that round: the two run back to back, so the
    /// machine's drift falls on both alike. The peer's python is `PEER_PYTHON`, else the venv
    /// that the peer's `run.sh` makes (~/.cache/duet-peer/venv).
    #[arg(long, value_name = "DIR")]
    peer: Option<PathBuf>,
    /// Instead of the figures above, compare two code paths in one process: each round times
    /// the steps with the environment variable VAR set to 1 and with it unset, in swapped order
    /// every other round, and the median of the rounds' ratios (set / unset) is printed. For an
    /// experiment that reads VAR: on these machines whole runs of one build differ by up to 2x
    /// within minutes, while the two sides of a round see the same machine. With nothing
    /// reading VAR it shows the method's own spread (0.997-1.003 over 30 rounds of 64 steps).
    #[arg(long, value_name = "VAR", conflicts_with_all = ["peer", "profile"])]
    ab: Option<String>,
}

/// The python that runs the peer: `PEER_PYTHON`, else the venv of the peer's `run.sh`.
fn peer_python() -> PathBuf {
    if let Some(p) = std::env::var_os("PEER_PYTHON") {
        return PathBuf::from(p);
    }
    let venv = std::env::var_os("PEER_VENV").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(std::env::var_os("HOME").unwrap_or_default()).join(".cache/duet-peer/venv"));
    venv.join("bin/python")
}

/// Checks that the peer can run this workload, before anything is timed.
fn check_peer(dir: &Path, args: &Args, arch: Arch) -> Result<PathBuf, String> {
    // The peer's text has 20 tokens per person (twin.py's LTXT).
    if arch != Arch::Twin || args.guidance.is_some() || args.steps < STEPS || args.tokens != 20 || !["small", "paper"].contains(&args.config.as_str()) {
        return Err("--peer: the peer samples the twin model (small or paper) by DDPM T=1000 without guidance, 20 text tokens; drop --guidance, --arch, --steps and --tokens".into());
    }
    if !dir.join("bench.py").is_file() {
        return Err(format!("--peer {}: no bench.py there (the peer is ../shared/peer)", dir.display()));
    }
    let python = peer_python();
    if !python.is_file() {
        return Err(format!("--peer: no python at {} (run {}/run.sh once to make the peer's venv, or set PEER_PYTHON)", python.display(), dir.display()));
    }
    Ok(python)
}

/// Seconds per T=1000 run of the peer (its `s_T1000`, extrapolated from 50 DDPM steps).
fn time_peer(python: &Path, dir: &Path, args: &Args) -> Result<f64, String> {
    let out = Command::new(python)
        .arg(dir.join("bench.py"))
        .args(["--config", &args.config, "--B", &args.count.to_string(), "--F", &args.frames.to_string()])
        .output()
        .map_err(|e| format!("--peer: could not run {}: {e}", python.display()))?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    if !out.status.success() {
        return Err(format!("--peer: {}/bench.py failed ({}): {}", dir.display(), out.status, String::from_utf8_lossy(&out.stderr).trim()));
    }
    stdout
        .lines()
        .rev()
        .find_map(|line| serde_json::from_str::<serde_json::Value>(line).ok()?.get("s_T1000")?.as_f64())
        .ok_or_else(|| format!("--peer: no s_T1000 in the output of {}/bench.py: {}", dir.display(), stdout.trim()))
}

/// Multiply-adds ×2 of one denoiser pass: every Linear and both attention products (text
/// keys/values are computed once per sample and not counted).
pub fn forward_flops(cfg: &Config, arch: Arch, b: usize, f: usize, l: usize) -> f64 {
    let (d, e, ff) = (cfg.d as f64, cfg.emb() as f64, cfg.ff as f64);
    let seqs = (arch.persons() * b) as f64;
    let rows = seqs * (f + 1) as f64;
    let n = match arch {
        Arch::Single => 2.0 * (f + 1) as f64,
        _ => (f + 1) as f64,
    };
    let subl = arch.sublayers() as f64;
    let texts = if arch == Arch::Single { b as f64 } else { seqs };
    let mut per_block = rows * (3.0 * d * d + d * d + ff * d * 2.0 + subl * d * d);
    per_block += rows * n * d * 2.0 + rows * l as f64 * d * 2.0;
    if arch == Arch::Twin {
        per_block += rows * 3.0 * d * d + rows * n * d * 2.0;
    }
    let heads = rows * (263.0 + 4.0) * d * 2.0;
    let emb = texts * (d * e + e * e + e * cfg.blocks as f64 * subl * 2.0 * d);
    2.0 * (cfg.blocks as f64 * per_block + heads + emb)
}

pub fn run(args: &Args) -> Result<(), String> {
    let cfg = Config::named(&args.config).map_err(|e| e.to_string())?;
    let arch = args.arch.parse::<Arch>().map_err(|e| e.to_string())?;
    let backends = crate::backends(&args.backend);
    let peer = args.peer.as_deref().map(|dir| Ok::<_, String>((check_peer(dir, args, arch)?, dir))).transpose()?;
    let sampler = if args.steps >= STEPS { Sampler::Ddpm } else { Sampler::Ddim { steps: args.steps } };
    let total = diffusion::timesteps(sampler).len();
    let measure = if args.measure == 0 { total } else { args.measure.min(total) };
    let (b, f, l) = (args.count, args.frames, args.tokens);
    let branches = if args.guidance.is_some() { 2 } else { 1 };
    let flops = forward_flops(&cfg, arch, branches * b, f, l);
    let guided = args.guidance.map_or(String::new(), |s| format!(", guidance {s} (both branches counted)"));
    println!("sampling: {arch} {}, {b} interaction(s) x {f} frames, {total} steps ({measure} timed){guided}, {:.2} GFLOP per step", cfg.name, flops / 1e9);
    let mut results = Vec::new();
    for backend in backends {
        let dev = match Device::open(backend) {
            Ok(d) => d,
            Err(e) => {
                println!("{backend:?}: skipped ({e})");
                continue;
            }
        };
        let model = Denoiser::new(&dev, &cfg, arch, 1);
        let texts = b * arch.texts_per_pair();
        let mut r = SplitMix::new(4);
        let tokens: Vec<f32> = (0..texts * l * TEXT_IN).map(|_| r.normal() as f32).collect();
        let text = TextBatch { tokens: dev.tensor(&[texts, l, TEXT_IN], &tokens), lengths: vec![l; texts] };
        let diff = Diffusion::new(&dev);
        let run = |steps: usize| {
            let lengths = vec![f; b];
            let req = Request { lengths: &lengths, seed: 1, indices: &(0..b as u64).collect::<Vec<_>>(), sampler, text: &text, guidance: args.guidance, stop_after: Some(steps), given: None };
            let (m, _) = diffusion::sample(&model, &diff, &req, |_, _| {});
            let _ = m.to_vec();
        };
        // Warm-up: pipelines compile and the buffer pool fills.
        run(1);
        if let Some(var) = &args.ab {
            ab_rounds(var, args.rounds.max(1), measure, &run);
            continue;
        }
        // The matmul bench's figure at this model's main shape, measured beside the sampler.
        let rows = arch.persons() * branches * b * (f + 1);
        let a = dev.tensor(&[rows, cfg.d], &vec![0.5; rows * cfg.d]);
        let w = dev.tensor(&[cfg.d, 2 * cfg.ff], &vec![0.25; cfg.d * 2 * cfg.ff]);
        let mm_flop = 2.0 * (rows * cfg.d * 2 * cfg.ff) as f64;
        let _ = dev.matmul(&a, &w, Default::default()).to_vec();
        // GFLOP/s of the reference product over about `secs` seconds (through the gemm crate
        // with `gemm`, the yardstick before the backend had its own kernel).
        let reference = |secs: f64, gemm: bool| {
            engine::ops::matmul::force_gemm(gemm);
            let (start, mut reps) = (Instant::now(), 0);
            while reps < 20 || start.elapsed().as_secs_f64() < secs {
                drop(dev.matmul(&a, &w, Default::default()));
                reps += 1;
                if reps % 10 == 0 {
                    dev.sync();
                }
            }
            dev.sync();
            engine::ops::matmul::force_gemm(false);
            mm_flop * reps as f64 / start.elapsed().as_secs_f64() / 1e9
        };
        // Only the CPU backend has the two.
        let cpu = dev.as_gpu().is_none();
        let (mut steps_s, mut mm_rates, mut shares) = (Vec::new(), Vec::new(), Vec::new());
        let (mut gemm_rates, mut gemm_shares) = (Vec::new(), Vec::new());
        let (mut peer_s, mut ratios) = (Vec::new(), Vec::new());
        let (mut peaks, mut peak_shares, mut mm_peak_shares) = (Vec::new(), Vec::new(), Vec::new());
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
        let mut dispatches = None;
        for round in 0..args.rounds.max(1) {
            let d0 = dev.as_gpu().map(|g| g.stats().dispatches);
            let profile = args.profile && round == 0;
            if profile {
                engine::trace::start_ops();
            }
            let start = Instant::now();
            run(measure);
            let secs = start.elapsed().as_secs_f64();
            if profile {
                let ops = engine::trace::take_ops();
                println!("      time per op over the {measure} timed steps (wall time of each call):");
                for o in ops {
                    println!("      {:<24} {:>6} calls {:>9.3} ms/step {:>5.1}%", o.name, o.calls, o.seconds * 1e3 / measure as f64, 100.0 * o.seconds / secs);
                }
            }
            dispatches = dev.as_gpu().map(|g| (g.stats().dispatches - d0.unwrap()) as f64 / measure as f64);
            let per_step = secs / measure as f64;
            let (mut against_gemm, mut against_peak) = (String::new(), String::new());
            if cpu {
                let gemm = reference(secs / 2.0, true);
                gemm_rates.push(gemm);
                gemm_shares.push(flops / per_step / 1e9 / gemm);
                against_gemm = format!(" (gemm crate {gemm:.1} GFLOP/s, {:.0}%)", 100.0 * flops / per_step / 1e9 / gemm);
            }
            let mm = reference(if cpu { secs / 2.0 } else { secs }, false);
            steps_s.push(per_step);
            mm_rates.push(mm);
            shares.push(flops / per_step / 1e9 / mm);
            if cpu {
                // Past the workers' spin after the last op (5 ms unless DUET_CPU_SPIN_US says more),
                // so that they do not share the cores with the chains.
                std::thread::sleep(std::time::Duration::from_millis(20));
                if let Some(peak) = crate::peak::fma_peak(threads, (secs / 4.0).max(0.05)) {
                    peaks.push(peak);
                    peak_shares.push(flops / per_step / 1e9 / peak);
                    mm_peak_shares.push(mm / peak);
                    against_peak = format!(", FMA peak {peak:.1} GFLOP/s ({:.0}%)", 100.0 * flops / per_step / 1e9 / peak);
                }
            }
            let mut against = String::new();
            if let Some((python, dir)) = &peer {
                let p = time_peer(python, dir, args)?;
                let ratio = per_step * total as f64 / p;
                against = format!("; peer {p:.2} s per run, duet / peer {ratio:.2}");
                peer_s.push(p);
                ratios.push(ratio);
            }
            if args.rounds > 1 || peer.is_some() {
                println!("      round {}: {:.2} ms/step, matmul {mm:.1} GFLOP/s, {:.0}%{against_gemm}{against_peak}{against}", round + 1, per_step * 1e3, 100.0 * shares[round]);
            }
        }
        if args.profile {
            engine::trace::start();
            run(1);
            profile_matmuls(&dev, &engine::trace::take());
        }
        let (per_step, mm, share) = (median(&mut steps_s), median(&mut mm_rates), median(&mut shares));
        let over = if args.rounds > 1 { format!(" (medians of {} rounds)", args.rounds) } else { String::new() };
        println!(
            "{:<5} {:>8.2} s per {total}-step run, {:>8.2} ms/step, {:>7.2} GFLOP/s{}  on {}{over}",
            format!("{backend:?}"),
            per_step * total as f64,
            per_step * 1e3,
            flops / per_step / 1e9,
            dispatches.map_or(String::new(), |d| format!(", {d:.0} dispatches/step")),
            dev.describe()
        );
        println!("      matmul [{rows}, {}] x [{}, {}]: {mm:.2} GFLOP/s; the sampler reaches {:.0}% of it", cfg.d, cfg.d, 2 * cfg.ff, 100.0 * share);
        if cpu {
            println!("      the same through the gemm crate (the yardstick before the backend's own kernel): {:.2} GFLOP/s; the sampler reaches {:.0}% of it", median(&mut gemm_rates), 100.0 * median(&mut gemm_shares));
        }
        if !peaks.is_empty() {
            println!("      this CPU's multiply-add peak ({threads} threads of independent FMA chains, nothing else): {:.2} GFLOP/s; the reference product reaches {:.0}% of it, the sampler {:.0}%", median(&mut peaks), 100.0 * median(&mut mm_peak_shares), 100.0 * median(&mut peak_shares));
        }
        if let Some((_, dir)) = &peer {
            let each: Vec<String> = ratios.iter().map(|r| format!("{r:.2}")).collect();
            println!("      peer ({}/bench.py): {:.2} s per run; duet / peer {:.2} (median of the rounds' own ratios: {})", dir.display(), median(&mut peer_s), median(&mut ratios), each.join(", "));
        }
        results.push(per_step);
    }
    if let [g, c] = results[..] {
        println!("gpu/cpu time ratio {:.2}", g / c);
    }
    Ok(())
}

/// `--ab`: per round, the ms per step with `var` unset and set (the order swapped every other
/// round); prints each round and the median ratio.
fn ab_rounds(var: &str, rounds: usize, measure: usize, run: &dyn Fn(usize)) {
    let mut ratios = Vec::new();
    for round in 0..rounds {
        let mut per_step = [0.0; 2];
        for set in [round % 2 == 1, round % 2 == 0] {
            // Between rounds no other thread reads the environment (the workers are idle).
            if set {
                std::env::set_var(var, "1");
            } else {
                std::env::remove_var(var);
            }
            let start = Instant::now();
            run(measure);
            per_step[set as usize] = start.elapsed().as_secs_f64() / measure as f64;
        }
        std::env::remove_var(var);
        ratios.push(per_step[1] / per_step[0]);
        println!("      round {}: {var} unset {:.3} ms/step, set {:.3} ms/step, set / unset {:.3}", round + 1, per_step[0] * 1e3, per_step[1] * 1e3, per_step[1] / per_step[0]);
    }
    let each: Vec<String> = ratios.iter().map(|r| format!("{r:.3}")).collect();
    println!("      {var} set / unset: median {:.3} over {rounds} rounds of {measure} steps ({})", median(&mut ratios), each.join(", "));
}

/// The middle value (the mean of the two middle ones for an even count).
fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { (v[n / 2 - 1] + v[n / 2]) / 2.0 }
}

/// Each distinct matmul shape of one step (recorded with the text encoding that precedes it),
/// replayed alone on zeros: how fast the products themselves run at the sampler's shapes.
fn profile_matmuls(dev: &Device, calls: &[engine::trace::MatmulCall]) {
    let mut shapes: Vec<(&engine::trace::MatmulCall, usize)> = Vec::new();
    for c in calls {
        match shapes.iter_mut().find(|(s, _)| *s == c) {
            Some((_, n)) => *n += 1,
            None => shapes.push((c, 1)),
        }
    }
    println!("      matmul shapes of one step with the text encoding (each replayed alone):");
    for (c, n) in shapes {
        let (a, b) = (dev.zeros(&c.a), dev.zeros(&c.b));
        let cols = if c.tb { c.b[c.b.len() - 2] } else { c.b[c.b.len() - 1] };
        let bias = c.bias.then(|| dev.zeros(&[cols]));
        let opt = engine::ops::matmul::Matmul { ta: c.ta, tb: c.tb, bias: bias.as_ref(), residual: None };
        let _ = dev.matmul(&a, &b, opt).to_vec();
        let reps = 200;
        let t0 = Instant::now();
        for _ in 0..reps {
            drop(dev.matmul(&a, &b, opt));
        }
        dev.sync();
        let secs = t0.elapsed().as_secs_f64() / reps as f64;
        let rows: usize = c.a[..c.a.len() - 1].iter().product();
        let inner = if c.ta { c.a[c.a.len() - 2] } else { c.a[c.a.len() - 1] };
        let flops = 2.0 * (rows * inner * cols) as f64;
        println!("      {:>3} x {:?}{} {:?}{}{}: {:>7.1} us, {:>6.1} GFLOP/s", n, c.a, if c.ta { "T" } else { "" }, c.b, if c.tb { "T" } else { "" }, if c.bias { " +bias" } else { "" }, secs * 1e6, flops / secs / 1e9);
    }
}
