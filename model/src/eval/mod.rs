//! Evaluation: evaluator networks and the paper's metrics.
pub mod check;
pub mod evaluator;
pub mod metrics;
pub mod role_swap;
pub mod run;
pub mod train;
