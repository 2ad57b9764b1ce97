//! Sizes a user picks (interactions per batch, frames, text length) checked against the device
//! before any op runs: a batch whose largest tensor would not fit is an error that names the
//! flag to change and the largest value that fits, and a sampler can split its count into
//! batches that fit.

use super::{Arch, Denoiser, MOTION_DIM, TEXT_IN};
use anyhow::{bail, Result};
use engine::Device;

/// Matmul operands are padded to whole 16-row tiles on CPU adapters.
const ROW_TILE: usize = 16;

impl Denoiser {
    /// The largest tensors of a training or sampling step of `interactions` interactions of
    /// `frames` frames, texts of `text_len` tokens: (what, rows, width). Rows scale with the
    /// batch; every other tensor (weights, their gradients, AdamW state) does not and was
    /// allocated when the model was built.
    fn largest_tensors(&self, interactions: usize, frames: usize, text_len: usize) -> [(&'static str, usize, usize); 3] {
        let c = &self.cfg;
        let texts = interactions.saturating_mul(self.arch.texts_per_pair());
        let style_rows = if self.arch == Arch::Single { interactions } else { texts };
        // Every token of both persons, as the activations [2B, F+1, D], the feed-forward's
        // [2B, F+1, FF] and the motion features [2B, F, 263] hold them (`single` packs the same rows).
        let frame_rows = interactions.saturating_mul(self.arch.persons()).saturating_mul(frames + 1).next_multiple_of(ROW_TILE);
        let text_rows = texts.saturating_mul(text_len).next_multiple_of(ROW_TILE);
        [
            ("the frame activations", frame_rows, c.d.max(c.ff).max(MOTION_DIM)),
            ("the text features", text_rows, TEXT_IN.max(c.text_d).max(c.text_ff)),
            ("the stylization scales and shifts", style_rows, self.style_sublayers_per_part() * 2 * c.d),
        ]
    }

    fn fits(&self, dev: &Device, interactions: usize, frames: usize, text_len: usize) -> bool {
        let max = dev.max_tensor_elements();
        self.largest_tensors(interactions, frames, text_len).iter().all(|&(_, rows, width)| rows.saturating_mul(width) <= max)
    }

    /// The most interactions of `frames` frames and texts of `text_len` tokens that one batch
    /// on `dev` holds (0 when not even one does): what `sample --count` splits itself into.
    pub fn max_batch(&self, dev: &Device, frames: usize, text_len: usize) -> usize {
        last_fitting(dev.max_tensor_elements(), |n| self.fits(dev, n, frames, text_len))
    }

    /// Checks that a batch of `interactions` interactions of `frames` frames with texts of
    /// `text_len` tokens fits `dev`. The error names the tensor that does not, and the change
    /// that makes it fit: `batch_flag` (e.g. "--count", "--batch") at most the largest count
    /// that fits, or, when not even one interaction does, fewer --frames or a shorter text.
    pub fn check_batch(&self, dev: &Device, interactions: usize, frames: usize, text_len: usize, batch_flag: &str) -> Result<()> {
        let max = dev.max_tensor_elements();
        let tensors = self.largest_tensors(interactions, frames, text_len);
        let Some(&(what, rows, width)) = tensors.iter().find(|&&(_, rows, width)| rows.saturating_mul(width) > max) else {
            return Ok(());
        };
        let need = format!(
            "{interactions} interaction(s) of {frames} frames with texts of {text_len} tokens need {what} as one tensor of {:.0} MiB, above the device's binding limit of {} MiB",
            rows as f64 * width as f64 * 4.0 / (1 << 20) as f64,
            max >> 18
        );
        match self.max_batch(dev, frames, text_len) {
            0 if !self.fits(dev, 1, frames, 0) => {
                let most = last_fitting(frames, |f| self.fits(dev, 1, f, 0));
                bail!("{need}: use --frames {most} or fewer")
            }
            0 => {
                let most = last_fitting(text_len, |l| self.fits(dev, 1, frames, l));
                bail!("{need}: use a text of at most {most} tokens")
            }
            most => bail!("{need}: use {batch_flag} {most} or less"),
        }
    }
}

/// The largest n in 0..=hi with `fits(n)`, for a `fits` that holds up to some n and not above
/// it (0 when it holds for none above 0).
fn last_fitting(hi: usize, fits: impl Fn(usize) -> bool) -> usize {
    let (mut lo, mut hi) = (0, hi);
    while lo < hi {
        let mid = lo + (hi - lo).div_ceil(2);
        if fits(mid) {
            lo = mid;
        } else {
            hi = mid - 1;
        }
    }
    lo
}
