//! `bench kernels`: GFLOP/s of each GPU matmul variant and of the CPU path (gemm on all cores)
//! at square and model shapes, attention and layer-norm throughput, and the per-dispatch
//! overhead. Every GPU/CPU ratio comes from the same run: each figure is the median of
//! interleaved rounds, so a load spike hits all backends alike; each measurement starts with the
//! other backend idle (the CPU team's workers spin for a while after each op, on the cores
//! that lavapipe's threads need).

use engine::ops::matmul::{register_tile_rows, Matmul};
use engine::{Device, MatmulVariant};
use serde_json::json;
use std::time::{Duration, Instant};

#[derive(clap::Args)]
pub struct Args {
    /// One JSON object per measurement instead of tables.
    #[arg(long)]
    json: bool,
    /// Interleaved rounds per figure (the median is reported).
    #[arg(long, default_value_t = 7)]
    rounds: usize,
}

/// (label, M, K, N, goal: least GPU/CPU ratio the issue asks for)
const MATMULS: &[(&str, usize, usize, usize, Option<f64>)] = &[
    ("256³", 256, 256, 256, None),
    ("512³", 512, 512, 512, Some(1.0 / 10.0)),
    ("1024³", 1024, 1024, 1024, None),
    // The small model (D 128, FF 256) at B·F = 32·61 frames for both persons.
    ("qkv [3904,128]x[128,384]", 3904, 128, 384, Some(1.0 / 12.0)),
    ("ff1 [3904,128]x[128,256]", 3904, 128, 256, Some(1.0 / 12.0)),
    ("ff2 [3904,256]x[256,128]", 3904, 256, 128, Some(1.0 / 12.0)),
    ("style [64,128]x[128,1536]", 64, 128, 1536, Some(1.0 / 12.0)),
];

/// The GPU variants; the register-blocked one is named by the tile it picks for each shape.
const VARIANTS: [MatmulVariant; 2] = [MatmulVariant::Register, MatmulVariant::Tiled];

fn variant_name(v: MatmulVariant, m: usize, n: usize) -> String {
    match v {
        MatmulVariant::Register => format!("tile{}x8", register_tile_rows(1, m, n)),
        MatmulVariant::Tiled => "shared64x64".into(),
    }
}

/// Seconds a timed batch of repetitions should last, so timer and submit noise stay small.
const TARGET_S: f64 = 0.03;

/// A pause longer than the CPU team's spin after an op (5 ms), so that its workers sleep.
const IDLE: Duration = Duration::from_millis(20);

