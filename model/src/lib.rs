//! duet's models and motion data.

pub mod text;
