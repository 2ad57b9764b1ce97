//! duet's models and motion data.
pub mod denoiser;
pub mod diffusion;
pub mod eval;
pub mod export;
pub mod info;
pub mod label;
pub mod motion;
pub mod quality;
pub mod sample;
pub mod text;
pub mod train;