pub fn run(args: &Args) -> Result<(), engine::Error> {
    let gpu = Device::gpu()?;
    let cpu = Device::cpu();
    let g = gpu.as_gpu().expect("a GPU device");
    let info = g.adapter_info();
    let mesa = info
        .driver_info
        .split_once("Mesa ")
        .map(|(_, v)| v.split_whitespace().next().unwrap_or(v).to_string())
        .unwrap_or_else(|| info.driver_info.clone());
    let cpu_model = cpu_model();
    let load0 = loadavg();
    let default_variant = g.matmul_variant();
    let rounds = args.rounds.max(1);
    if args.json {
        emit(json!({"op": "env", "adapter": info.name, "driver": info.driver, "driver_info": info.driver_info,
            "mesa": mesa, "device_type": format!("{:?}", info.device_type), "cpu": cpu_model,
            "cpu_threads": cpu_threads(), "loadavg": load0, "rounds": rounds}));
    } else {
        println!("adapter: {}", g.describe());
        println!("mesa:    {mesa}");
        println!("cpu:     {cpu_model} ({} threads); load average {load0:.2} at start", cpu_threads());
        println!("each figure: median of {rounds} interleaved rounds; ratio = GPU / CPU GFLOP/s of the same run\n");
        print!("{:<28}{:>10}", "matmul GFLOP/s", "cpu gemm");
        for name in ["register", "shared64x64"] {
            print!("{name:>13}{:>8}", "ratio");
        }
        println!("   goal");
    }

    let mut goals = Vec::new();
    for (si, &(label, m, k, n, goal)) in MATMULS.iter().enumerate() {
        let flops = 2.0 * (m * k * n) as f64;
        let av = random(m * k, 2 * si as u64);
        let bv = random(k * n, 2 * si as u64 + 1);
        let (ac, bc) = (cpu.tensor(&[m, k], &av), cpu.tensor(&[k, n], &bv));
        let (ag, bg) = (gpu.tensor(&[m, k], &av), gpu.tensor(&[k, n], &bv));
        let mut timers: Vec<Timer> = vec![Timer::new(&cpu, || drop(cpu.matmul(&ac, &bc, Matmul::default())))];
        for v in VARIANTS {
            let (gpu, ag, bg) = (&gpu, &ag, &bg);
            timers.push(Timer::new(gpu, move || {
                g.set_matmul_variant(v);
                drop(gpu.matmul(ag, bg, Matmul::default()))
            }));
        }
        let secs = interleave(&mut timers, rounds);
        let gflops: Vec<f64> = secs.iter().map(|s| flops / s / 1e9).collect();
        let cpu_gf = gflops[0];
        if args.json {
            emit(json!({"op": "matmul", "m": m, "k": k, "n": n, "backend": "cpu", "variant": "gemm", "gflops": r2(cpu_gf), "ms": r3(secs[0] * 1e3)}));
        } else {
            print!("{label:<28}{cpu_gf:>10.1}");
        }
        for (vi, &v) in VARIANTS.iter().enumerate() {
            let name = variant_name(v, m, n);
            let (gf, ratio) = (gflops[vi + 1], gflops[vi + 1] / cpu_gf);
            if args.json {
                emit(json!({"op": "matmul", "m": m, "k": k, "n": n, "backend": "gpu", "variant": name, "gflops": r2(gf),
                    "ms": r3(secs[vi + 1] * 1e3), "ratio_vs_cpu": r3(ratio)}));
            } else {
                print!("{gf:>13.2}{ratio:>8.3}");
            }
        }
        // The goal is for the variant this adapter would pick.
        let vi = VARIANTS.iter().position(|v| *v == default_variant).unwrap();
        let ratio = gflops[vi + 1] / cpu_gf;
        if let Some(goal) = goal {
            goals.push((label, variant_name(default_variant, m, n), ratio, goal));
        }
        if !args.json {
            match goal {
                Some(goal) => println!("   {} ≥ 1/{:.0} ({})", variant_name(default_variant, m, n), 1.0 / goal, if ratio >= goal { "met" } else { "NOT met" }),
                None => println!(),
            }
        }
    }
    g.set_matmul_variant(default_variant);

    attention(&gpu, &cpu, rounds, args.json);
    layer_norm(&gpu, &cpu, rounds, args.json);
    dispatch_overhead(&gpu, &cpu, rounds, args.json);

    let load1 = loadavg();
    if args.json {
        for (label, variant, ratio, goal) in goals {
            emit(json!({"op": "goal", "shape": label, "variant": variant, "ratio_vs_cpu": r3(ratio), "goal": r3(goal), "met": ratio >= goal}));
        }
        emit(json!({"op": "end", "loadavg": load1}));
    } else {
        let met = goals.iter().filter(|(_, _, r, g)| r >= g).count();
        println!("\ngoals met: {met} of {}; load average {load1:.2} at the end", goals.len());
    }
    Ok(())
}

