// Layer norm over the last axis, one row per invocation: y = (x - mean) / sqrt(var + eps) * g + b
// (g and b optional). Also writes (mean, 1/sqrt(var + eps)) per row for the backward pass.

struct Params { rows: u32, width: u32, eps: f32, affine: u32 }

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> gain: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
@group(0) @binding(5) var<storage, read_write> stats: array<f32>;

@compute @workgroup_size(64)
fn layernorm(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = gid.x + gid.y * nwg.x * 64u;
    if (r >= p.rows) { return; }
    let base = r * p.width;
    var s = 0.0;
    for (var j = 0u; j < p.width; j++) { s += x[base + j]; }
    let mean = s / f32(p.width);
    var v = 0.0;
    for (var j = 0u; j < p.width; j++) {
        let d = x[base + j] - mean;
        v += d * d;
    }
    let rstd = inverseSqrt(v / f32(p.width) + p.eps);
    for (var j = 0u; j < p.width; j++) {
        var h = (x[base + j] - mean) * rstd;
        if (p.affine != 0u) { h = h * gain[j] + bias[j]; }
        y[base + j] = h;
    }
    stats[2u * r] = mean;
    stats[2u * r + 1u] = rstd;
}
