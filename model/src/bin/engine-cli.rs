use std::process::ExitCode;

use clap::Parser;
use model::motion::cli as motion;

/// duet: text-driven two-person interaction generation.
#[derive(Parser)]
#[command(name = "engine-cli", version)]
enum Cli {
    /// Build and prepare motion data sets.
    #[command(subcommand)]
    Data(motion::DataCommand),
    /// Preview a motion as an animated GIF and a 6-frame PNG filmstrip.
    Render(motion::RenderArgs),
    /// Export a motion as one BVH file per person (person1.bvh, person2.bvh).
    Bvh(motion::BvhArgs),
    /// Train the denoiser (DDPM) on a data set.
    Train(model::train::TrainArgs),
    /// Role pseudo-labels (which person is the actor) by Permutation Invariant Training.
    Label(model::label::LabelArgs),
    /// Generate interactions from a trained checkpoint.
    Sample(model::sample::SampleArgs),
    /// Write a checkpoint's model file alone (optionally as F16), for shipping.
    Export(model::export::ExportArgs),
    /// What a checkpoint is (architecture, config, step) and how it was trained, from its headers.
    Info(model::info::InfoArgs),
    /// Measure generated motion against the test split (acceleration, bones, placement, ...).
    Quality(model::quality::QualityArgs),
    /// Train an evaluator (recognition, consistency or role) on a data set's training split.
    TrainEvaluator(model::eval::train::TrainEvaluatorArgs),
    /// The paper's metrics (Accuracy, FID, Diversity, MC, role accuracy) with 95% intervals.
    Eval(model::eval::run::EvalArgs),
    /// How strict the consistency evaluator is (real pairs with graded mismatches) and where
    /// generated pairs stand against it.
    ConsistencyCheck(model::eval::check::ConsistencyCheckArgs),
    /// Whether naming the actor (person 1 or 2) swaps the roles, by the role evaluator.
    RoleSwap(model::eval::role_swap::RoleSwapArgs),
}

fn main() -> ExitCode {
    let result = match Cli::parse() {
        Cli::Data(cmd) => motion::run_data(cmd),
        Cli::Render(args) => motion::run_render(args),
        Cli::Bvh(args) => motion::run_bvh(args),
        Cli::Train(args) => model::train::run(args),
        Cli::Label(args) => model::label::run(args),
        Cli::Sample(args) => model::sample::run(args),
        Cli::Export(args) => model::export::run(args),
        Cli::Info(args) => model::info::run(args),
        Cli::Quality(args) => model::quality::run(args),
        Cli::TrainEvaluator(args) => model::eval::train::run(args),
        Cli::Eval(args) => model::eval::run::run(args),
        Cli::ConsistencyCheck(args) => model::eval::check::run(args),
        Cli::RoleSwap(args) => model::eval::role_swap::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
