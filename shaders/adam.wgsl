// The optimizer. Global-norm clipping without a read-back: `sumsq_partial` writes the sum of
// squares of one gradient into acc[slot] (one workgroup, tree reduction); `clip_factor` turns
// acc[0..count] into acc[count] = min(1, max_norm / (norm + 1e-6)) and acc[count + 1] = norm;
// `adamw` updates a parameter and its moments in place, reading the factor; `ema` moves a
// parameter's running average towards it.

struct SumSq { n: u32, slot: u32 }
struct Clip { count: u32, max_norm: f32 }
struct Adam { n: u32, factor_slot: u32, lr: f32, beta1: f32, beta2: f32, eps: f32, weight_decay: f32, bc1: f32, bc2: f32 }

@group(0) @binding(0) var<uniform> sq: SumSq;
@group(0) @binding(1) var<storage, read> sq_x: array<f32>;
@group(0) @binding(2) var<storage, read_write> sq_acc: array<f32>;

var<workgroup> partial: array<f32, 64>;

@compute @workgroup_size(64)
fn sumsq_partial(@builtin(local_invocation_index) li: u32) {
    var s = 0.0;
    for (var i = li; i < sq.n; i += 64u) {
        let v = sq_x[i];
        s += v * v;
    }
    partial[li] = s;
    workgroupBarrier();
    for (var w = 32u; w > 0u; w = w / 2u) {
        if (li < w) { partial[li] += partial[li + w]; }
        workgroupBarrier();
    }
    if (li == 0u) { sq_acc[sq.slot] = partial[0]; }
}

@group(0) @binding(0) var<uniform> cl: Clip;
@group(0) @binding(1) var<storage, read_write> cl_acc: array<f32>;

@compute @workgroup_size(1)
fn clip_factor() {
    var s = 0.0;
    for (var i = 0u; i < cl.count; i++) { s += cl_acc[i]; }
    let norm = sqrt(s);
    var f = 1.0;
    if (cl.max_norm > 0.0) { f = min(1.0, cl.max_norm / (norm + 1e-6)); }
    cl_acc[cl.count] = f;
    cl_acc[cl.count + 1u] = norm;
}

@group(0) @binding(0) var<uniform> ap: Adam;
@group(0) @binding(1) var<storage, read_write> a_p: array<f32>;
@group(0) @binding(2) var<storage, read_write> a_m: array<f32>;
@group(0) @binding(3) var<storage, read_write> a_v: array<f32>;
@group(0) @binding(4) var<storage, read> a_g: array<f32>;
@group(0) @binding(5) var<storage, read> a_acc: array<f32>;

@compute @workgroup_size(64)
fn adamw(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= ap.n) { return; }
    let g = a_g[i] * a_acc[ap.factor_slot];
    let m = ap.beta1 * a_m[i] + (1.0 - ap.beta1) * g;
    let v = ap.beta2 * a_v[i] + (1.0 - ap.beta2) * g * g;
    a_m[i] = m;
    a_v[i] = v;
    let update = (m / ap.bc1) / (sqrt(v / ap.bc2) + ap.eps);
    a_p[i] = a_p[i] - ap.lr * (update + ap.weight_decay * a_p[i]);
}

struct Ema { n: u32, decay: f32 }

@group(0) @binding(0) var<uniform> ep: Ema;
@group(0) @binding(1) var<storage, read_write> e_avg: array<f32>;
@group(0) @binding(2) var<storage, read> e_p: array<f32>;

@compute @workgroup_size(64)
fn ema(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= ep.n) { return; }
    e_avg[i] = ep.decay * e_avg[i] + (1.0 - ep.decay) * e_p[i];
}
