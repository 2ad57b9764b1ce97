use clap::Parser;

/// duet: text-driven two-person interaction generation.
#[derive(Parser)]
#[command(name = "engine-cli", version)]
enum Cli {}

fn main() {
    let _ = Cli::parse();
}
