//! duet's benchmarks. `bench kernels [--json]`: kernel throughput on the GPU adapter vs the CPU
//! path, measured in the same run. `bench text`: text-encoder sentences per second, GPU and CPU.

mod kernels;
mod peak;
mod sample;
mod text;
mod train;
mod train_step;

use clap::{Parser, Subcommand};
use engine::Backend;

/// The names `--backend` accepts here: one backend, or both in turn.
const BACKENDS: [&str; 3] = ["both", "gpu", "cpu"];

/// The backends a `--backend` name (one of [`BACKENDS`]) stands for.
fn backends(name: &str) -> Vec<Backend> {
    match name {
        "both" => vec![Backend::Gpu, Backend::Cpu],
        "gpu" => vec![Backend::Gpu],
        _ => vec![Backend::Cpu],
    }
}

#[derive(Parser)]
#[command(name = "bench", about = "duet benchmarks")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Matmul, attention and layer-norm throughput, GPU variants vs the CPU path, and the
    /// per-dispatch overhead.
    Kernels(kernels::Args),
    /// Sentences per second of the MiniLM text encoder, GPU and CPU.
    Text(text::Args),
    /// Milliseconds per training step (forward, backward, AdamW), GPU and CPU: a transformer
    /// block at the model's shapes with the share of time in matmul, then the whole denoiser.
    TrainStep(train_step::Args),
    /// T=1000 sampling throughput of the denoiser, GPU and CPU: s per run, ms and dispatches
    /// per step, GFLOP/s.
    Sample(sample::Args),
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.cmd {
        Cmd::Kernels(args) => kernels::run(&args),
        Cmd::Text(args) => text::run(&args),
        Cmd::TrainStep(args) => train_step::run(&args),
        Cmd::Sample(args) => sample::run(&args).map_err(engine::Error::Invalid),
    };
    if let Err(e) = result {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
