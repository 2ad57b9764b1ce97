//! Sizes of the denoiser (`tiny` for tests, `small` to train here, `paper` as the reference
//! code) and the three architectures compared by the method.

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

/// Per-frame motion features and the initial-state token's size (DESIGN.md).
pub const MOTION_DIM: usize = 263;
pub const STATE_DIM: usize = 4;
/// The frozen MiniLM token features the text transformer reads.
pub const TEXT_IN: usize = 384;

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Config {
    pub name: String,
    /// Latent width D; the timestep embedding is 4D wide.
    pub d: usize,
    pub blocks: usize,
    pub heads: usize,
    pub ff: usize,
    pub text_d: usize,
    pub text_layers: usize,
    pub text_heads: usize,
    pub text_ff: usize,
    /// Longest motion (feature frames) the positional table covers.
    pub max_frames: usize,
    /// What the network predicts.
    pub target: Target,
    /// The twins add a learned embedding of their person index (1 or 2) to their tokens, so that
    /// each knows which side of the pair frame is its own (README "Motion quality"). Absent in
    /// checkpoints from before it: false.
    #[serde(default)]
    pub person_embedding: bool,
}

/// The network's prediction target. The paper predicts the noise (eq. 4); a network narrower
/// than the 263 features cannot, because its output layer spans only D of the 263 directions
/// while the noise fills all of them: the rest came out as white noise on every frame (joint
/// acceleration ~80x the data's on the small model). The clean motion lies in few directions
/// (the synthetic features hold 99.99% of their variance in 128), so narrow configs predict x_0
/// and the samplers derive the noise from it (as MDM and InterGen do).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Target {
    Eps,
    X0,
}

impl Config {
    /// The names `--config` accepts.
    pub const NAMES: [&'static str; 3] = ["tiny", "small", "paper"];

    pub fn named(name: &str) -> Result<Config> {
        // (D, blocks, heads, FF, text D, text layers, text heads, text FF)
        let (d, blocks, heads, ff, text_d, text_layers, text_heads, text_ff) = match name {
            "paper" => (512, 8, 8, 1024, 256, 4, 4, 2048),
            "small" => (128, 4, 4, 256, 128, 2, 4, 512),
            "tiny" => (16, 2, 2, 32, 16, 1, 2, 32),
            _ => bail!("unknown --config '{name}': use tiny, small or paper"),
        };
        let target = if d < MOTION_DIM { Target::X0 } else { Target::Eps };
        Ok(Config { name: name.to_string(), d, blocks, heads, ff, text_d, text_layers, text_heads, text_ff, max_frames: 196, target, person_embedding: false })
    }

    /// Width of the timestep embedding (MotionDiffuse: 4 D).
    pub fn emb(&self) -> usize {
        4 * self.d
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Arch {
    /// Two weight-sharing transformers with motion-to-motion cross-attention (the method).
    Twin,
    /// The same without the motion cross-attention (persons independent).
    TwinNoCross,
    /// Both persons as one sequence with one shared text (no role control).
    Single,
    /// One person per sample (single-person pretraining, MotionDiffuse's shape): the twin's
    /// block without the motion cross-attention, with the twin's parameter names.
    Solo,
}

impl Arch {
    /// The names `--arch` accepts.
    pub const NAMES: [&'static str; 4] = ["twin", "twin-no-cross", "single", "solo"];

    pub fn name(self) -> &'static str {
        match self {
            Arch::Twin => "twin",
            Arch::TwinNoCross => "twin-no-cross",
            Arch::Single => "single",
            Arch::Solo => "solo",
        }
    }

    /// Stylised sub-layers per block.
    pub fn sublayers(self) -> usize {
        match self {
            Arch::Twin => 4,
            Arch::TwinNoCross | Arch::Single | Arch::Solo => 3,
        }
    }

    /// Texts per sample: one per person, or one shared (`single`); `solo`'s one person has one.
    pub fn texts_per_pair(self) -> usize {
        match self {
            Arch::Single | Arch::Solo => 1,
            _ => 2,
        }
    }

    /// Persons per sample: 2, or 1 for `solo`.
    pub fn persons(self) -> usize {
        match self {
            Arch::Solo => 1,
            _ => 2,
        }
    }
}

impl std::str::FromStr for Arch {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Arch> {
        match s {
            "twin" => Ok(Arch::Twin),
            "twin-no-cross" => Ok(Arch::TwinNoCross),
            "single" => Ok(Arch::Single),
            "solo" => Ok(Arch::Solo),
            _ => bail!("unknown --arch '{s}': use twin, twin-no-cross, single or solo"),
        }
    }
}

impl std::fmt::Display for Arch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}
