//! duet's models and motion data.
pub mod motion;
pub mod text;
