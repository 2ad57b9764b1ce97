//! `bench text`: sentences per second of the MiniLM text encoder on both backends, for a batch
//! of short action descriptions.

use engine::Device;
use model::text::{TextEncoder, MODEL_DIR};
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    /// Folder with model.safetensors, tokenizer.json and config.json (default: the workspace's
    /// models/all-MiniLM-L6-v2, or $DUET_TEXT_MODEL).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Sentences per batch.
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// Timed batches per backend (after one untimed warm-up).
    #[arg(long, default_value_t = 5)]
    reps: usize,
    #[arg(long, default_value = "both", value_parser = crate::BACKENDS)]
    backend: String,
}

const SUBJECTS: [&str; 4] = ["a person", "a man", "a woman", "someone"];
const ACTIONS: [&str; 16] = [
    "pushes the other person",
    "is pushed by the other person",
    "kicks the other person",
    "shakes hands with a friend",
    "hugs the other person",
    "gives something to the other person",
    "punches the other person in the face",
    "pats the other person on the back",
    "points a finger at the other person",
    "walks towards the other person",
    "walks away from the other person",
    "steps on the foot of the other person",
    "takes a photo of the other person",
    "follows the other person",
    "whispers in the ear of the other person",
    "supports the other person while walking",
];

/// Errors come back as the engine's, the error type the bench's other commands share.
pub fn run(args: &Args) -> Result<(), engine::Error> {
    bench(args).map_err(|e| engine::Error::Invalid(e.to_string()))
}

fn bench(args: &Args) -> Result<(), Box<dyn std::error::Error>> {
    let dir = args.model.clone().unwrap_or_else(|| {
        std::env::var_os("DUET_TEXT_MODEL")
            .map(PathBuf::from)
            .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..").join(MODEL_DIR))
    });
    let backends = crate::backends(&args.backend);
    if args.batch == 0 || args.reps == 0 {
        return Err("--batch and --reps must be at least 1".into());
    }
    let sentences: Vec<String> = (0..args.batch)
        .map(|i| format!("{} {}", SUBJECTS[(i / ACTIONS.len()) % SUBJECTS.len()], ACTIONS[i % ACTIONS.len()]))
        .collect();
    let sentences: Vec<&str> = sentences.iter().map(String::as_str).collect();
    let mut rates = Vec::new();
    for backend in backends {
        let dev = Device::open(backend)?;
        let t0 = Instant::now();
        let enc = TextEncoder::load(&dir, &dev)?;
        let load = t0.elapsed().as_secs_f64();
        let warm = enc.encode(&sentences)?;
        let len = warm.tokens.dim(1);
        let t0 = Instant::now();
        for _ in 0..args.reps {
            // encode reads the pooled vectors back, so each batch has finished when it returns.
            enc.encode(&sentences)?;
        }
        let per_batch = t0.elapsed().as_secs_f64() / args.reps as f64;
        println!(
            "text {backend:?}: {:.1} sentences/s ({:.1} ms per batch of {} padded to {len} tokens; load {:.2} s) on {}",
            args.batch as f64 / per_batch,
            per_batch * 1e3,
            args.batch,
            load,
            dev.describe()
        );
        rates.push(args.batch as f64 / per_batch);
    }
    if let [gpu, cpu] = rates[..] {
        println!("text gpu/cpu: {:.2}x", gpu / cpu);
    }
    Ok(())
}
