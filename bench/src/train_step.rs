//! `bench train-step [--config small --batch 32]`: milliseconds per training step (forward,
//! backward, AdamW) on the GPU and the CPU, first of one transformer block at the model's shapes
//! with the share of the step spent in matmul (the step's own matmuls, recorded and replayed
//! alone), then of the whole denoiser with the PyTorch peer's workload.

use engine::ops::matmul::Matmul;
use engine::optim::{AdamConfig, AdamW};
use engine::{Device, Ids, Tape, Tensor, Var};
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    /// The model whose shapes the block takes and whose whole step is timed after it.
    #[command(flatten)]
    model: crate::train::Args,
    /// Time only the single block.
    #[arg(long)]
    block_only: bool,
    /// Also list where the time goes: each GPU kernel of one block step on its own, and the
    /// time per op of one whole denoiser step.
    #[arg(long)]
    profile: bool,
}

/// One pre-LN transformer block at the model's width, heads and feed-forward size, over its
/// 2·batch person sequences of frames + 1 tokens.
struct Shape {
    sequences: usize,
    tokens: usize,
    width: usize,
    heads: usize,
    ff: usize,
    steps: usize,
}

/// Deterministic values in [-scale, scale].
fn values(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E3779B97F4A7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s >> 12;
            s ^= s << 25;
            s ^= s >> 27;
            ((s.wrapping_mul(0x2545F4914F6CDD1D) >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * scale
        })
        .collect()
}

struct Block {
    params: Vec<Tensor>,
    x: Tensor,
    target: Tensor,
    valid: Ids,
    heads: usize,
}

