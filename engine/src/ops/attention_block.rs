//! One attention sub-layer's products and attention as one op: q (and k, v) = LN(x)·W + b,
//! then attention. On the CPU each core takes its batch entries a few at a time (and, done with
//! its own, the other core's last ones: `cpu::parallel_units`), multiplies
//! their rows into a scratch that stays in L2 and attends over it at once: sampling 16
//! interactions, the separate ops wrote each block's q/k/v (3 MB) out and read it back, and
//! attention then read its rows from memory (a head of 61 keys took 7.4 us in the step
//! against 4.5 us on rows in cache; README "Speed on a CPU"). The GPU, and a recording tape
//! (whose backward needs the products' outputs), run the separate ops, as does the CPU where
//! its attention kernel does not apply.
//!
//! The text's keys stay fixed over a sample, so there the CPU takes the queries' Linear folded
//! into them once ([`Device::fold_queries`]): the scores come from one product of heads·Lk
//! columns per row (80 for `small`'s 4 heads of 20 tokens) in place of the query product of D
//! (128) and the heads' dot products. Sampling 16 interactions, the text sub-layers went from
//! 7.8% of the step (3.42-3.45 ms) to 6.3% (2.52-2.58 ms); `bench sample --ab` against the
//! unfolded path gave 1.014-1.025 (16 interactions) and 1.027 (one).

use super::attention::AttentionInputs;
use super::matmul::{Matmul, Norm};
#[cfg(target_arch = "x86_64")]
use super::matmul::{norm_product_rows, norm_product_rows_packed, NormData};
#[cfg(target_arch = "x86_64")]
use crate::cpu::product;
use crate::{Device, Ids, Tensor};

