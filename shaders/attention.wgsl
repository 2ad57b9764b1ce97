// Multi-head softmax attention, one query row of one head per invocation, single pass with an
// online softmax: out = softmax(q k^T * scale) v over the first valid[b] keys only, so padding
// never enters the max or the sum and no inf is needed. A row with no valid key gives zeros.
// Rows are addressed with strides and column offsets so q, k, v may live in one fused tensor.
// Also writes the row's log-sum-exp (for the backward pass). Head size at most 64.

struct Params {
    batch: u32, heads: u32, lq: u32, lk: u32,
    dh: u32, q_stride: u32, q_off: u32, k_stride: u32,
    k_off: u32, v_stride: u32, v_off: u32, o_stride: u32,
    scale: f32,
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
    let qb = (b * p.lq + i) * p.q_stride + p.q_off + h * p.dh;
    var acc: array<f32, 64>;
    for (var d = 0u; d < p.dh; d++) { acc[d] = 0.0; }
    var m = -1.0e30;
    var l = 0.0;
    for (var j = 0u; j < nk; j++) {
        let kb = (b * p.lk + j) * p.k_stride + p.k_off + h * p.dh;
        var s = 0.0;
        for (var d = 0u; d < p.dh; d++) { s += q[qb + d] * k[kb + d]; }
        s *= p.scale;
        let m_new = max(m, s);
        let c = exp(m - m_new);
        let e = exp(s - m_new);
        l = l * c + e;
        let vb = (b * p.lk + j) * p.v_stride + p.v_off + h * p.dh;
        for (var d = 0u; d < p.dh; d++) { acc[d] = acc[d] * c + e * v[vb + d]; }
        m = m_new;
    }
    let inv = select(0.0, 1.0 / l, nk > 0u);
    let ob = (b * p.lq + i) * p.o_stride + h * p.dh;
    for (var d = 0u; d < p.dh; d++) { out[ob + d] = acc[d] * inv; }
    lse[t] = select(0.0, m + log(l), nk > 0u);
}
