// C[b] = A[b] · B[b] (+ bias) (+ R[b]), C and the residual R row-major [batch, M, N], in two
// variants chosen by adapter type.
//
// Register-blocked, for CPU adapters (lavapipe runs a workgroup as SIMD lanes on one thread, so
// workgroup memory and barriers only cost there): `matmul_reg16/8/4`. One invocation accumulates
// a 16x8 (8x8, 4x8) tile of C in registers; the 16 invocations of a workgroup lie along N, so at
// each k all lanes read the same A^T vec4s (one uniform load each) and each lane two vec4s of B.
// A is read k-major (A^T, so a tile's rows at one k are contiguous) and B as vec4s along N: where
// the operands are not stored so, `matmul_transpose` / `matmul_pack` make dense copies first.
//
// Shared-memory tiled, for real GPUs: `matmul_tiled`. A 64x64 tile of C per workgroup of 16x16
// invocations (4x4 elements each), A and B staged through workgroup memory in 16-deep slices
// (8 KiB; WebGPU guarantees 16 KiB and 256 invocations).

struct Params {
    m: u32, n: u32, k: u32, has_bias: u32,
    // matmul_tiled: element strides of A and B (a batch stride of 0 shares the matrix).
    a_rs: u32, a_cs: u32, a_bs: u32, has_residual: u32,
    b_rs: u32, b_cs: u32, b_bs: u32, _p1: u32,
    // matmul_reg: vec4s per row and per batch entry of A^T [K, M padded to whole tiles] and of
    // B [K, N padded to 4] (a batch stride of 0 shares B).
    lda4: u32, a_bs4: u32, ldb4: u32, b_bs4: u32,
    // Output tiles along N and M, and batch entries: see `tile_of`.
    tiles_n: u32, tiles_m: u32, batch: u32, _p2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;

// The (N tile, M tile, batch entry) of a workgroup. The dispatch is the flat list of all tiles
// folded over x, y and z (WebGPU allows 65535 workgroups per axis, fewer than a large batch
// needs), so the list may end in spare workgroups, whose batch entry is past the last.
fn tile_of(wg: vec3<u32>, nwg: vec3<u32>) -> vec3<u32> {
    let i = wg.x + nwg.x * (wg.y + nwg.y * wg.z);
    return vec3(i % p.tiles_n, (i / p.tiles_n) % p.tiles_m, i / (p.tiles_n * p.tiles_m));
}

// ---- packing ----

struct PackParams {
    rows: u32, cols: u32, batch: u32, cols4: u32,
    rs: u32, cs: u32, bs: u32, _p: u32,
}

@group(0) @binding(0) var<uniform> pp: PackParams;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst: array<vec4<f32>>;

// dst[b][r][q] = src[b*bs + r*rs + (4q+j)*cs] for j < 4, zero past `cols`. An invocation copies
// a 4x4 block and neighbouring invocations take neighbouring rows, so a transpose of a row-major
// matrix (rs = 1) reads each source cache line whole.
@compute @workgroup_size(64)
fn matmul_pack(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    let rows4 = (pp.rows + 3u) / 4u;
    if (t >= pp.batch * rows4 * pp.cols4) { return; }
    let rb = t % rows4;
    let q = (t / rows4) % pp.cols4;
    let b = t / (rows4 * pp.cols4);
    for (var i = 0u; i < 4u; i++) {
        let r = rb * 4u + i;
        if (r >= pp.rows) { break; }
        let base = b * pp.bs + r * pp.rs;
        var v = vec4<f32>(0.0);
        for (var j = 0u; j < 4u; j++) {
            let col = q * 4u + j;
            if (col < pp.cols) { v[j] = src[base + col * pp.cs]; }
        }
        dst[(b * pp.rows + r) * pp.cols4 + q] = v;
    }
}

@group(0) @binding(1) var<storage, read> src4: array<vec4<f32>>;

// The common case of the above as whole vec4s: dst[b] = src[b]^T for a row-major src with
// cols % 4 == 0 (here rows, cols are the destination's: src is [cols, rows]). Rows of dst past
// `cols4 * 4` repeat the last source row (never read as results).
@compute @workgroup_size(64)
fn matmul_transpose(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    let rows4 = pp.rows / 4u;
    if (t >= pp.batch * rows4 * pp.cols4) { return; }
    let rb = t % rows4;
    let q = (t / rows4) % pp.cols4;
    let b = t / (rows4 * pp.cols4);
    let base = b * pp.bs / 4u + rb;
    let s0 = src4[base + min(4u * q, pp.cols - 1u) * rows4];
    let s1 = src4[base + min(4u * q + 1u, pp.cols - 1u) * rows4];
    let s2 = src4[base + min(4u * q + 2u, pp.cols - 1u) * rows4];
    let s3 = src4[base + min(4u * q + 3u, pp.cols - 1u) * rows4];
    let o = (b * pp.rows + 4u * rb) * pp.cols4 + q;
    dst[o] = vec4(s0.x, s1.x, s2.x, s3.x);
    dst[o + pp.cols4] = vec4(s0.y, s1.y, s2.y, s3.y);
    dst[o + 2u * pp.cols4] = vec4(s0.z, s1.z, s2.z, s3.z);
    dst[o + 3u * pp.cols4] = vec4(s0.w, s1.w, s2.w, s3.w);
}

// ---- register-blocked (CPU adapters) ----

@group(0) @binding(1) var<storage, read> at4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> b4: array<vec4<f32>>;

// An invocation's tile is 8 columns by 16, 8 or 4 rows (the entry points below, for small M).
// `acc` holds it as 2 vec4s per row and lives in registers (every index is constant once the
// fixed-count loops unroll).

// Column vec4 indices of lane `lane`, clamped once outside the k loop: tiles that overhang N read
// valid (unused) data instead of paying a guard per load. A^T rows are padded to whole tiles.
fn b_cols(wg: vec3<u32>, lane: u32) -> vec2<u32> {
    let q = (wg.x * 16u + lane) * 2u;
    return min(vec2(q, q + 1u), vec2(p.ldb4 - 1u));
}

// Rows 4r..4r+3 of the tile += (column of A^T) x (row of B).
fn fma_quad(acc: ptr<function, array<vec4<f32>, 32>>, r: u32, av: vec4<f32>, b0: vec4<f32>, b1: vec4<f32>) {
    for (var i = 0u; i < 4u; i++) {
        (*acc)[8u * r + 2u * i] = fma(vec4(av[i]), b0, (*acc)[8u * r + 2u * i]);
        (*acc)[8u * r + 2u * i + 1u] = fma(vec4(av[i]), b1, (*acc)[8u * r + 2u * i + 1u]);
    }
}

@group(0) @binding(3) var<storage, read> bias4: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> residual4: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> c4: array<vec4<f32>>;

// Writes the tile: as whole vec4s where a row of C holds whole vec4s (N % 4 == 0) and the
// tile's columns lie inside C, else element by element.
fn store_tile(acc: ptr<function, array<vec4<f32>, 32>>, rows: u32, wg: vec3<u32>, lane: u32) {
    let m0 = wg.y * rows;
    let n0 = (wg.x * 16u + lane) * 8u;
    let rows_here = min(rows, p.m - m0);
    if (p.n % 4u == 0u && n0 + 8u <= p.n) {
        var b0 = vec4<f32>(0.0);
        var b1 = vec4<f32>(0.0);
        if (p.has_bias != 0u) {
            b0 = bias4[n0 / 4u];
            b1 = bias4[n0 / 4u + 1u];
        }
        var o = ((wg.z * p.m + m0) * p.n + n0) / 4u;
        for (var i = 0u; i < rows; i++) {
            if (i >= rows_here) { break; }
            var r0 = vec4<f32>(0.0);
            var r1 = vec4<f32>(0.0);
            if (p.has_residual != 0u) {
                r0 = residual4[o];
                r1 = residual4[o + 1u];
            }
            c4[o] = (*acc)[2u * i] + b0 + r0;
            c4[o + 1u] = (*acc)[2u * i + 1u] + b1 + r1;
            o += p.n / 4u;
        }
        return;
    }
    for (var i = 0u; i < rows; i++) {
        if (i >= rows_here) { break; }
        for (var j = 0u; j < 8u; j++) {
            let n = n0 + j;
            if (n >= p.n) { break; }
            var v = (*acc)[2u * i + j / 4u][j % 4u];
            if (p.has_bias != 0u) { v += bias4[n / 4u][n % 4u]; }
            let e = (wg.z * p.m + m0 + i) * p.n + n;
            if (p.has_residual != 0u) { v += residual4[e / 4u][e % 4u]; }
            c4[e / 4u][e % 4u] = v;
        }
    }
}

@compute @workgroup_size(16)
fn matmul_reg16(@builtin(local_invocation_index) lane: u32, @builtin(workgroup_id) wid: vec3<u32>,
                @builtin(num_workgroups) nwg: vec3<u32>) {
    let wg = tile_of(wid, nwg);
    if (wg.z >= p.batch) { return; }
    let ib = b_cols(wg, lane);
    var acc: array<vec4<f32>, 32>;
    var ka = wg.z * p.a_bs4 + wg.y * 4u;
    var kb = wg.z * p.b_bs4;
    for (var kk = 0u; kk < p.k; kk++) {
        let b0 = b4[kb + ib.x];
        let b1 = b4[kb + ib.y];
        let a0 = at4[ka];
        let a1 = at4[ka + 1u];
        let a2 = at4[ka + 2u];
        let a3 = at4[ka + 3u];
        fma_quad(&acc, 0u, a0, b0, b1);
        fma_quad(&acc, 1u, a1, b0, b1);
        fma_quad(&acc, 2u, a2, b0, b1);
        fma_quad(&acc, 3u, a3, b0, b1);
        ka += p.lda4;
        kb += p.ldb4;
    }
    store_tile(&acc, 16u, wg, lane);
}

@compute @workgroup_size(16)
fn matmul_reg8(@builtin(local_invocation_index) lane: u32, @builtin(workgroup_id) wid: vec3<u32>,
                @builtin(num_workgroups) nwg: vec3<u32>) {
    let wg = tile_of(wid, nwg);
    if (wg.z >= p.batch) { return; }
    let ib = b_cols(wg, lane);
    var acc: array<vec4<f32>, 32>;
    var ka = wg.z * p.a_bs4 + wg.y * 2u;
    var kb = wg.z * p.b_bs4;
    for (var kk = 0u; kk < p.k; kk++) {
        let b0 = b4[kb + ib.x];
        let b1 = b4[kb + ib.y];
        let a0 = at4[ka];
        let a1 = at4[ka + 1u];
        fma_quad(&acc, 0u, a0, b0, b1);
        fma_quad(&acc, 1u, a1, b0, b1);
        ka += p.lda4;
        kb += p.ldb4;
    }
    store_tile(&acc, 8u, wg, lane);
}

@compute @workgroup_size(16)
fn matmul_reg4(@builtin(local_invocation_index) lane: u32, @builtin(workgroup_id) wid: vec3<u32>,
                @builtin(num_workgroups) nwg: vec3<u32>) {
    let wg = tile_of(wid, nwg);
    if (wg.z >= p.batch) { return; }
    let ib = b_cols(wg, lane);
    var acc: array<vec4<f32>, 32>;
    var ka = wg.z * p.a_bs4 + wg.y;
    var kb = wg.z * p.b_bs4;
    for (var kk = 0u; kk < p.k; kk++) {
        fma_quad(&acc, 0u, at4[ka], b4[kb + ib.x], b4[kb + ib.y]);
        ka += p.lda4;
        kb += p.ldb4;
    }
    store_tile(&acc, 4u, wg, lane);
}

// ---- shared-memory tiled (real GPUs) ----

@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;

@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read> residual: array<f32>;
@group(0) @binding(5) var<storage, read_write> c: array<f32>;

fn store(bi: u32, m: u32, n: u32, v: f32) {
    var o = v;
    let e = (bi * p.m + m) * p.n + n;
    if (p.has_bias != 0u) { o += bias[n]; }
    if (p.has_residual != 0u) { o += residual[e]; }
    c[e] = o;
}

// [k][m] and [k][n]; rows of 65 so that a transposing store (k fastest) spreads over the banks.
var<workgroup> sa: array<array<f32, 65>, 16>;
var<workgroup> sb: array<array<f32, 65>, 16>;

@compute @workgroup_size(16, 16)
fn matmul_tiled(@builtin(local_invocation_index) li: u32, @builtin(local_invocation_id) lid: vec3<u32>,
                @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let wg = tile_of(wid, nwg);
    if (wg.z >= p.batch) { return; }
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
        // Invocation (x, y) owns rows y + 16i and columns x + 16j: neighbours read neighbouring
        // words of workgroup memory (no bank conflicts) and write neighbouring words of C.
        for (var kk = 0u; kk < 16u; kk++) {
            let bv = vec4(sb[kk][lid.x], sb[kk][lid.x + 16u], sb[kk][lid.x + 32u], sb[kk][lid.x + 48u]);
            for (var i = 0u; i < 4u; i++) {
                acc[i] = fma(vec4(sa[kk][lid.y + 16u * i]), bv, acc[i]);
            }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i++) {
        let m = m_base + lid.y + 16u * i;
        if (m >= p.m) { break; }
        for (var j = 0u; j < 4u; j++) {
            let n = n_base + lid.x + 16u * j;
            if (n >= p.n) { break; }
            store(bi, m, n, acc[i][j]);
        }
    }
}
