//! Motion data: the 22-joint skeleton, HumanML3D features, file formats (BVH, NTU RGB+D
//! `.skeleton`, `.npy`), the synthetic interaction set, normalisation and previews.

pub mod bounds;
pub mod bvh;
pub mod classes;
pub mod cli;
pub mod dataset;
pub mod features;
mod font;
pub mod normalize;
pub mod npy;
pub mod ntu;
pub mod probe;
pub mod render;
pub mod skeleton;
pub mod synth;
