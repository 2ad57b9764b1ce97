// Diffusion (built on rng.wgsl's normal_at). The schedule is a [T, 8] table per timestep, of
// which q_sample reads 0 sqrt(abar_t) and 1 sqrt(1 - abar_t).
// `sampler_update`: x' = a x + w0 p0 + w1 p1 + sigma z (every sampler's step: DDPM and DDIM,
// either prediction target, the guidance mix), the predictions [groups, branches, rows/groups, ..]
// (branch k of element i at i + (g (branches - 1) + k) per_group), z drawn row by row as rng.wgsl's
// `randn` draws it (element c of row r from the row's own seed), only when sigma != 0.
// `q_sample`: x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) eps, t per sequence of `per_seq` values.

struct Update { n: u32, per_row: u32, per_group: u32, branches: u32, stream: u32, a: f32, w0: f32, w1: f32, sigma: f32 }
struct QSample { n: u32, per_seq: u32 }

@group(0) @binding(0) var<uniform> up: Update;
@group(0) @binding(1) var<storage, read> u_x: array<f32>;
@group(0) @binding(2) var<storage, read> u_pred: array<f32>;
@group(0) @binding(3) var<storage, read> u_seeds: array<u32>;
@group(0) @binding(4) var<storage, read_write> u_out: array<f32>;

@compute @workgroup_size(64)
fn sampler_update(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= up.n) { return; }
    let p0 = i + (i / up.per_group) * (up.branches - 1u) * up.per_group;
    var x = up.a * u_x[i] + up.w0 * u_pred[p0];
    if (up.branches == 2u) {
        x += up.w1 * u_pred[p0 + up.per_group];
    }
    if (up.sigma != 0.0) {
        let r = i / up.per_row;
        x += up.sigma * normal_at(i - r * up.per_row, up.stream, u_seeds[2u * r], u_seeds[2u * r + 1u]);
    }
    u_out[i] = x;
}

@group(0) @binding(0) var<uniform> qp: QSample;
@group(0) @binding(1) var<storage, read> q_x0: array<f32>;
@group(0) @binding(2) var<storage, read> q_eps: array<f32>;
@group(0) @binding(3) var<storage, read> q_t: array<u32>;
@group(0) @binding(4) var<storage, read> q_table: array<f32>;
@group(0) @binding(5) var<storage, read_write> q_out: array<f32>;

@compute @workgroup_size(64)
fn q_sample(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= qp.n) { return; }
    let row = q_t[i / qp.per_seq] * 8u;
    q_out[i] = q_table[row] * q_x0[i] + q_table[row + 1u] * q_eps[i];
}
