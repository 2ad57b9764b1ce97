//! Plausibility checks for motion read from files. A diverged model or a corrupted file can hold
//! NaN or values near 1e38; drawing such motion (a floor grid 1e38 m wide) or exporting it is
//! pointless, so every reader of motion refuses it, naming the file and where in it the value
//! sits. Persons and frames are counted from 1 (as in captions and the preview's frame counter),
//! feature dimensions from 0 (as in DESIGN.md's layout).

use anyhow::{bail, Result};

use super::features::{FeatureFrame, STATE_DIM};
use super::skeleton::{Pose, JOINT_NAMES};

/// The bound on every joint coordinate (metres from the origin, per axis), every feature value
/// and the state's x and z. Real motion stays within tens of metres; features hold metres,
/// metres per frame, radians per frame, rotation-matrix entries and 0/1 contacts.
pub const MAX_ABS: f64 = 1000.0;

fn out_of_range(v: f64) -> bool {
    !v.is_finite() || v.abs() > MAX_ABS
}

fn why(v: f64) -> String {
    if v.is_finite() {
        format!("beyond ±{MAX_ABS}, far outside any plausible motion")
    } else {
        "not finite".to_string()
    }
}

/// Millimetres for plausible values, a short exponent form for huge ones.
fn show(v: f64) -> String {
    if v.abs() < 1e6 {
        format!("{v:.3}")
    } else {
        format!("{v:.3e}")
    }
}

/// Joint positions of each person: finite and within ±[`MAX_ABS`] m of the origin on every axis.
pub fn check_joints(persons: &[Vec<Pose>], source: &str) -> Result<()> {
    for (k, poses) in persons.iter().enumerate() {
        for (t, pose) in poses.iter().enumerate() {
            for (j, p) in pose.iter().enumerate() {
                if let Some(&v) = p.to_array().iter().find(|v| out_of_range(**v)) {
                    bail!("{source}: person {}, frame {}, joint {}: position ({}, {}, {}) is {}", k + 1, t + 1, JOINT_NAMES[j], show(p.x), show(p.y), show(p.z), why(v));
                }
            }
        }
    }
    Ok(())
}

/// Feature frames of each person: every value finite and within ±[`MAX_ABS`].
pub fn check_features(persons: &[Vec<FeatureFrame>], source: &str) -> Result<()> {
    for (k, frames) in persons.iter().enumerate() {
        for (t, f) in frames.iter().enumerate() {
            if let Some((d, &v)) = f.iter().enumerate().find(|(_, v)| out_of_range(**v as f64)) {
                bail!("{source}: person {}, frame {}, feature {d} is {}: {}", k + 1, t + 1, show(v as f64), why(v as f64));
            }
        }
    }
    Ok(())
}

/// Initial states: all values finite, x and z (the first two, metres) within ±[`MAX_ABS`].
pub fn check_states(states: &[[f32; STATE_DIM]], source: &str) -> Result<()> {
    for (k, s) in states.iter().enumerate() {
        for (i, &v) in s.iter().enumerate() {
            let bad = if i < 2 { out_of_range(v as f64) } else { !v.is_finite() };
            if bad {
                bail!("{source}: person {}, state value {i} is {}: {}", k + 1, show(v as f64), why(v as f64));
            }
        }
    }
    Ok(())
}
