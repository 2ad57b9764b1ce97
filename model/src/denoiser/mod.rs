//! The noise-prediction network of DESIGN.md ("The method"): per person a 4-d initial-state
//! token followed by F frames of 263 features; N blocks of self-attention, text
//! cross-attention, motion-to-motion cross-attention and a feed-forward net, each a residual
//! with timestep stylization; a small text transformer over frozen MiniLM token features.
//!
//! Both persons of B interactions run as one batch of 2B sequences — person 1 of every
//! interaction, then person 2 — through shared weights (`solo`, the single-person pretraining
//! model, runs B persons as B sequences). Everything is built from tape ops, so
//! one forward serves training (recording tape) and sampling (no-grad tape), on either backend.
//!
//! Parameter names follow the module tree, e.g. `blocks.3.motion_cross_attn.q.weight`;
//! Linear weights are stored [in, out].

mod config;
mod params;
mod plan;

pub use config::{Arch, Config, Target, MOTION_DIM, STATE_DIM, TEXT_IN};
pub use params::{Init, Linear, Norm, Params, SplitMix};

use anyhow::{bail, Result};
use engine::gpu::WEBGPU_MAX_BINDING_BYTES;
use engine::{Device, Ids, Keys, Tape, Tensor, Var};
use params::P;

const LN_EPS: f32 = 1e-5;

/// Attention projections (no output projection: the stylization's out layer plays that part).
struct Attn {
    norm: Norm,
    /// Norm of the key/value source when it differs from the queries' (text, other person).
    kv_norm: Option<Norm>,
    q: Linear,
    k: Linear,
    v: Linear,
    style: Style,
}

/// emb -> SiLU -> Linear -> (scale, shift); h' = LN(y)(1 + scale) + shift -> SiLU -> zero Linear.
/// The emb Linears of all sub-layers are applied as one fused matmul per part ([`Denoiser::prepare`]).
struct Style {
    emb: Linear,
    norm: Norm,
    out: Linear,
}

struct Block {
    self_attn: Attn,
    text_attn: Attn,
    motion_attn: Option<Attn>,
    ff1: Linear,
    ff2: Linear,
    ff_style: Style,
}

struct TextLayer {
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    norm1: Norm,
    ff1: Linear,
    ff2: Linear,
    norm2: Norm,
}

pub struct Denoiser {
    pub cfg: Config,
    pub arch: Arch,
    pub params: Params,
    dev: Device,
    motion_in: Linear,
    state_in: Linear,
    pos: P,
    person: Option<P>,
    time1: Linear,
    time2: Linear,
    text_in: Linear,
    text_layers: Vec<TextLayer>,
    text_norm: Norm,
    text_proj: Linear,
    blocks: Vec<Block>,
    motion_out: Linear,
    state_out: Linear,
    time_table: Tensor,
}

/// Text encoded for a batch: what every denoising step of one sample reuses.
pub struct TextContext {
    /// Pooled text projected to the embedding width, [S, E].
    pub emb: Var,
    /// Per block, the text cross-attention keys and values [S, L, D].
    pub kv: Vec<(Var, Var)>,
    /// Per block, on a no-grad tape where the device takes them, the text queries' Linear
    /// folded into the keys ([`Device::fold_queries`]): every step of a sample reuses them.
    pub folded: Vec<Option<Tensor>>,
    pub valid: Ids,
}

/// Weights combined once per step (training) or once per sample (sampling).
pub struct Prepared {
    /// The stylization emb Linears of consecutive sub-layers side by side, `per_part` of them
    /// per part: [E, per_part·2D], and its bias plus 1 on the scale columns, so that the product
    /// gives (1 + scale, shift) directly.
    style: Vec<(Var, Var)>,
    per_part: usize,
    /// Per block, the self-attention's q, k and v Linears side by side ([D, 3D] and its bias),
    /// and the motion cross-attention's k and v ([D, 2D]): one wider product each instead of
    /// three or two narrow ones, which run at a lower rate (the sampler's step is mostly these).
    qkv: Vec<(Var, Var)>,
    cross_kv: Vec<Option<(Var, Var)>>,
}

