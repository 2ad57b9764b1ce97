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

// ---- Backward, from the saved (mean, rstd): with xh = (x - mean) rstd and gy = dy * g,
// dx = rstd (gy - mean(gy) - xh mean(gy xh)) per row; dg = sum_rows dy xh, db = sum_rows dy
// per column.

@group(0) @binding(1) var<storage, read> b_x: array<f32>;
@group(0) @binding(2) var<storage, read> b_gain: array<f32>;
@group(0) @binding(3) var<storage, read> b_stats: array<f32>;
@group(0) @binding(4) var<storage, read> b_dy: array<f32>;
@group(0) @binding(5) var<storage, read_write> b_dx: array<f32>;

@compute @workgroup_size(64)
fn layernorm_backward_dx(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = gid.x + gid.y * nwg.x * 64u;
    if (r >= p.rows) { return; }
    let base = r * p.width;
    let mean = b_stats[2u * r];
    let rstd = b_stats[2u * r + 1u];
    var s1 = 0.0;
    var s2 = 0.0;
    for (var j = 0u; j < p.width; j++) {
        var gy = b_dy[base + j];
        if (p.affine != 0u) { gy *= b_gain[j]; }
        s1 += gy;
        s2 += gy * (b_x[base + j] - mean) * rstd;
    }
    let m1 = s1 / f32(p.width);
    let m2 = s2 / f32(p.width);
    for (var j = 0u; j < p.width; j++) {
        var gy = b_dy[base + j];
        if (p.affine != 0u) { gy *= b_gain[j]; }
        let xh = (b_x[base + j] - mean) * rstd;
        b_dx[base + j] = rstd * (gy - m1 - xh * m2);
    }
}

@group(0) @binding(1) var<storage, read> c_x: array<f32>;
@group(0) @binding(2) var<storage, read> c_stats: array<f32>;
@group(0) @binding(3) var<storage, read> c_dy: array<f32>;
@group(0) @binding(4) var<storage, read_write> c_dgain: array<f32>;
@group(0) @binding(5) var<storage, read_write> c_dbias: array<f32>;

@compute @workgroup_size(64)
fn layernorm_backward_params(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let j = gid.x + gid.y * nwg.x * 64u;
    if (j >= p.width) { return; }
    var dg = 0.0;
    var db = 0.0;
    for (var r = 0u; r < p.rows; r++) {
        let dy = c_dy[r * p.width + j];
        dg += dy * (c_x[r * p.width + j] - c_stats[2u * r]) * c_stats[2u * r + 1u];
        db += dy;
    }
    c_dgain[j] = dg;
    c_dbias[j] = db;
}