impl Block {
    fn new(dev: &Device, a: &Shape) -> Block {
        let (d, ff) = (a.width, a.ff);
        let shapes: [&[usize]; 12] = [&[d], &[d], &[d, 3 * d], &[3 * d], &[d, d], &[d], &[d], &[d], &[d, ff], &[ff], &[ff, d], &[d]];
        let params = shapes
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let scale = if s.len() == 2 { 1.0 / (s[0] as f32).sqrt() } else { 0.0 };
                let v = if i == 0 || i == 6 { vec![1.0; d] } else { values(s.iter().product(), i as u64, scale) };
                dev.tensor(s, &v)
            })
            .collect();
        let n = a.sequences * a.tokens * d;
        let valid: Vec<u32> = (0..a.sequences).map(|i| (a.tokens - (i % 7)) as u32).collect();
        Block {
            params,
            x: dev.tensor(&[a.sequences, a.tokens, d], &values(n, 100, 1.0)),
            target: dev.tensor(&[a.sequences, a.tokens, d], &values(n, 101, 1.0)),
            valid: dev.ids(&valid),
            heads: a.heads,
        }
    }

    /// Pre-LN block: self-attention and a GELU feed-forward, each a residual; MSE to a target.
    fn loss(&self, t: &Tape, p: &[Var]) -> Var {
        let d = self.x.dim(-1);
        let h0 = t.constant(&self.x);
        let n1 = t.layer_norm(&h0, Some((&p[0], &p[1])), 1e-5);
        let qkv = t.linear(&n1, &p[2], Some(&p[3]));
        let (q, k, v) = (t.slice(&qkv, -1, 0, d), t.slice(&qkv, -1, d, d), t.slice(&qkv, -1, 2 * d, d));
        let a = t.attention(&q, &k, &v, &self.valid, self.heads);
        let h1 = t.add(&h0, &t.linear(&a, &p[4], Some(&p[5])));
        let n2 = t.layer_norm(&h1, Some((&p[6], &p[7])), 1e-5);
        let f = t.linear(&t.gelu(&t.linear(&n2, &p[8], Some(&p[9]))), &p[10], Some(&p[11]));
        let diff = t.sub(&t.add(&h1, &f), &t.constant(&self.target));
        t.affine(&t.sum_all(&t.mul(&diff, &diff)), 1.0 / self.x.numel() as f32, 0.0)
    }

    fn step(&self, dev: &Device, opt: &mut AdamW) -> f32 {
        let tape = Tape::new(dev);
        let vars: Vec<Var> = self.params.iter().map(|p| tape.param(p)).collect();
        let loss = self.loss(&tape, &vars);
        let grads = tape.backward(&loss);
        opt.update(dev, &vars.iter().map(|v| grads.get(v).cloned()).collect::<Vec<_>>(), 2e-4);
        loss.value().to_scalar()
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

pub fn run(args: &Args) -> Result<(), engine::Error> {
    let cfg = model::denoiser::Config::named(&args.model.config).map_err(|e| engine::Error::Invalid(e.to_string()))?;
    let a = Shape { sequences: 2 * args.model.batch, tokens: args.model.frames + 1, width: cfg.d, heads: cfg.heads, ff: cfg.ff, steps: args.model.steps.max(3) };
    let devices = crate::backends(&args.model.backend).into_iter().map(Device::open).collect::<Result<Vec<_>, _>>()?;
    println!(
        "transformer block training step ({} shapes): {} sequences x {} tokens, D {}, {} heads, FF {}",
        cfg.name, a.sequences, a.tokens, a.width, a.heads, a.ff
    );
    for dev in devices {
        let block = Block::new(&dev, &a);
        let mut opt = AdamW::new(&dev, &block.params, AdamConfig::default());
        engine::trace::start();
        block.step(&dev, &mut opt);
        let calls = engine::trace::take();
        let mut times = Vec::new();
        for _ in 0..a.steps.max(1) {
            let t0 = Instant::now();
            block.step(&dev, &mut opt);
            times.push(t0.elapsed().as_secs_f64());
        }
        let step = median(times);
        // The same matmuls alone, on inputs of their shapes, submitted and awaited the same way.
        let inputs: Vec<(Tensor, Tensor, Option<Tensor>)> = calls
            .iter()
            .map(|c| {
                let bias = c.bias.then(|| dev.zeros(&[if c.tb { c.b[c.b.len() - 2] } else { c.b[c.b.len() - 1] }]));
                (dev.zeros(&c.a), dev.zeros(&c.b), bias)
            })
            .collect();
        let replay = || {
            let t0 = Instant::now();
            let mut last = None;
            for (c, (x, y, b)) in calls.iter().zip(&inputs) {
                last = Some(dev.matmul(x, y, Matmul { ta: c.ta, tb: c.tb, bias: b.as_ref(), residual: None }));
            }
            if let Some(l) = last {
                l.to_vec();
            }
            t0.elapsed().as_secs_f64()
        };
        replay();
        let mm = median((0..a.steps.max(1)).map(|_| replay()).collect());
        let flops: f64 = calls
            .iter()
            .map(|c| {
                let (m, k) = if c.ta { (c.a[c.a.len() - 1], c.a[c.a.len() - 2]) } else { (c.a[c.a.len() - 2], c.a[c.a.len() - 1]) };
                let n = if c.tb { c.b[c.b.len() - 2] } else { c.b[c.b.len() - 1] };
                let batch: usize = c.a[..c.a.len() - 2].iter().product();
                2.0 * (batch * m * n * k) as f64
            })
            .sum();
        if let (true, Some(g)) = (args.profile, dev.as_gpu()) {
            g.start_profile();
            block.step(&dev, &mut opt);
            let prof = g.take_profile();
            let total: f64 = prof.iter().map(|p| p.2).sum();
            println!("gpu kernels of one step, each dispatch awaited alone ({:.1} ms in all):", total * 1e3);
            for (name, n, t) in prof {
                println!("  {name:<28} {n:>4} dispatches {:>9.2} ms {:>5.1}%", t * 1e3, 100.0 * t / total);
            }
        }
        println!(
            "{:<4} {:>9.2} ms/step  matmul {:>8.2} ms = {:>4.1}% of the step ({} matmuls, {:.2} GFLOP/s in them)  on {}",
            if dev.is_gpu() { "gpu" } else { "cpu" },
            step * 1e3,
            mm * 1e3,
            100.0 * mm / step,
            calls.len(),
            flops / mm / 1e9,
            dev.describe()
        );
    }
    if args.block_only {
        return Ok(());
    }
    println!();
    crate::train::run(&args.model, args.profile).map_err(engine::Error::Invalid)
}