/// Key-padding counts, the person index of each sequence (where the model embeds it) and, for
/// `single`, the packing of both persons into one sequence.
pub struct Masks {
    frames: usize,
    valid: Ids,
    other_valid: Option<Ids>,
    person: Option<Ids>,
    /// (pack, unpack).
    single: Option<(Ids, Ids)>,
}

/// Token features for S texts: [S, L, 384] with S lengths (0 = the all-masked, unconditional text).
pub struct TextBatch {
    pub tokens: Tensor,
    pub lengths: Vec<usize>,
}

impl Denoiser {
    /// A model with its initial weights drawn from `seed`.
    pub fn new(dev: &Device, cfg: &Config, arch: Arch, seed: u64) -> Denoiser {
        let m = Denoiser::build(dev, cfg, arch);
        m.params.init(dev, seed, false);
        m
    }

    /// The structure with all parameters allocated (zeros); call `params.init` or load weights.
    pub fn build(dev: &Device, cfg: &Config, arch: Arch) -> Denoiser {
        let mut p = Params::new();
        let (d, e, dt) = (cfg.d, cfg.emb(), cfg.text_d);
        let motion_in = p.linear(dev, "motion_in", MOTION_DIM, d);
        let state_in = p.linear(dev, "state_in", STATE_DIM, d);
        let pos = p.add(dev, "pos".into(), &[cfg.max_frames, d], Init::Normal);
        // The twins' starts at zero: the weight-shared twin, until it learns to tell them apart.
        let person_init = match arch {
            Arch::Single => Some(Init::Normal),
            Arch::Twin | Arch::TwinNoCross if cfg.person_embedding => Some(Init::Const(0.0)),
            _ => None,
        };
        let person = person_init.map(|init| p.add(dev, "person".into(), &[2, d], init));
        let time1 = p.linear(dev, "time_embed.0", d, e);
        let time2 = p.linear(dev, "time_embed.2", e, e);
        let text_in = p.linear(dev, "text_in", TEXT_IN, dt);
        let text_layers = (0..cfg.text_layers)
            .map(|i| {
                let n = format!("text_layers.{i}");
                TextLayer {
                    q: p.linear(dev, &format!("{n}.attn.q"), dt, dt),
                    k: p.linear(dev, &format!("{n}.attn.k"), dt, dt),
                    v: p.linear(dev, &format!("{n}.attn.v"), dt, dt),
                    out: p.linear(dev, &format!("{n}.attn.out"), dt, dt),
                    norm1: p.norm(dev, &format!("{n}.norm1"), dt),
                    ff1: p.linear(dev, &format!("{n}.ff1"), dt, cfg.text_ff),
                    ff2: p.linear(dev, &format!("{n}.ff2"), cfg.text_ff, dt),
                    norm2: p.norm(dev, &format!("{n}.norm2"), dt),
                }
            })
            .collect();
        let text_norm = p.norm(dev, "text_norm", dt);
        let text_proj = p.linear(dev, "text_proj", dt, e);
        let style = |p: &mut Params, n: &str| Style {
            emb: p.linear(dev, &format!("{n}.style.emb"), e, 2 * d),
            norm: p.norm(dev, &format!("{n}.style.norm"), d),
            out: p.zero_linear(dev, &format!("{n}.style.out"), d, d),
        };
        let attn = |p: &mut Params, n: &str, kv_norm: bool, kv_in: usize| Attn {
            norm: p.norm(dev, &format!("{n}.norm"), d),
            kv_norm: kv_norm.then(|| p.norm(dev, &format!("{n}.kv_norm"), kv_in)),
            q: p.linear(dev, &format!("{n}.q"), d, d),
            k: p.linear(dev, &format!("{n}.k"), kv_in, d),
            v: p.linear(dev, &format!("{n}.v"), kv_in, d),
            style: style(p, n),
        };
        let blocks = (0..cfg.blocks)
            .map(|i| {
                let n = format!("blocks.{i}");
                Block {
                    self_attn: attn(&mut p, &format!("{n}.self_attn"), false, d),
                    text_attn: attn(&mut p, &format!("{n}.text_cross_attn"), true, dt),
                    motion_attn: (arch == Arch::Twin).then(|| attn(&mut p, &format!("{n}.motion_cross_attn"), true, d)),
                    ff1: p.linear(dev, &format!("{n}.ff.1"), d, cfg.ff),
                    ff2: p.linear(dev, &format!("{n}.ff.2"), cfg.ff, d),
                    ff_style: style(&mut p, &format!("{n}.ff")),
                }
            })
            .collect();
        let motion_out = p.linear(dev, "motion_out", d, MOTION_DIM);
        let state_out = p.linear(dev, "state_out", d, STATE_DIM);
        Denoiser {
            cfg: cfg.clone(),
            arch,
            params: p,
            dev: dev.clone(),
            motion_in,
            state_in,
            pos,
            person,
            time1,
            time2,
            text_in,
            text_layers,
            text_norm,
            text_proj,
            blocks,
            motion_out,
            state_out,
            time_table: dev.tensor(&[crate::diffusion::STEPS, cfg.d], &engine::ops::ddpm::timestep_table(crate::diffusion::STEPS, cfg.d)),
        }
    }