fn attention(gpu: &Device, cpu: &Device, rounds: usize, json: bool) {
    if !json {
        println!("\n{:<44}{:>10}{:>10}{:>8}", "attention GFLOP/s", "cpu", "gpu", "ratio");
    }
    // Self-attention over the frames and cross-attention to 20 text tokens, small model, 4 heads.
    for (label, b, lq, lk, width, heads) in [("self [64,61,128] x [64,61,128]", 64, 61, 61, 128, 4), ("cross [64,61,128] x [64,20,128]", 64, 61, 20, 128, 4)] {
        let flops = 4.0 * (b * lq * lk * width) as f64;
        let qv = random(b * lq * width, 11);
        let kv = random(b * lk * width, 12);
        let vv = random(b * lk * width, 13);
        // Valid lengths vary, as padded batches do.
        let valid: Vec<u32> = (0..b).map(|i| (lk - i % (lk / 2)) as u32).collect();
        let make = |d: &Device| (d.tensor(&[b, lq, width], &qv), d.tensor(&[b, lk, width], &kv), d.tensor(&[b, lk, width], &vv), d.ids(&valid));
        let (qc, kc, vc, lc) = make(cpu);
        let (qg, kg, vg, lg) = make(gpu);
        let mut timers = vec![
            Timer::new(cpu, || drop(cpu.attention(&qc, &kc, &vc, &lc, heads))),
            Timer::new(gpu, || drop(gpu.attention(&qg, &kg, &vg, &lg, heads))),
        ];
        let secs = interleave(&mut timers, rounds);
        let (c, g) = (flops / secs[0] / 1e9, flops / secs[1] / 1e9);
        if json {
            for (backend, gf, s) in [("cpu", c, secs[0]), ("gpu", g, secs[1])] {
                emit(json!({"op": "attention", "b": b, "lq": lq, "lk": lk, "width": width, "heads": heads, "backend": backend,
                    "gflops": r2(gf), "ms": r3(s * 1e3)}));
            }
        } else {
            println!("{label:<44}{c:>10.2}{g:>10.2}{:>8.3}", g / c);
        }
    }
}

fn layer_norm(gpu: &Device, cpu: &Device, rounds: usize, json: bool) {
    let (rows, width) = (3904, 128);
    let xv = random(rows * width, 21);
    let gv = random(width, 22);
    let bv = random(width, 23);
    let make = |d: &Device| (d.tensor(&[rows, width], &xv), d.tensor(&[width], &gv), d.tensor(&[width], &bv));
    let (xc, gc, bc) = make(cpu);
    let (xg, gg, bg) = make(gpu);
    let mut timers = vec![
        Timer::new(cpu, || drop(cpu.layer_norm(&xc, Some((&gc, &bc)), 1e-5))),
        Timer::new(gpu, || drop(gpu.layer_norm(&xg, Some((&gg, &bg)), 1e-5))),
    ];
    let secs = interleave(&mut timers, rounds);
    // Bytes that must move: x in, y out.
    let bytes = 8.0 * (rows * width) as f64;
    if json {
        for (backend, s) in [("cpu", secs[0]), ("gpu", secs[1])] {
            emit(json!({"op": "layernorm", "rows": rows, "width": width, "backend": backend, "gbps": r2(bytes / s / 1e9), "ms": r3(s * 1e3)}));
        }
    } else {
        println!("\n{:<44}{:>10}{:>10}{:>8}", "layer norm GB/s (x in, y out)", "cpu", "gpu", "ratio");
        let label = format!("[{rows},{width}] with gain and bias");
        println!("{label:<44}{:>10.2}{:>10.2}{:>8.3}", bytes / secs[0] / 1e9, bytes / secs[1] / 1e9, secs[0] / secs[1]);
    }
}

