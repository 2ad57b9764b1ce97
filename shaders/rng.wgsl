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

// Standard normal for counter i: u1 in (0, 1] keeps the log finite.
fn normal_at(i: u32, stream: u32, seed_lo: u32, seed_hi: u32) -> f32 {
    let r = pcg4d(vec4<u32>(i, stream, seed_lo, seed_hi));
    let u1 = (f32(r.x >> 8u) + 1.0) * (1.0 / 16777216.0);
    let u2 = f32(r.y >> 8u) * (1.0 / 16777216.0);
    return sqrt(-2.0 * log(u1)) * cos(6.2831853071795865 * u2);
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

@group(0) @binding(0) var<uniform> np: Params;
@group(0) @binding(1) var<storage, read_write> n_out: array<f32>;

@compute @workgroup_size(64)
fn randn(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= np.n) { return; }
    n_out[i] = normal_at(i, np.stream, np.seed_lo, np.seed_hi);
}