    pub fn device(&self) -> &Device {
        &self.dev
    }

    fn styles(&self) -> Vec<&Style> {
        let mut s = Vec::new();
        for b in &self.blocks {
            s.push(&b.self_attn.style);
            s.push(&b.text_attn.style);
            if let Some(m) = &b.motion_attn {
                s.push(&m.style);
            }
            s.push(&b.ff_style);
        }
        s
    }

    /// Stylised sub-layers whose emb Linears are fused into one weight: all of them, unless
    /// that weight would pass WebGPU's binding limit (`paper`: 32 x [2048, 1024] is 256 MiB),
    /// then as many as split them evenly into parts within it. The same on every backend.
    pub fn style_sublayers_per_part(&self) -> usize {
        let total = self.styles().len();
        let per_sublayer = self.cfg.emb() * 2 * self.cfg.d;
        let fit = (WEBGPU_MAX_BINDING_BYTES as usize / 4 / per_sublayer).clamp(1, total.max(1));
        total.div_ceil(total.div_ceil(fit).max(1))
    }

    /// Concatenates the stylization emb Linears so a step projects them all in one matmul per
    /// part (one part for tiny and small, two for paper).
    pub fn prepare(&self, tape: &Tape, v: &[Var]) -> Prepared {
        let styles = self.styles();
        let per_part = self.style_sublayers_per_part();
        let d = self.cfg.d;
        let style = styles
            .chunks(per_part)
            .map(|part| {
                let ws: Vec<&Var> = part.iter().map(|s| &v[s.emb.w]).collect();
                let bs: Vec<&Var> = part.iter().map(|s| &v[s.emb.b]).collect();
                // The "1 +" of every (1 + scale) folded into the fused bias once, not per sub-layer.
                let ones: Vec<f32> = (0..part.len() * 2 * d).map(|i| if i % (2 * d) < d { 1.0 } else { 0.0 }).collect();
                let ones = tape.constant(&tape.device().tensor(&[ones.len()], &ones));
                (tape.concat(&ws, 1), tape.add(&tape.concat(&bs, 0), &ones))
            })
            .collect();
        let side_by_side = |ls: &[&Linear]| {
            let (ws, bs): (Vec<&Var>, Vec<&Var>) = ls.iter().map(|l| (&v[l.w], &v[l.b])).unzip();
            (tape.concat(&ws, 1), tape.concat(&bs, 0))
        };
        let qkv = self.blocks.iter().map(|b| side_by_side(&[&b.self_attn.q, &b.self_attn.k, &b.self_attn.v])).collect();
        let cross_kv = self.blocks.iter().map(|b| b.motion_attn.as_ref().map(|a| side_by_side(&[&a.k, &a.v]))).collect();
        Prepared { style, per_part, qkv, cross_kv }
    }