/// Where an attention sub-layer's keys and values come from.
#[derive(Clone, Copy)]
pub enum KeysFrom<'a> {
    /// The product's own output: q, k and v side by side (W [D, 3D]).
    Fused,
    /// LN(x)·w + b over the other person's rows (W [D, 2D], k and v side by side): entry b's
    /// keys are entry (b + B/2) mod B's, as [`AttentionInputs::fused_kv`] with `swap_halves`.
    OtherPerson { norm: Norm<'a>, w: &'a Tensor, b: Option<&'a Tensor> },
    /// Given k and v [B, Lk, D] (the text's, computed once per sample), and where the CPU
    /// path takes it, the queries' weights folded into the keys ([`Device::fold_queries`]) for
    /// these w, b and k.
    Given { k: &'a Tensor, v: &'a Tensor, folded: Option<&'a Tensor> },
}

/// Batch entries one core multiplies and attends over together (two of 61 rows: q/k/v of
/// 183 KiB).
#[cfg(target_arch = "x86_64")]
const ENTRIES: usize = 2;

#[cfg(target_arch = "x86_64")]
thread_local! {
    /// The attention kernel's buffers, kept per thread across pieces.
    static SCRATCH: std::cell::RefCell<crate::cpu::attention::Scratch> = std::cell::RefCell::new(Default::default());
}

/// Columns of each entry's folded queries for `heads` heads of `lk` keys: the scores of all
/// heads side by side, to whole vectors of AVX2 (the product kernel's width).
fn folded_columns(heads: usize, lk: usize) -> usize {
    (heads * lk).next_multiple_of(8)
}

impl Device {
    /// The queries' Linear (w [D, D], b [D]) folded into given keys k [B, Lk, D] for
    /// attention in `heads` heads: per entry, M = scale·W_h·K_hᵀ and c = scale·b_h·K_hᵀ side by
    /// side over the heads, [B, D + 1, n] (n = heads·Lk to whole vectors, the rest zero), so that
    /// the scores are LN(x)·M + c, one product of n columns per row in place of the query
    /// product of D and the dot products. For keys that stay fixed over many calls (a sample's
    /// text): None where that costs more (heads·Lk near D or above) or where the CPU path of
    /// [`Device::norm_matmul_attention`] does not take it (the GPU; keys past its kernel's).
    pub fn fold_queries(&self, w: &Tensor, b: &Tensor, k: &Tensor, heads: usize) -> Option<Tensor> {
        let d = w.dim(0);
        assert!(k.rank() == 3 && k.dim(-1) == d && w.shape() == [d, d] && b.shape() == [d] && heads > 0 && d.is_multiple_of(heads), "fold_queries: w {:?} and b {:?} for keys {:?} in {heads} heads", w.shape(), b.shape(), k.shape());
        #[cfg(target_arch = "x86_64")]
        if let Device::Cpu(_) = self {
            let (entries, lk) = (k.shape()[0], k.shape()[1]);
            let n = folded_columns(heads, lk);
            let applies = crate::cpu::attention::lanes_for(d / heads).is_some() && (1..=crate::cpu::attention::MAX_KEYS).contains(&lk);
            if !applies || n >= d + lk {
                return None;
            }
            let _t = crate::trace::op("fold_queries");
            let dh = d / heads;
            let scale = 1.0 / (dh as f32).sqrt();
            let (ws, bs, ks) = (w.cpu(), b.cpu(), k.cpu());
            let out = self.zeros(&[entries, d + 1, n]);
            let mut o = out.cpu_mut();
            crate::cpu::for_chunks(&mut o, (d + 1) * n, |e, m| {
                for h in 0..heads {
                    let cols = h * dh..(h + 1) * dh;
                    for j in 0..lk {
                        let key = &ks[(e * lk + j) * d..][cols.clone()];
                        // Row c of M: W's row c over this head's columns, dotted with key j.
                        for (c, row) in ws.chunks(d).chain(std::iter::once(&bs[..])).enumerate() {
                            m[c * n + h * lk + j] = scale * row[cols.clone()].iter().zip(key).map(|(w, k)| w * k).sum::<f32>();
                        }
                    }
                }
            });
            drop(o);
            return Some(out);
        }
        None
    }

    /// Attention of q = LN(x)·w + b (x [B, L, D] normalised by `norm`; w [D, D], or [D, 3D]
    /// with [`KeysFrom::Fused`]) over the keys and values `keys` names, the first `valid[b]`
    /// keys of entry b, in `heads` heads: [B, L, D], the values of the separate ops
    /// ([`Device::norm_matmul`], then [`Device::attention`]).
    #[allow(clippy::too_many_arguments)]
    pub fn norm_matmul_attention(&self, x: &Tensor, norm: Norm, w: &Tensor, b: Option<&Tensor>, keys: KeysFrom, valid: &Ids, heads: usize) -> Tensor {
        assert!(x.rank() == 3 && w.rank() == 2 && w.dim(0) == x.dim(-1), "norm_matmul_attention: x {:?} times w {:?}", x.shape(), w.shape());
        let (entries, l, d) = (x.shape()[0], x.shape()[1], x.shape()[2]);
        let want = if matches!(keys, KeysFrom::Fused) { 3 * d } else { d };
        assert_eq!(w.dim(1), want, "norm_matmul_attention: w {:?} for x {:?} (q{} side by side)", w.shape(), x.shape(), if want > d { ", k and v" } else { "" });
        // (Only the CPU path reads the key count; every target checks the shapes.)
        #[cfg_attr(not(target_arch = "x86_64"), allow(unused_variables))]
        let lk = match keys {
            KeysFrom::Given { k, v, folded } => {
                assert!(k.rank() == 3 && k.shape() == v.shape() && k.shape()[0] == entries && k.shape()[2] == d, "norm_matmul_attention: keys {:?} and values {:?} for x {:?}", k.shape(), v.shape(), x.shape());
                let lk = k.shape()[1];
                assert!(folded.is_none_or(|f| f.shape() == [entries, d + 1, folded_columns(heads, lk)]), "norm_matmul_attention: folded queries {:?} for keys {:?} in {heads} heads", folded.map(|f| f.shape().to_vec()), k.shape());
                lk
            }
            KeysFrom::OtherPerson { w: kw, .. } => {
                assert!(kw.shape() == [d, 2 * d] && entries % 2 == 0, "norm_matmul_attention: the other person's keys need w [{d}, {}] and an even batch, got {:?} and {entries}", 2 * d, kw.shape());
                l
            }
            KeysFrom::Fused => l,
        };
        assert!(heads > 0 && d % heads == 0 && valid.len() == entries, "norm_matmul_attention: {heads} heads of width {d}, {} valid counts for {entries} entries", valid.len());
        #[cfg(target_arch = "x86_64")]
        if let Device::Cpu(_) = self {
            if let Some(lanes) = crate::cpu::attention::lanes_for(d / heads).filter(|_| (1..=crate::cpu::attention::MAX_KEYS).contains(&lk)) {
                let _t = crate::trace::op("norm_matmul_attention");
                crate::trace::record_matmul(&[entries * l, d], w.shape(), false, false, b.is_some());
                if let KeysFrom::OtherPerson { w: kw, b: kb, .. } = keys {
                    crate::trace::record_matmul(&[entries * l, d], kw.shape(), false, false, kb.is_some());
                }
                return fused_cpu(self, lanes, x, norm, w, b, keys, valid, heads, lk);
            }
        }
        let opt = |bias| Matmul { ta: false, tb: false, bias, residual: None };
        match keys {
            KeysFrom::Fused => {
                let qkv = self.norm_matmul(x, norm, w, opt(b));
                self.attention_with_lse(&AttentionInputs::fused_qkv(&qkv), valid, heads).0
            }
            KeysFrom::OtherPerson { norm: kv_norm, w: kw, b: kb } => {
                let kv = self.norm_matmul(x, kv_norm, kw, opt(kb));
                let q = self.norm_matmul(x, norm, w, opt(b));
                self.attention_with_lse(&AttentionInputs::fused_kv(&q, &kv, true), valid, heads).0
            }
            KeysFrom::Given { k, v, .. } => {
                let q = self.norm_matmul(x, norm, w, opt(b));
                self.attention_with_lse(&AttentionInputs::plain(&q, k, v), valid, heads).0
            }
        }
    }
}

/// The CPU path: per core its run of batch entries (the rows the products before wrote on it),
/// [`ENTRIES`] at a time (never across the persons' halves with the other person's keys).
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
fn fused_cpu(dev: &Device, lanes: usize, x: &Tensor, norm: Norm, w: &Tensor, b: Option<&Tensor>, keys: KeysFrom, valid: &Ids, heads: usize, lk: usize) -> Tensor {
    use crate::cpu::attention::{head, head_of_scores, Head};
    let (entries, l, d) = (x.shape()[0], x.shape()[1], x.shape()[2]);
    let (dh, wq, half) = (d / heads, w.dim(1), entries / 2);
    let scale = 1.0 / (dh as f32).sqrt();
    let y = dev.empty(&[entries, l, d]);
    let (xs, ws, bs) = (x.cpu(), w.cpu(), b.map(|t| t.cpu()));
    let q_norm = NormData::of(&norm);
    let q_rows = q_norm.rows(l);
    let other = match keys {
        KeysFrom::OtherPerson { norm, w, b } => Some((NormData::of(&norm), w.cpu(), b.map(|t| t.cpu()))),
        _ => None,
    };
    let kv_rows = other.as_ref().map(|(n, ..)| n.rows(l));
    let given = match keys {
        KeysFrom::Given { k, v, .. } => Some((k.cpu(), v.cpu())),
        _ => None,
    };
    let folded = match keys {
        KeysFrom::Given { folded: Some(f), .. } => Some((f.cpu(), f.dim(-1))),
        _ => None,
    };
    let valid = valid.cpu();
    // Each core's run of entries in pieces of [`ENTRIES`] (the units of `parallel_units`: a core
    // done with its own run takes the other's last pieces).
    let per = crate::cpu::units_per_core(entries);
    let parts = entries.div_ceil(per);
    let pieces: Vec<Vec<(usize, usize)>> = (0..parts)
        .map(|part| {
            let (first, end) = (part * per, ((part + 1) * per).min(entries));
            let mut run = Vec::new();
            let mut e0 = first;
            while e0 < end {
                let mut e1 = (e0 + ENTRIES).min(end);
                if other.is_some() && e0 < half {
                    e1 = e1.min(half);
                }
                run.push((e0, e1));
                e0 = e1;
            }
            run
        })
        .collect();
    // The query (and key/value) weights as the product kernel reads them, kept on the weights
    // (packed per piece, sampling 16 interactions, the self- and cross-attention sub-layers
    // took 39.6-40.4% of the step against 39.1-39.5% packed once per core).
    let q_packed = if folded.is_none() { product::lanes_for(wq, d).map(|ln| w.kept_panels(&ws, ln, d, wq)) } else { None };
    let kv_packed = match (keys, &other) {
        (KeysFrom::OtherPerson { w: kw, .. }, Some((_, kws, _))) => product::lanes_for(2 * d, d).map(|ln| kw.kept_panels(kws, ln, d, 2 * d)),
        _ => None,
    };
    let mut ys = y.cpu_mut();
    // The output crosses threads as an address: each piece writes its own entries' rows.
    let (y_at, y_len) = (ys.as_mut_ptr() as usize, ys.len());
    crate::cpu::parallel_units(
        parts,
        |part| pieces[part].len(),
        |_| {},
        |part, piece| {
            let (e0, e1) = pieces[part][piece];
            debug_assert!(e1 * l * d <= y_len);
            // Safety: entries e0..e1 are this piece's alone, inside y.
            let ys = unsafe { std::slice::from_raw_parts_mut((y_at as *mut f32).add(e0 * l * d), (e1 - e0) * l * d) };
            let mut scratch = SCRATCH.with_borrow_mut(std::mem::take);
            let mut lse = vec![0f32; l];
            let rows = (e1 - e0) * l;
            // With the text queries folded, each entry's scores come from its own product below
            // (a vector of slack past them: the kernel reads score rows in whole vectors).
            let mut scores = match &folded {
                Some((_, n)) => crate::cpu::pool::take(l * n + 16),
                None => Vec::new(),
            };
            let (mut q, mut kv) = (Vec::new(), Vec::new());
            if folded.is_none() {
                q = crate::cpu::pool::take(rows * wq);
                let q_bias = bs.as_deref().map(|v| &v[..]);
                match &q_packed {
                    Some(wp) => norm_product_rows_packed(&xs[e0 * l * d..e1 * l * d], e0 * l, d, &q_rows, wp, wq, q_bias, None, &mut q),
                    None => norm_product_rows(&xs[e0 * l * d..e1 * l * d], e0 * l, d, &q_rows, &ws, wq, q_bias, None, &mut q),
                }
                if let (Some((_, kw, kb)), Some(kv_rows)) = (&other, &kv_rows) {
                    // The other person's entries: e0 + B/2 onwards (or back), in one run.
                    let o0 = (e0 + half) % entries;
                    kv = crate::cpu::pool::take(rows * 2 * d);
                    let (x_other, kv_bias) = (&xs[o0 * l * d..(o0 + e1 - e0) * l * d], kb.as_deref().map(|v| &v[..]));
                    match &kv_packed {
                        Some(wp) => norm_product_rows_packed(x_other, o0 * l, d, kv_rows, wp, 2 * d, kv_bias, None, &mut kv),
                        None => norm_product_rows(x_other, o0 * l, d, kv_rows, kw, 2 * d, kv_bias, None, &mut kv),
                    }
                }
            }
            for e in e0..e1 {
                let out = &mut ys[(e - e0) * l * d..(e - e0 + 1) * l * d];
                let nk = (valid[e] as usize).min(lk);
                if nk == 0 {
                    out.fill(0.0);
                    continue;
                }
                if let (Some((fs, n)), Some((_, vs))) = (&folded, &given) {
                    // Its scores LN(x)·M + c, then each head's softmax and values.
                    let (n, per) = (*n, (d + 1) * *n);
                    let m = &fs[e * per..(e + 1) * per];
                    norm_product_rows(&xs[e * l * d..(e + 1) * l * d], e * l, d, &q_rows, &m[..d * n], n, Some(&m[d * n..]), None, &mut scores[..l * n]);
                    for h in 0..heads {
                        let c = h * dh;
                        let hd = Head { q: std::ptr::null(), q_rs: 0, k: std::ptr::null(), k_rs: 0, v: vs[e * lk * d + c..].as_ptr(), v_rs: d, lq: l, nk, dh, scale };
                        // Safety: as below; the scores' rows of n values hold this head's lk
                        // from column h·lk, readable a vector past them (n ≥ heads·lk, and the
                        // slack after the last row).
                        unsafe { head_of_scores(lanes, scores[h * lk..].as_ptr(), n, &hd, &mut scratch, out[c..].as_mut_ptr(), d, &mut lse) };
                    }
                    continue;
                }
                let qe = &q[(e - e0) * l * wq..(e - e0 + 1) * l * wq];
                for h in 0..heads {
                    let c = h * dh;
                    let (k, k_rs, v, v_rs) = match (&given, other.is_some()) {
                        (Some((ks, vs)), _) => (ks[e * lk * d + c..].as_ptr(), d, vs[e * lk * d + c..].as_ptr(), d),
                        (None, true) => {
                            let kve = &kv[(e - e0) * l * 2 * d..];
                            (kve[c..].as_ptr(), 2 * d, kve[d + c..].as_ptr(), 2 * d)
                        }
                        (None, false) => (qe[d + c..].as_ptr(), wq, qe[2 * d + c..].as_ptr(), wq),
                    };
                    let hd = Head { q: qe[c..].as_ptr(), q_rs: wq, k, k_rs, v, v_rs, lq: l, nk, dh, scale };
                    // Safety: `lanes_for` chose the width for this CPU and dh, 1 <= nk <= 64, the
                    // head's rows lie inside q, k and v (nk <= lk rows of each), and `out` holds
                    // this entry's l rows of d values.
                    unsafe { head(lanes, &hd, &mut scratch, out[c..].as_mut_ptr(), d, &mut lse) };
                }
            }
            crate::cpu::pool::give(q);
            crate::cpu::pool::give(kv);
            crate::cpu::pool::give(scores);
            SCRATCH.set(scratch);
        },
        |_| {},
    );
    drop(ys);
    y
}
