// C[b] = A[b] · B[b] (+ bias), with A and B addressed through row/column strides so either may be
// transposed, and a batch stride (0 shares a matrix across the batch).
// `matmul_simple`: one 4x4 output tile per invocation, no workgroup memory (a correct baseline).

struct Params {
    m: u32, n: u32, k: u32, batch: u32,
    a_rs: u32, a_cs: u32, a_bs: u32, has_bias: u32,
    b_rs: u32, b_cs: u32, b_bs: u32, tiles_n: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;

@compute @workgroup_size(64)
fn matmul_simple(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    let tiles_m = (p.m + 3u) / 4u;
    if (t >= p.batch * tiles_m * p.tiles_n) { return; }
    let tn = t % p.tiles_n;
    let tm = (t / p.tiles_n) % tiles_m;
    let bi = t / (p.tiles_n * tiles_m);
    let m0 = tm * 4u;
    let n0 = tn * 4u;
    var acc: array<vec4<f32>, 4>;
    for (var kk = 0u; kk < p.k; kk++) {
        var bv = vec4<f32>(0.0);
        for (var j = 0u; j < 4u; j++) {
            let n = min(n0 + j, p.n - 1u);
            bv[j] = b[bi * p.b_bs + kk * p.b_rs + n * p.b_cs];
        }
        for (var i = 0u; i < 4u; i++) {
            let m = min(m0 + i, p.m - 1u);
            acc[i] += a[bi * p.a_bs + m * p.a_rs + kk * p.a_cs] * bv;
        }
    }
    for (var i = 0u; i < 4u; i++) {
        let m = m0 + i;
        if (m >= p.m) { break; }
        for (var j = 0u; j < 4u; j++) {
            let n = n0 + j;
            if (n >= p.n) { break; }
            var v = acc[i][j];
            if (p.has_bias != 0u) { v += bias[n]; }
            c[(bi * p.m + m) * p.n + n] = v;
        }
    }
}
