// DDPM (built on rng.wgsl's normal_at). The schedule is a [T, 8] table per timestep:
// 0 sqrt(abar_t), 1 sqrt(1 - abar_t), 2 b_t / sqrt(1 - abar_t), 3 1 / sqrt(a_t),
// 4 sigma_t = sqrt(b_t (1 - abar_{t-1}) / (1 - abar_t)) (0 at t = 0).
// `ddpm_step`: x_{t-1} = (x_t - c2 * eps_hat) * c3 + sigma_t * z, z drawn on the device row by
// row as rng.wgsl's `randn` draws it (element c of row r from the row's own seed).
// `q_sample`: x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) eps, t per sequence of `per_seq` values.

struct Step { n: u32, t: u32, stream: u32, per_row: u32 }
struct QSample { n: u32, per_seq: u32 }

@group(0) @binding(0) var<uniform> sp: Step;
@group(0) @binding(1) var<storage, read> s_x: array<f32>;
@group(0) @binding(2) var<storage, read> s_eps: array<f32>;
@group(0) @binding(3) var<storage, read> s_table: array<f32>;
@group(0) @binding(4) var<storage, read> s_seeds: array<u32>;
@group(0) @binding(5) var<storage, read_write> s_out: array<f32>;

@compute @workgroup_size(64)
fn ddpm_step(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= sp.n) { return; }
    let row = sp.t * 8u;
    var x = (s_x[i] - s_table[row + 2u] * s_eps[i]) * s_table[row + 3u];
    if (sp.t > 0u) {
        let r = i / sp.per_row;
        x += s_table[row + 4u] * normal_at(i - r * sp.per_row, sp.stream, s_seeds[2u * r], s_seeds[2u * r + 1u]);
    }
    s_out[i] = x;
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