    fn lin(&self, tape: &Tape, v: &[Var], l: &Linear, x: &Var) -> Var {
        tape.linear(x, &v[l.w], Some(&v[l.b]))
    }

    fn norm(&self, tape: &Tape, v: &[Var], n: &Norm, x: &Var) -> Var {
        tape.layer_norm(x, Some((&v[n.g], &v[n.b])), LN_EPS)
    }

    /// The text transformer (post-norm layers, padding masked) over S texts; its masked mean,
    /// projected, joins the timestep embedding; each block's text keys/values are computed here
    /// once.
    pub fn encode_text(&self, tape: &Tape, v: &[Var], text: &TextBatch) -> TextContext {
        self.encode_tokens(tape, v, &tape.constant(&text.tokens), &text.lengths)
    }

    /// [`Denoiser::encode_text`] of token features given as a tape variable [S, L, 384] (learned
    /// condition vectors in place of sentences, for role labelling), `lengths` valid per text.
    pub fn encode_tokens(&self, tape: &Tape, v: &[Var], tokens: &Var, lengths: &[usize]) -> TextContext {
        let dev = tape.device();
        let s = lengths.len();
        assert_eq!(tokens.shape()[0], s, "text tokens {:?} for {s} lengths", tokens.shape());
        let l = tokens.shape()[1];
        let valid = dev.ids(&lengths.iter().map(|&n| n as u32).collect::<Vec<_>>());
        let mut x = self.lin(tape, v, &self.text_in, tokens);
        for tl in &self.text_layers {
            let (q, k, val) = (self.lin(tape, v, &tl.q, &x), self.lin(tape, v, &tl.k, &x), self.lin(tape, v, &tl.v, &x));
            let a = tape.attention(&q, &k, &val, &valid, self.cfg.text_heads);
            x = self.norm(tape, v, &tl.norm1, &tape.add(&x, &self.lin(tape, v, &tl.out, &a)));
            let f = self.lin(tape, v, &tl.ff2, &tape.gelu(&self.lin(tape, v, &tl.ff1, &x)));
            x = self.norm(tape, v, &tl.norm2, &tape.add(&x, &f));
        }
        let xf = self.norm(tape, v, &self.text_norm, &x);
        // Masked mean over the valid tokens (an empty text pools to zero).
        let mut w = vec![0f32; s * l];
        for (i, &n) in lengths.iter().enumerate() {
            w[i * l..i * l + n.min(l)].fill(1.0 / n.max(1) as f32);
        }
        let w = tape.constant(&dev.tensor(&[s, l, 1], &w));
        let pooled = tape.reshape(&tape.sum(&tape.mul(&xf, &w), 1), &[s, self.cfg.text_d]);
        let emb = self.lin(tape, v, &self.text_proj, &pooled);
        let kv: Vec<(Var, Var)> = self
            .blocks
            .iter()
            .map(|b| {
                let a = &b.text_attn;
                let t = self.norm(tape, v, a.kv_norm.as_ref().unwrap(), &xf);
                (self.lin(tape, v, &a.k, &t), self.lin(tape, v, &a.v, &t))
            })
            .collect();
        let folded = self.blocks.iter().zip(&kv).map(|(b, (k, _))| (!tape.records()).then(|| dev.fold_queries(v[b.text_attn.q.w].value(), v[b.text_attn.q.b].value(), k.value(), self.cfg.heads)).flatten()).collect();
        TextContext { emb, kv, folded, valid }
    }

