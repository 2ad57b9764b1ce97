// Multi-head softmax attention, one query row of one head per invocation, single pass with an
// online softmax: out = softmax(q k^T * scale) v over the first valid[b] keys only, so padding
// never enters the max or the sum and no inf is needed. A row with no valid key gives zeros.
// Rows are addressed with strides and column offsets so q, k, v may live in one fused tensor;
// batch entry b reads the keys and values of entry (b + kv_shift) mod batch (the other person's).
// Also writes the row's log-sum-exp (for the backward pass). Head size at most 64.

struct Params {
    batch: u32, heads: u32, lq: u32, lk: u32,
    dh: u32, q_stride: u32, q_off: u32, k_stride: u32,
    k_off: u32, v_stride: u32, v_off: u32, o_stride: u32,
    scale: f32, kv_shift: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(2) var<storage, read> k: array<f32>;
@group(0) @binding(3) var<storage, read> v: array<f32>;
@group(0) @binding(4) var<storage, read> valid: array<u32>;
@group(0) @binding(5) var<storage, read_write> out: array<f32>;
@group(0) @binding(6) var<storage, read_write> lse: array<f32>;

@compute @workgroup_size(64)
fn attention(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    if (t >= p.batch * p.heads * p.lq) { return; }
    let i = t % p.lq;
    let h = (t / p.lq) % p.heads;
    let b = t / (p.lq * p.heads);
    let nk = min(valid[b], p.lk);
    let kbat = (b + p.kv_shift) % p.batch;
    let qb = (b * p.lq + i) * p.q_stride + p.q_off + h * p.dh;
    var acc: array<f32, 64>;
    for (var d = 0u; d < p.dh; d++) { acc[d] = 0.0; }
    var m = -1.0e30;
    var l = 0.0;
    for (var j = 0u; j < nk; j++) {
        let kb = (kbat * p.lk + j) * p.k_stride + p.k_off + h * p.dh;
        var s = 0.0;
        for (var d = 0u; d < p.dh; d++) { s += q[qb + d] * k[kb + d]; }
        s *= p.scale;
        let m_new = max(m, s);
        let c = exp(m - m_new);
        let e = exp(s - m_new);
        l = l * c + e;
        let vb = (kbat * p.lk + j) * p.v_stride + p.v_off + h * p.dh;
        for (var d = 0u; d < p.dh; d++) { acc[d] = acc[d] * c + e * v[vb + d]; }
        m = m_new;
    }
    let inv = select(0.0, 1.0 / l, nk > 0u);
    let ob = (b * p.lq + i) * p.o_stride + h * p.dh;
    for (var d = 0u; d < p.dh; d++) { out[ob + d] = acc[d] * inv; }
    lse[t] = select(0.0, m + log(l), nk > 0u);
}

// ---- Backward. With P = softmax(S), S = scale q k^T, dO the output gradient:
// D_i = dO_i . O_i; dS_ij = P_ij (dO_i . v_j - D_i); dq_i = scale sum_j dS_ij k_j;
// dk_j = scale sum_i dS_ij q_i; dv_j = sum_i P_ij dO_i. P is recomputed from the saved lse.
// `attention_delta` packs (lse_i, D_i) per row; then `attention_backward_dq` (one query row per
// invocation) and `attention_backward_dkv` (one key row per invocation) run over it.

@group(0) @binding(0) var<uniform> bp: Params;
@group(0) @binding(1) var<storage, read> d_o: array<f32>;
@group(0) @binding(2) var<storage, read> d_do: array<f32>;
@group(0) @binding(3) var<storage, read> d_lse: array<f32>;
@group(0) @binding(4) var<storage, read_write> d_stats: array<f32>;

@compute @workgroup_size(64)
fn attention_delta(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    if (t >= bp.batch * bp.heads * bp.lq) { return; }
    let i = t % bp.lq;
    let h = (t / bp.lq) % bp.heads;
    let b = t / (bp.lq * bp.heads);
    let ob = (b * bp.lq + i) * bp.o_stride + h * bp.dh;
    var s = 0.0;
    for (var d = 0u; d < bp.dh; d++) { s += d_o[ob + d] * d_do[ob + d]; }
    d_stats[2u * t] = d_lse[t];
    d_stats[2u * t + 1u] = s;
}

@group(0) @binding(1) var<storage, read> g_q: array<f32>;
@group(0) @binding(2) var<storage, read> g_k: array<f32>;
@group(0) @binding(3) var<storage, read> g_v: array<f32>;
@group(0) @binding(4) var<storage, read> g_do: array<f32>;
@group(0) @binding(5) var<storage, read> g_stats: array<f32>;
@group(0) @binding(6) var<storage, read> g_valid: array<u32>;
@group(0) @binding(7) var<storage, read_write> g_dq: array<f32>;
@group(0) @binding(8) var<storage, read_write> g_dv: array<f32>;

@compute @workgroup_size(64)
fn attention_backward_dq(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    if (t >= bp.batch * bp.heads * bp.lq) { return; }
    let i = t % bp.lq;
    let h = (t / bp.lq) % bp.heads;
    let b = t / (bp.lq * bp.heads);
    let nk = min(g_valid[b], bp.lk);
    let kbat = (b + bp.kv_shift) % bp.batch;
    let qb = (b * bp.lq + i) * bp.q_stride + bp.q_off + h * bp.dh;
    let ob = (b * bp.lq + i) * bp.o_stride + h * bp.dh;
    let lse = g_stats[2u * t];
    let delta = g_stats[2u * t + 1u];
    var acc: array<f32, 64>;
    for (var d = 0u; d < bp.dh; d++) { acc[d] = 0.0; }
    for (var j = 0u; j < nk; j++) {
        let kb = (kbat * bp.lk + j) * bp.k_stride + bp.k_off + h * bp.dh;
        let vb = (kbat * bp.lk + j) * bp.v_stride + bp.v_off + h * bp.dh;
        var s = 0.0;
        var dp = 0.0;
        for (var d = 0u; d < bp.dh; d++) {
            s += g_q[qb + d] * g_k[kb + d];
            dp += g_do[ob + d] * g_v[vb + d];
        }
        let ds = exp(s * bp.scale - lse) * (dp - delta) * bp.scale;
        for (var d = 0u; d < bp.dh; d++) { acc[d] += ds * g_k[kb + d]; }
    }
    for (var d = 0u; d < bp.dh; d++) { g_dq[ob + d] = acc[d]; }
}

// dk is written to g_dq's binding (7) and dv to binding 8, at the key row's own batch entry.
@compute @workgroup_size(64)
fn attention_backward_dkv(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    if (t >= bp.batch * bp.heads * bp.lk) { return; }
    let j = t % bp.lk;
    let h = (t / bp.lk) % bp.heads;
    let b = t / (bp.lk * bp.heads);
    let nk = min(g_valid[b], bp.lk);
    let kbat = (b + bp.kv_shift) % bp.batch;
    let kb = (kbat * bp.lk + j) * bp.k_stride + bp.k_off + h * bp.dh;
    let vb = (kbat * bp.lk + j) * bp.v_stride + bp.v_off + h * bp.dh;
    let ob_k = (kbat * bp.lk + j) * bp.o_stride + h * bp.dh;
    var dk: array<f32, 64>;
    var dv: array<f32, 64>;
    for (var d = 0u; d < bp.dh; d++) { dk[d] = 0.0; dv[d] = 0.0; }
    if (j < nk) {
        for (var i = 0u; i < bp.lq; i++) {
            let qb = (b * bp.lq + i) * bp.q_stride + bp.q_off + h * bp.dh;
            let ob = (b * bp.lq + i) * bp.o_stride + h * bp.dh;
            let row = (b * bp.heads + h) * bp.lq + i;
            var s = 0.0;
            var dp = 0.0;
            for (var d = 0u; d < bp.dh; d++) {
                s += g_q[qb + d] * g_k[kb + d];
                dp += g_do[ob + d] * g_v[vb + d];
            }
            let p = exp(s * bp.scale - g_stats[2u * row]);
            let ds = p * (dp - g_stats[2u * row + 1u]) * bp.scale;
            for (var d = 0u; d < bp.dh; d++) {
                dk[d] += ds * g_q[qb + d];
                dv[d] += p * g_do[ob + d];
            }
        }
    }
    for (var d = 0u; d < bp.dh; d++) {
        g_dq[ob_k + d] = dk[d];
        g_dv[ob_k + d] = dv[d];
    }
}