/// Dependent element-wise ops on a 64-element tensor in one pass, then one wait, against a
/// single such op: the difference per dispatch is what recording and launching one costs.
/// Measured twice, in alternating rounds: 1000 ops with the CPU team asleep (after a pause), and
/// 100 ops started right after a CPU matmul, so that they run while the team's workers still
/// spin (as each GPU figure of the interleaved rounds once began right after a CPU one).
fn dispatch_overhead(gpu: &Device, cpu: &Device, rounds: usize, json: bool) {
    let x = gpu.tensor(&[64], &random(64, 31));
    let chain = |count: usize| {
        let mut y = x.clone();
        for _ in 0..count {
            y = gpu.affine(&y, 1.0, 0.0);
        }
        gpu.sync();
    };
    let (a, b) = (cpu.tensor(&[256, 256], &random(256 * 256, 32)), cpu.tensor(&[256, 256], &random(256 * 256, 33)));
    let cpu_op = || drop(cpu.matmul(&a, &b, Matmul::default()));
    chain(1000);
    let cases: [(&str, usize, &dyn Fn()); 2] = [("CPU team asleep", 1000, &|| std::thread::sleep(IDLE)), ("right after a CPU op", 100, &cpu_op)];
    let mut samples = vec![[Vec::new(), Vec::new()]; cases.len()];
    for _ in 0..rounds {
        for ((_, n, before), s) in cases.iter().zip(&mut samples) {
            for (i, count) in [1, *n].into_iter().enumerate() {
                before();
                s[i].push(seconds(|| chain(count)));
            }
        }
    }
    let load = loadavg();
    if !json {
        println!("\ndispatch overhead: N dependent affine ops on 64 elements in one pass + sync, against one op + sync (load average {load:.2}; other processes on these cores raise it several times)");
    }
    for ((label, n, _), [one, many]) in cases.iter().zip(&mut samples) {
        let (one, many) = (median(one), median(many));
        let per = (many - one) / (n - 1) as f64;
        if json {
            emit(json!({"op": "dispatch", "count": n, "backend": "gpu", "when": label, "us_per_dispatch": r2(per * 1e6), "ms_total": r3(many * 1e3), "ms_single": r3(one * 1e3), "loadavg": load}));
        } else {
            println!("  {label:<22} N = {n:<5} {:>7.2} ms vs {:>5.2} ms -> {:>5.1} µs per dispatch", many * 1e3, one * 1e3, per * 1e6);
        }
    }
}

/// A timed operation on one device, repeated enough times per measurement to last ~TARGET_S.
struct Timer<'a> {
    dev: &'a Device,
    op: Box<dyn FnMut() + 'a>,
    reps: usize,
    samples: Vec<f64>,
}

impl<'a> Timer<'a> {
    fn new(dev: &'a Device, op: impl FnMut() + 'a) -> Timer<'a> {
        Timer { dev, op: Box::new(op), reps: 0, samples: Vec::new() }
    }

    /// Seconds per repetition of one measurement.
    fn measure(&mut self) -> f64 {
        if self.reps == 0 {
            // Warm-up (pipelines compile on first use), then size the batch.
            self.batch(1);
            let once = self.batch(1);
            self.reps = ((TARGET_S / once).ceil() as usize).clamp(1, 1000);
        }
        let s = self.batch(self.reps);
        self.samples.push(s);
        s
    }

    fn batch(&mut self, reps: usize) -> f64 {
        self.dev.sync();
        let t = Instant::now();
        for _ in 0..reps {
            (self.op)();
        }
        self.dev.sync();
        t.elapsed().as_secs_f64() / reps as f64
    }
}

/// Runs every timer once per round, in turn, each after a pause that lets the other backend go
/// idle, and returns each one's median.
fn interleave(timers: &mut [Timer], rounds: usize) -> Vec<f64> {
    for _ in 0..rounds {
        for t in timers.iter_mut() {
            std::thread::sleep(IDLE);
            t.measure();
        }
    }
    timers.iter_mut().map(|t| median(&mut t.samples)).collect()
}

fn seconds(f: impl FnOnce()) -> f64 {
    let t = Instant::now();
    f();
    t.elapsed().as_secs_f64()
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

fn random(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E3779B97F4A7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s >> 12;
            s ^= s << 25;
            s ^= s >> 27;
            ((s.wrapping_mul(0x2545F4914F6CDD1D) >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("model name")).and_then(|l| l.split_once(':')).map(|(_, v)| v.trim().to_string()))
        .unwrap_or_else(|| std::env::consts::ARCH.to_string())
}

fn cpu_threads() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}

/// The 1-minute load average: other work on the machine skews every figure.
fn loadavg() -> f64 {
    std::fs::read_to_string("/proc/loadavg").ok().and_then(|s| s.split_whitespace().next()?.parse().ok()).unwrap_or(f64::NAN)
}

fn emit(v: serde_json::Value) {
    println!("{v}");
}

fn r2(x: f64) -> f64 {
    (x * 100.0).round() / 100.0
}

fn r3(x: f64) -> f64 {
    (x * 1000.0).round() / 1000.0
}