    /// Masks and row maps of a batch with `lengths` valid frames per person-sequence (2B) of
    /// `frames` frames: built once per training step, or once per sample.
    pub fn masks(&self, dev: &Device, lengths: &[usize], frames: usize) -> Masks {
        let b2 = lengths.len();
        let b = b2 / 2;
        let n = frames + 1;
        let valid_of = |l: &[usize]| -> Ids { dev.ids(&l.iter().map(|&l| (l.min(frames) + 1) as u32).collect::<Vec<_>>()) };
        let person = self.person.map(|_| dev.ids(&(0..b2).map(|i| (i >= b) as u32).collect::<Vec<_>>()));
        match self.arch {
            Arch::Single => {
                let (pack, unpack, valid) = single_layout(b, n, lengths);
                Masks { frames, valid: dev.ids(&valid), other_valid: None, person, single: Some((dev.ids(&pack), dev.ids(&unpack))) }
            }
            Arch::Twin => {
                let swapped: Vec<usize> = (0..b2).map(|i| lengths[(i + b) % b2]).collect();
                Masks { frames, valid: valid_of(lengths), other_valid: Some(valid_of(&swapped)), person, single: None }
            }
            Arch::TwinNoCross | Arch::Solo => Masks { frames, valid: valid_of(lengths), other_valid: None, person, single: None },
        }
    }

    /// The sinusoidal features of every timestep, [T, D] on the device.
    pub fn time_table(&self) -> &Tensor {
        &self.time_table
    }

    /// Sinusoidal features of timestep `t[b]` per text row (person 1 rows, then person 2 rows;
    /// one row per pair for `single`, per person for `solo`): [rows, D].
    pub fn time_features(&self, dev: &Device, t: &[u32]) -> Tensor {
        let ts: Vec<u32> = if self.arch == Arch::Single { t.to_vec() } else { repeat_per_person(t, self.arch.persons()) };
        dev.timestep_embedding(&self.time_table, &dev.ids(&ts))
    }

    /// The network's prediction (noise or x_0, as `cfg.target` says) for motion [2B, F, 263] and
    /// state [2B, 4] with the timestep features `time` ([rows, D] from
    /// [`Denoiser::time_features`], or [1, D] shared by all), the `masks` of the batch and the
    /// text of [`Denoiser::encode_text`] (2B texts, or B for `single`). Returns (motion, state).
    #[allow(clippy::too_many_arguments)]
    pub fn forward(&self, tape: &Tape, v: &[Var], prep: &Prepared, motion: &Var, state: &Var, time: &Var, masks: &Masks, text: &TextContext) -> (Var, Var) {
        let temb = self.time_embedding(tape, v, time);
        let style = self.style_products(tape, prep, &tape.add(&text.emb, &temb));
        self.forward_styled(tape, v, prep, motion, state, &style, masks, text)
    }

    fn time_embedding(&self, tape: &Tape, v: &[Var], time: &Var) -> Var {
        self.lin(tape, v, &self.time2, &tape.silu(&self.lin(tape, v, &self.time1, time)))
    }

    /// Every sub-layer's (1 + scale, shift) from the conditioning embedding (pooled text plus
    /// timestep embedding), [rows, E]: one product per part, [rows, per_part·2D].
    fn style_products(&self, tape: &Tape, prep: &Prepared, emb: &Var) -> Vec<Var> {
        let emb = tape.silu(emb);
        prep.style.iter().map(|(w, b)| tape.matmul(&emb, w, false, false, Some(b))).collect()
    }

    /// The stylization inputs of C sampling steps at once, for their timestep features `times`
    /// [C, D] and the S texts of `text`: per part [C·S, per_part·2D], step c's rows from c·S. They
    /// depend on the step only through t, so a sampler computes them for a run of steps in one
    /// product (at one interaction the per-step product is a matrix-vector one, bound by
    /// reading the weights) and slices each step's rows with [`Denoiser::step_styles`].
    pub fn styles_of_steps(&self, tape: &Tape, v: &[Var], prep: &Prepared, times: &Var, text: &TextContext) -> Vec<Var> {
        let (c, s, e) = (times.shape()[0], text.emb.shape()[0], self.cfg.emb());
        let temb = tape.reshape(&self.time_embedding(tape, v, times), &[c, 1, e]);
        let emb = tape.add(&tape.reshape(&text.emb, &[1, s, e]), &temb);
        self.style_products(tape, prep, &tape.reshape(&emb, &[c * s, e]))
    }

