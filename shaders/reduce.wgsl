// Reductions. `reduce_axis`: with x viewed as [outer, n, inner], out[o, i] = sum (or mean) over
// the n axis. `softmax_rows`: softmax over the last axis, one row per invocation.

struct Reduce { total: u32, n: u32, inner: u32, mean: u32 }
struct Rows { rows: u32, width: u32 }

@group(0) @binding(0) var<uniform> rp: Reduce;
@group(0) @binding(1) var<storage, read> r_x: array<f32>;
@group(0) @binding(2) var<storage, read_write> r_out: array<f32>;

@compute @workgroup_size(64)
fn reduce_axis(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    if (t >= rp.total) { return; }
    let o = t / rp.inner;
    let i = t % rp.inner;
    var acc = 0.0;
    var base = o * rp.n * rp.inner + i;
    for (var j = 0u; j < rp.n; j++) {
        acc += r_x[base];
        base += rp.inner;
    }
    if (rp.mean != 0u) { acc = acc / f32(rp.n); }
    r_out[t] = acc;
}

@group(0) @binding(0) var<uniform> sp: Rows;
@group(0) @binding(1) var<storage, read> s_x: array<f32>;
@group(0) @binding(2) var<storage, read_write> s_out: array<f32>;

@compute @workgroup_size(64)
fn softmax_rows(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = gid.x + gid.y * nwg.x * 64u;
    if (r >= sp.rows) { return; }
    let base = r * sp.width;
    var m = s_x[base];
    for (var j = 1u; j < sp.width; j++) { m = max(m, s_x[base + j]); }
    var s = 0.0;
    for (var j = 0u; j < sp.width; j++) {
        let e = exp(s_x[base + j] - m);
        s_out[base + j] = e;
        s += e;
    }
    let inv = 1.0 / s;
    for (var j = 0u; j < sp.width; j++) { s_out[base + j] = s_out[base + j] * inv; }
}
