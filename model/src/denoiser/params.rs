//! The denoiser's parameters: named device tensors with their initialisation, and their binding
//! onto a tape for one forward pass.

use engine::{Device, Tape, Tensor, Var};

/// How a parameter starts.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Init {
    /// PyTorch's Linear default: uniform in ±1/sqrt(fan_in).
    Uniform { fan_in: usize },
    Const(f32),
    /// Standard normal (learned positional and person embeddings).
    Normal,
}

/// Index of a parameter in [`Params`].
pub type P = usize;

#[derive(Clone, Copy, Debug)]
pub struct Linear {
    pub w: P,
    pub b: P,
}

#[derive(Clone, Copy, Debug)]
pub struct Norm {
    pub g: P,
    pub b: P,
}

pub struct Params {
    pub names: Vec<String>,
    pub tensors: Vec<Tensor>,
    pub inits: Vec<Init>,
    /// Zero-initialised outputs (stylization out layers): what `init` zeroes and tests randomise.
    pub zero: Vec<bool>,
}

impl Params {
    pub fn new() -> Params {
        Params { names: Vec::new(), tensors: Vec::new(), inits: Vec::new(), zero: Vec::new() }
    }

    pub fn add(&mut self, dev: &Device, name: String, shape: &[usize], init: Init) -> P {
        self.names.push(name);
        self.tensors.push(dev.zeros(shape));
        self.inits.push(init);
        self.zero.push(false);
        self.tensors.len() - 1
    }

    /// Weight [in, out] and bias [out]: `x · W + b`.
    pub fn linear(&mut self, dev: &Device, name: &str, inp: usize, out: usize) -> Linear {
        let init = Init::Uniform { fan_in: inp };
        Linear { w: self.add(dev, format!("{name}.weight"), &[inp, out], init), b: self.add(dev, format!("{name}.bias"), &[out], init) }
    }

    /// A Linear whose weight and bias start at zero.
    pub fn zero_linear(&mut self, dev: &Device, name: &str, inp: usize, out: usize) -> Linear {
        let l = self.linear(dev, name, inp, out);
        self.zero[l.w] = true;
        self.zero[l.b] = true;
        l
    }

    pub fn norm(&mut self, dev: &Device, name: &str, d: usize) -> Norm {
        Norm { g: self.add(dev, format!("{name}.weight"), &[d], Init::Const(1.0)), b: self.add(dev, format!("{name}.bias"), &[d], Init::Const(0.0)) }
    }

    pub fn count(&self) -> usize {
        self.tensors.iter().map(Tensor::numel).sum()
    }

    /// Writes every parameter's initial values, drawn from `seed` (zero-init ones zeroed unless
    /// `randomise_zero`, which tests use so that no output layer is trivially zero).
    pub fn init(&self, dev: &Device, seed: u64, randomise_zero: bool) {
        for (i, t) in self.tensors.iter().enumerate() {
            let mut rng = SplitMix::new(seed ^ (i as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15));
            let n = t.numel();
            let values: Vec<f32> = match (self.inits[i], self.zero[i] && !randomise_zero) {
                (_, true) => vec![0.0; n],
                (Init::Uniform { fan_in }, _) => {
                    let a = 1.0 / (fan_in as f64).sqrt();
                    (0..n).map(|_| ((rng.unit() * 2.0 - 1.0) * a) as f32).collect()
                }
                // Tests randomise constants too, around their value.
                (Init::Const(c), _) if randomise_zero => (0..n).map(|_| c + (rng.unit() as f32 - 0.5)).collect(),
                (Init::Const(c), _) => vec![c; n],
                (Init::Normal, _) => (0..n).map(|_| rng.normal() as f32).collect(),
            };
            dev.write(t, &values);
        }
    }

    /// Every parameter as a tape leaf, in order.
    pub fn bind(&self, tape: &Tape) -> Vec<Var> {
        self.tensors.iter().map(|t| tape.param(t)).collect()
    }

    pub fn named(&self) -> Vec<(String, Tensor)> {
        self.names.iter().cloned().zip(self.tensors.iter().cloned()).collect()
    }
}

impl Default for Params {
    fn default() -> Self {
        Params::new()
    }
}

/// A small seeded generator (splitmix64) for initialisation and data order.
#[derive(Clone, Debug)]
pub struct SplitMix(u64);

impl SplitMix {
    pub fn new(seed: u64) -> SplitMix {
        SplitMix(seed)
    }

    /// A generator for item `index` of `stream` under `seed`, independent of all others.
    pub fn derive(seed: u64, stream: u64, index: u64) -> SplitMix {
        let mut s = SplitMix(seed ^ stream.wrapping_mul(0xD1B5_4A32_D192_ED03));
        s.next_u64();
        SplitMix(s.next_u64() ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15))
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }

    pub fn normal(&mut self) -> f64 {
        let u1 = self.unit().max(1e-300);
        let u2 = self.unit();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }

    pub fn shuffle<T>(&mut self, items: &mut [T]) {
        for i in (1..items.len()).rev() {
            items.swap(i, self.below(i + 1));
        }
    }
}
