// Counter-based random numbers: the 4 words for counter i of stream s under seed (lo, hi) are
// pcg4d(i, s, lo, hi) (Jarzynski & Olano 2020), so any element can be drawn independently and
// the CPU reproduces the stream bit for bit. Normals by Box-Muller from the first two words.

struct Params { n: u32, stream: u32, seed_lo: u32, seed_hi: u32 }

@group(0) @binding(0) var<uniform> rp: Params;
@group(0) @binding(1) var<storage, read_write> r_out_u32: array<u32>;

fn pcg4d(v_in: vec4<u32>) -> vec4<u32> {
    var v = v_in * 1664525u + 1013904223u;
    v.x += v.y * v.w; v.y += v.z * v.x; v.z += v.x * v.y; v.w += v.y * v.z;
    v = v ^ (v >> vec4<u32>(16u));
    v.x += v.y * v.w; v.y += v.z * v.x; v.z += v.x * v.y; v.w += v.y * v.z;
    return v;
}

// ln and cos by our own polynomials: the GPU's built-in log and cos may be far less accurate
// than the CPU's (Vulkan allows 2^-11 absolute for cos), and the two sides must agree.
// ln(x), x > 0 normal: x = m 2^e with m in [sqrt(1/2), sqrt(2)), ln m = 2 atanh((m-1)/(m+1)).
fn ln_poly(x: f32) -> f32 {
    let bits = bitcast<u32>(x);
    var e = i32((bits >> 23u) & 255u) - 127;
    var m = bitcast<f32>((bits & 0x7fffffu) | 0x3f800000u);
    if (m > 1.4142135) { m = m * 0.5; e = e + 1; }
    let s = (m - 1.0) / (m + 1.0);
    let s2 = s * s;
    let p = s * (2.0 + s2 * (0.6666667 + s2 * (0.4 + s2 * (0.2857143 + s2 * 0.2222222))));
    return p + f32(e) * 0.6931472;
}

// cos(2 pi u) for u in [0, 1): the quadrant from u's bits, then Taylor polynomials on [0, pi/2).
fn cos_turns(u: f32) -> f32 {
    let q4 = u * 4.0;
    let q = floor(q4);
    let x = (q4 - q) * 1.5707964;
    let x2 = x * x;
    let c = 1.0 - x2 * 0.5 * (1.0 - x2 * 0.083333336 * (1.0 - x2 * 0.033333335 * (1.0 - x2 * 0.017857144 * (1.0 - x2 * 0.011111111 * (1.0 - x2 * 0.0075757574)))));
    let s = x * (1.0 - x2 * 0.16666667 * (1.0 - x2 * 0.05 * (1.0 - x2 * 0.023809524 * (1.0 - x2 * 0.013888889 * (1.0 - x2 * 0.009090909)))));
    switch u32(q) {
        case 0u: { return c; }
        case 1u: { return -s; }
        case 2u: { return -c; }
        default: { return s; }
    }
}

// Standard normal for counter i: u1 in (0, 1] keeps the log finite.
fn normal_at(i: u32, stream: u32, seed_lo: u32, seed_hi: u32) -> f32 {
    let r = pcg4d(vec4<u32>(i, stream, seed_lo, seed_hi));
    let u1 = (f32(r.x >> 8u) + 1.0) * (1.0 / 16777216.0);
    let u2 = f32(r.y >> 8u) * (1.0 / 16777216.0);
    return sqrt(-2.0 * ln_poly(u1)) * cos_turns(u2);
}

@compute @workgroup_size(64)
fn rand_u32(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= rp.n) { return; }
    let r = pcg4d(vec4<u32>(i, rp.stream, rp.seed_lo, rp.seed_hi));
    r_out_u32[4u * i] = r.x;
    r_out_u32[4u * i + 1u] = r.y;
    r_out_u32[4u * i + 2u] = r.z;
    r_out_u32[4u * i + 3u] = r.w;
}

// Normals row by row: element c of row r is normal_at(c, stream, seeds[2r], seeds[2r + 1]), so a
// row's values depend only on its own seed and not on how many rows share the tensor.
struct Rows { n: u32, stream: u32, per_row: u32, _pad: u32 }

@group(0) @binding(0) var<uniform> np: Rows;
@group(0) @binding(1) var<storage, read> n_seeds: array<u32>;
@group(0) @binding(2) var<storage, read_write> n_out: array<f32>;

@compute @workgroup_size(64)
fn randn(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= np.n) { return; }
    let r = i / np.per_row;
    n_out[i] = normal_at(i - r * np.per_row, np.stream, n_seeds[2u * r], n_seeds[2u * r + 1u]);
}