    /// Step `c`'s rows of [`Denoiser::styles_of_steps`] for S texts.
    pub fn step_styles(&self, tape: &Tape, styles: &[Var], c: usize, s: usize) -> Vec<Var> {
        styles.iter().map(|p| tape.slice(p, 0, c * s, s)).collect()
    }

    /// [`Denoiser::forward`] with the stylization inputs given (from [`Denoiser::styles_of_steps`]
    /// when sampling).
    #[allow(clippy::too_many_arguments)]
    pub fn forward_styled(&self, tape: &Tape, v: &[Var], prep: &Prepared, motion: &Var, state: &Var, style: &[Var], masks: &Masks, text: &TextContext) -> (Var, Var) {
        let (b2, f) = (motion.shape()[0], motion.shape()[1]);
        let b = b2 / 2;
        let d = self.cfg.d;
        assert!(b2 % self.arch.persons() == 0 && state.shape() == [b2, STATE_DIM] && masks.frames == f, "forward: motion {:?}, state {:?}, masks for {} frames", motion.shape(), state.shape(), masks.frames);
        assert!(f <= self.cfg.max_frames, "forward: {f} frames above the model's {}", self.cfg.max_frames);
        let rows = if self.arch == Arch::Single { b } else { b2 };
        assert_eq!(text.emb.shape()[0], rows, "forward: {} texts for {rows} sequences", text.emb.shape()[0]);
        assert!(style.len() == prep.style.len() && style.iter().all(|p| p.shape()[0] == rows), "forward: stylization inputs for {rows} texts expected");

        // Tokens: the state token, then the frames with learned positions.
        let hs = tape.reshape(&self.lin(tape, v, &self.state_in, state), &[b2, 1, d]);
        let hm = tape.add(&self.lin(tape, v, &self.motion_in, motion), &tape.slice(&v[self.pos], 0, 0, f));
        let mut h = tape.concat(&[&hs, &hm], 1);
        let n = f + 1;
        if let Some(person) = &masks.person {
            let pe = tape.gather_rows(&v[self.person.unwrap()], person);
            h = tape.add(&h, &tape.reshape(&pe, &[b2, 1, d]));
        }
        if let Some((pack, _)) = &masks.single {
            h = tape.reshape(&tape.gather_rows(&tape.reshape(&h, &[b2 * n, d]), pack), &[b, 2 * n, d]);
        }
        let valid = &masks.valid;

        let mut slot = 0;
        // h + the stylised sub-layer output y: out(SiLU(LN(y)(1 + scale) + shift)), its residual
        // added inside the out Linear's product.
        let mut styled = |tape: &Tape, s: &Style, h: &Var, y: &Var| -> Var {
            let (part, at) = (&style[slot / prep.per_part], (slot % prep.per_part) * 2 * d);
            let scale1 = tape.reshape(&tape.slice(part, 1, at, d), &[rows, 1, d]);
            let shift = tape.reshape(&tape.slice(part, 1, at + d, d), &[rows, 1, d]);
            slot += 1;
            let n = &s.norm;
            tape.norm_linear(y, Some((&v[n.g], &v[n.b])), LN_EPS, Some((&scale1, &shift)), &v[s.out.w], Some(&v[s.out.b]), Some(h))
        };
        let affine = |n: &Norm| Some((&v[n.g], &v[n.b]));
        for (i, blk) in self.blocks.iter().enumerate() {
            let heads = self.cfg.heads;
            let a = &blk.self_attn;
            let (w, bias) = &prep.qkv[i];
            let y = tape.norm_linear_attention(&h, affine(&a.norm), LN_EPS, w, Some(bias), Keys::Fused, valid, heads);
            h = styled(tape, &a.style, &h, &y);

            let a = &blk.text_attn;
            let (k, val) = &text.kv[i];
            let keys = Keys::Given { k, v: val, folded: text.folded[i].as_ref() };
            let y = tape.norm_linear_attention(&h, affine(&a.norm), LN_EPS, &v[a.q.w], Some(&v[a.q.b]), keys, &text.valid, heads);
            h = styled(tape, &a.style, &h, &y);

            if let Some(a) = &blk.motion_attn {
                // Keys and values from the other person's rows: those of every row, read from
                // the other half of the batch (the norm and the Linears act row by row).
                let (w, bias) = prep.cross_kv[i].as_ref().unwrap();
                let keys = Keys::OtherPerson { affine: affine(a.kv_norm.as_ref().unwrap()), w, b: Some(bias) };
                let y = tape.norm_linear_attention(&h, affine(&a.norm), LN_EPS, &v[a.q.w], Some(&v[a.q.b]), keys, masks.other_valid.as_ref().unwrap(), heads);
                h = styled(tape, &a.style, &h, &y);
            }

            let y = self.lin(tape, v, &blk.ff2, &tape.linear_gelu(&h, &v[blk.ff1.w], Some(&v[blk.ff1.b])));
            h = styled(tape, &blk.ff_style, &h, &y);
        }

        if let Some((_, unpack)) = &masks.single {
            h = tape.reshape(&tape.gather_rows(&tape.reshape(&h, &[b * 2 * n, d]), unpack), &[b2, n, d]);
        }
        let eps_state = tape.reshape(&self.lin(tape, v, &self.state_out, &tape.slice(&h, 1, 0, 1)), &[b2, STATE_DIM]);
        let eps_motion = self.lin(tape, v, &self.motion_out, &tape.slice(&h, 1, 1, f));
        (eps_motion, eps_state)
    }

