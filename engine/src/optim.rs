//! AdamW with global-norm gradient clipping, state on the device, and a learning-rate schedule.

use crate::ops::adam::AdamStep;
use crate::{Device, Tensor};

#[derive(Clone, Copy, Debug)]
pub struct AdamConfig {
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    pub weight_decay: f32,
    /// Clip the global gradient norm to this (0 = no clipping); the method uses 0.5.
    pub max_grad_norm: f32,
}

impl Default for AdamConfig {
    fn default() -> AdamConfig {
        AdamConfig { beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.0, max_grad_norm: 0.5 }
    }
}

/// The optimizer of a fixed list of parameters; updates them in place.
pub struct AdamW {
    pub cfg: AdamConfig,
    params: Vec<Tensor>,
    /// First and second moments, one pair per parameter.
    pub m: Vec<Tensor>,
    pub v: Vec<Tensor>,
    /// Per-parameter sums of squares, then the clip factor and the global norm.
    acc: Tensor,
    /// Steps taken (the bias corrections use it).
    pub step: u64,
    /// Each parameter's learning rate as a multiple of the one `update` is given (1 unless set).
    lr_scale: Vec<f32>,
}

impl AdamW {
    pub fn new(dev: &Device, params: &[Tensor], cfg: AdamConfig) -> AdamW {
        AdamW {
            cfg,
            params: params.to_vec(),
            m: params.iter().map(|p| dev.zeros(p.shape())).collect(),
            v: params.iter().map(|p| dev.zeros(p.shape())).collect(),
            acc: dev.zeros(&[params.len() + 2]),
            step: 0,
            lr_scale: vec![1.0; params.len()],
        }
    }

    /// Parameter `i` learns at `scale` times the rate of each update (a pretrained weight more
    /// slowly than a new module beside it).
    pub fn set_lr_scale(&mut self, i: usize, scale: f32) {
        self.lr_scale[i] = scale;
    }

    /// One update with `grads[i]` for parameter i (None: no gradient, left unchanged).
    pub fn update(&mut self, dev: &Device, grads: &[Option<Tensor>], lr: f32) {
        assert_eq!(grads.len(), self.params.len(), "AdamW: {} gradients for {} parameters", grads.len(), self.params.len());
        let n = self.params.len();
        for (i, g) in grads.iter().enumerate() {
            match g {
                Some(g) => dev.sumsq_into(g, &self.acc, i),
                None => dev.sumsq_into(&dev.zeros(&[1]), &self.acc, i),
            }
        }
        dev.clip_factor(&self.acc, n, self.cfg.max_grad_norm);
        self.step += 1;
        let t = self.step as i32;
        let mut s = AdamStep {
            lr,
            beta1: self.cfg.beta1,
            beta2: self.cfg.beta2,
            eps: self.cfg.eps,
            weight_decay: self.cfg.weight_decay,
            bc1: 1.0 - self.cfg.beta1.powi(t),
            bc2: 1.0 - self.cfg.beta2.powi(t),
        };
        for (i, g) in grads.iter().enumerate() {
            if let Some(g) = g {
                s.lr = lr * self.lr_scale[i];
                dev.adamw_update(&self.params[i], &self.m[i], &self.v[i], g, &self.acc, n, &s);
            }
        }
    }

    /// The global gradient norm of the last update, before clipping (reads back).
    pub fn last_grad_norm(&self) -> f32 {
        self.acc.to_vec()[self.params.len() + 1]
    }
}

/// An exponential moving average of parameters (`decay` per update), on the device: a
/// diffusion model sampled from the average of its recent weights instead of the last ones.
pub struct Ema {
    pub decay: f32,
    pub avg: Vec<Tensor>,
}

impl Ema {
    /// Starts at the parameters' current values.
    pub fn new(dev: &Device, params: &[Tensor], decay: f32) -> Ema {
        Ema { decay, avg: params.iter().map(|p| dev.tensor(p.shape(), &p.to_vec())).collect() }
    }

    /// The decay of update `step` (0-based): `decay`, but (1 + step) / (10 + step) while that is
    /// smaller, so that early on the average follows the weights instead of holding on to where
    /// they started (a fresh run's random initialisation).
    pub fn decay_at(&self, step: u64) -> f32 {
        self.decay.min((1.0 + step as f64) as f32 / (10.0 + step as f64) as f32)
    }

    /// Moves the average towards `params` after update `step`.
    pub fn update(&self, dev: &Device, params: &[Tensor], step: u64) {
        let decay = self.decay_at(step);
        for (a, p) in self.avg.iter().zip(params) {
            dev.ema_update(a, p, decay);
        }
    }
}

/// Learning rate by step: linear warm-up, then constant or cosine decay to `min_lr`.
#[derive(Clone, Copy, Debug)]
pub struct LrSchedule {
    pub base: f32,
    pub warmup: u64,
    /// Some(total steps) for cosine decay after warm-up.
    pub cosine_total: Option<u64>,
    pub min_lr: f32,
}

impl LrSchedule {
    pub fn constant(base: f32) -> LrSchedule {
        LrSchedule { base, warmup: 0, cosine_total: None, min_lr: 0.0 }
    }

    /// The rate for 0-indexed `step`.
    pub fn at(&self, step: u64) -> f32 {
        if step < self.warmup {
            return self.base * (step + 1) as f32 / self.warmup as f32;
        }
        match self.cosine_total {
            Some(total) if total > self.warmup => {
                let p = ((step - self.warmup) as f32 / (total - self.warmup) as f32).min(1.0);
                self.min_lr + 0.5 * (self.base - self.min_lr) * (1.0 + (std::f32::consts::PI * p).cos())
            }
            _ => self.base,
        }
    }
}
