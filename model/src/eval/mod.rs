//! Evaluation: evaluator networks and the paper's metrics.
pub mod metrics;