    /// Checks that a checkpoint's metadata describes this architecture and size.
    pub fn check_meta(meta: &engine::checkpoint::Metadata) -> Result<(Config, Arch)> {
        let arch: Arch = meta.get("arch").map(String::as_str).unwrap_or("").parse()?;
        let Some(cfg) = meta.get("config") else { bail!("checkpoint metadata has no 'config'") };
        let cfg: Config = serde_json::from_str(cfg).map_err(|e| anyhow::anyhow!("checkpoint metadata 'config' is not valid: {e}"))?;
        Ok((cfg, arch))
    }
}

/// `t` (one value per sample) once per person: person 1's rows, then person 2's.
pub fn repeat_per_person<T: Copy>(t: &[T], persons: usize) -> Vec<T> {
    (0..persons).flat_map(|_| t.iter().copied()).collect()
}

/// Row maps for `single`: both persons of interaction b share one sequence of 2n slots,
/// person 1's valid tokens, then person 2's, then padding, so that key padding stays a valid
/// prefix. The map is a permutation. Returns (pack: slot -> person row, unpack: its inverse,
/// valid counts).
fn single_layout(b: usize, n: usize, lengths: &[usize]) -> (Vec<u32>, Vec<u32>, Vec<u32>) {
    let mut pack = vec![0u32; b * 2 * n];
    let mut unpack = vec![0u32; 2 * b * n];
    let mut valid = vec![0u32; b];
    for i in 0..b {
        let (l1, l2) = (lengths[i].min(n - 1) + 1, lengths[b + i].min(n - 1) + 1);
        let base = i * 2 * n;
        // Padding slots take the padding rows of either person, in order (masked anyway).
        let mut pad_rows = (l1..n).map(|j| i * n + j).chain((l2..n).map(|j| (b + i) * n + j));
        for j in 0..2 * n {
            let row = if j < l1 {
                i * n + j
            } else if j < l1 + l2 {
                (b + i) * n + (j - l1)
            } else {
                pad_rows.next().unwrap()
            };
            pack[base + j] = row as u32;
            unpack[row] = (base + j) as u32;
        }
        valid[i] = (l1 + l2) as u32;
    }
    (pack, unpack, valid)
}
