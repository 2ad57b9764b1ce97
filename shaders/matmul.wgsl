// C[b] = A[b] · B[b] (+ bias), C row-major [batch, M, N]. Three entry points:
// - `matmul_pack`: copies a strided matrix into a dense [rows, cols padded to 4] layout, so the
//   register kernel reads aligned vec4s (A transposed to k-major, B with transpose or odd N).
// - `matmul_reg`: for CPU adapters (lavapipe). One invocation accumulates a 16x8 tile of C in
//   registers; the 16 invocations of a workgroup lie along N, so at each k every lane reads the
//   same four A^T vec4s (a uniform load) and its own two B vec4s. No workgroup memory: on
//   lavapipe a workgroup is a set of SIMD lanes on one thread and barriers only cost.
// - `matmul_tiled`: for real GPUs. A 64x64 tile of C per workgroup of 16x16 invocations, A and B
//   staged through workgroup memory in 16-deep slices (8 KiB), each invocation a 4x4 tile.

struct Params {
    m: u32, n: u32, k: u32, has_bias: u32,
    // matmul_tiled: element strides of A and B (a batch stride of 0 shares the matrix).
    a_rs: u32, a_cs: u32, a_bs: u32, _p0: u32,
    b_rs: u32, b_cs: u32, b_bs: u32, _p1: u32,
    // matmul_reg: vec4s per row and per batch entry of the packed A^T [K, M4] and of B [K, N4].
    lda4: u32, a_bs4: u32, ldb4: u32, b_bs4: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;

fn store(bi: u32, m: u32, n: u32, v: f32) {
    var o = v;
    if (p.has_bias != 0u) { o += bias[n]; }
    c[(bi * p.m + m) * p.n + n] = o;
}

// ---- packing ----

struct PackParams {
    rows: u32, cols: u32, batch: u32, cols4: u32,
    rs: u32, cs: u32, bs: u32, _p: u32,
}

@group(0) @binding(0) var<uniform> pp: PackParams;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst: array<vec4<f32>>;

// dst[b][r][q] = src[b*bs + r*rs + (4q+j)*cs] for j < 4, zero past `cols`.
@compute @workgroup_size(64)
fn matmul_pack(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    if (t >= pp.batch * pp.rows * pp.cols4) { return; }
    let q = t % pp.cols4;
    let r = (t / pp.cols4) % pp.rows;
    let b = t / (pp.cols4 * pp.rows);
    let base = b * pp.bs + r * pp.rs;
    var v = vec4<f32>(0.0);
    for (var j = 0u; j < 4u; j++) {
        let col = q * 4u + j;
        if (col < pp.cols) { v[j] = src[base + col * pp.cs]; }
    }
    dst[t] = v;
}

// ---- register-blocked (CPU adapters) ----

@group(0) @binding(1) var<storage, read> at4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> b4: array<vec4<f32>>;

@compute @workgroup_size(16)
fn matmul_reg(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wg: vec3<u32>) {
    let n0 = (wg.x * 16u + lid.x) * 8u;
    let m0 = wg.y * 16u;
    let bi = wg.z;
    // Clamp the vec4 columns once, outside the k loop: tiles that overhang M or N read valid
    // (unused) data instead of paying a guard per load.
    let ra = m0 / 4u;
    let la = p.lda4 - 1u;
    let ia0 = min(ra, la);
    let ia1 = min(ra + 1u, la);
    let ia2 = min(ra + 2u, la);
    let ia3 = min(ra + 3u, la);
    let lb = p.ldb4 - 1u;
    let ib0 = min(n0 / 4u, lb);
    let ib1 = min(n0 / 4u + 1u, lb);
    var acc: array<vec4<f32>, 32>;
    var ka = bi * p.a_bs4;
    var kb = bi * p.b_bs4;
    for (var kk = 0u; kk < p.k; kk++) {
        let b0 = b4[kb + ib0];
        let b1 = b4[kb + ib1];
        let a0 = at4[ka + ia0];
        let a1 = at4[ka + ia1];
        let a2 = at4[ka + ia2];
        let a3 = at4[ka + ia3];
        for (var i = 0u; i < 4u; i++) {
            acc[2u * i] = fma(vec4(a0[i]), b0, acc[2u * i]);
            acc[2u * i + 1u] = fma(vec4(a0[i]), b1, acc[2u * i + 1u]);
            acc[2u * i + 8u] = fma(vec4(a1[i]), b0, acc[2u * i + 8u]);
            acc[2u * i + 9u] = fma(vec4(a1[i]), b1, acc[2u * i + 9u]);
            acc[2u * i + 16u] = fma(vec4(a2[i]), b0, acc[2u * i + 16u]);
            acc[2u * i + 17u] = fma(vec4(a2[i]), b1, acc[2u * i + 17u]);
            acc[2u * i + 24u] = fma(vec4(a3[i]), b0, acc[2u * i + 24u]);
            acc[2u * i + 25u] = fma(vec4(a3[i]), b1, acc[2u * i + 25u]);
        }
        ka += p.lda4;
        kb += p.ldb4;
    }
    for (var i = 0u; i < 16u; i++) {
        let m = m0 + i;
        if (m >= p.m) { break; }
        for (var j = 0u; j < 8u; j++) {
            let n = n0 + j;
            if (n >= p.n) { break; }
            store(bi, m, n, acc[2u * i + j / 4u][j % 4u]);
        }
    }
}

// ---- shared-memory tiled (real GPUs) ----

@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;

var<workgroup> sa: array<array<f32, 64>, 16>; // [k][m]
var<workgroup> sb: array<array<f32, 64>, 16>; // [k][n]

@compute @workgroup_size(16, 16)
fn matmul_tiled(@builtin(local_invocation_index) li: u32, @builtin(local_invocation_id) lid: vec3<u32>,
                @builtin(workgroup_id) wg: vec3<u32>) {
    let m_base = wg.y * 64u;
    let n_base = wg.x * 64u;
    let bi = wg.z;
    let a_off = bi * p.a_bs;
    let b_off = bi * p.b_bs;
    // Neighbouring invocations load neighbouring addresses whichever way A and B are stored.
    let a_k_fast = p.a_cs == 1u;
    let b_n_fast = p.b_cs == 1u;
    var acc: array<vec4<f32>, 4>;
    for (var k0 = 0u; k0 < p.k; k0 += 16u) {
        for (var e = 0u; e < 4u; e++) {
            let idx = li + e * 256u;
            var kk = idx / 64u;
            var mm = idx % 64u;
            if (a_k_fast) { kk = idx % 16u; mm = idx / 16u; }
            let gm = m_base + mm;
            let gk = k0 + kk;
            var v = 0.0;
            if (gm < p.m && gk < p.k) { v = a[a_off + gm * p.a_rs + gk * p.a_cs]; }
            sa[kk][mm] = v;
            var kb = idx % 16u;
            var nn = idx / 16u;
            if (b_n_fast) { kb = idx / 64u; nn = idx % 64u; }
            let gn = n_base + nn;
            let gkb = k0 + kb;
            var w = 0.0;
            if (gn < p.n && gkb < p.k) { w = b[b_off + gkb * p.b_rs + gn * p.b_cs]; }
            sb[kb][nn] = w;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < 16u; kk++) {
            let bv = vec4(sb[kk][lid.x * 4u], sb[kk][lid.x * 4u + 1u], sb[kk][lid.x * 4u + 2u], sb[kk][lid.x * 4u + 3u]);
            for (var i = 0u; i < 4u; i++) {
                acc[i] = fma(vec4(sa[kk][lid.y * 4u + i]), bv, acc[i]);
            }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i++) {
        let m = m_base + lid.y * 4u + i;
        if (m >= p.m) { break; }
        for (var j = 0u; j < 4u; j++) {
            let n = n_base + lid.x * 4u + j;
            if (n >= p.n) { break; }
            store(bi, m, n, acc[i][j]);
        }
    }
}
