// The stylization of each sub-layer, fused: out = SiLU(y * scale + shift) for y [S, L, D] and a
// per-sequence scale and shift [S, D]. `scale_shift_silu_backward_input` gives dy,
// `scale_shift_silu_backward_params` (one invocation per (s, d), summing over L) dscale and dshift.

struct Dims { n: u32, len: u32, width: u32 }

// exp(-x) clamped as the CPU's exp is: unclamped it overflows for x < -88, and WGSL lets the
// compiler assume that no infinity occurs.
fn sigmoid(x: f32) -> f32 {
    return 1.0 / (1.0 + exp(clamp(-x, -87.0, 88.0)));
}

// d SiLU(u) / du
fn silu_grad(u: f32) -> f32 {
    let s = sigmoid(u);
    return s * (1.0 + u * (1.0 - s));
}

@group(0) @binding(0) var<uniform> fd: Dims;
@group(0) @binding(1) var<storage, read> f_y: array<f32>;
@group(0) @binding(2) var<storage, read> f_scale: array<f32>;
@group(0) @binding(3) var<storage, read> f_shift: array<f32>;
@group(0) @binding(4) var<storage, read_write> f_out: array<f32>;

@compute @workgroup_size(64)
fn scale_shift_silu(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= fd.n) { return; }
    let p = (i / (fd.len * fd.width)) * fd.width + i % fd.width;
    let u = f_y[i] * f_scale[p] + f_shift[p];
    f_out[i] = u * sigmoid(u);
}

@group(0) @binding(0) var<uniform> bd: Dims;
@group(0) @binding(1) var<storage, read> b_y: array<f32>;
@group(0) @binding(2) var<storage, read> b_scale: array<f32>;
@group(0) @binding(3) var<storage, read> b_shift: array<f32>;
@group(0) @binding(4) var<storage, read> b_dout: array<f32>;
@group(0) @binding(5) var<storage, read_write> b_dy: array<f32>;

@compute @workgroup_size(64)
fn scale_shift_silu_backward_input(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= bd.n) { return; }
    let p = (i / (bd.len * bd.width)) * bd.width + i % bd.width;
    let u = b_y[i] * b_scale[p] + b_shift[p];
    b_dy[i] = b_dout[i] * silu_grad(u) * b_scale[p];
}

@group(0) @binding(0) var<uniform> pd: Dims;
@group(0) @binding(1) var<storage, read> p_y: array<f32>;
@group(0) @binding(2) var<storage, read> p_scale: array<f32>;
@group(0) @binding(3) var<storage, read> p_shift: array<f32>;
@group(0) @binding(4) var<storage, read> p_dout: array<f32>;
@group(0) @binding(5) var<storage, read_write> p_dscale: array<f32>;
@group(0) @binding(6) var<storage, read_write> p_dshift: array<f32>;

// n here is S * D, one invocation per (s, d).
@compute @workgroup_size(64)
fn scale_shift_silu_backward_params(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let p = gid.x + gid.y * nwg.x * 64u;
    if (p >= pd.n) { return; }
    let s = p / pd.width;
    let d = p % pd.width;
    let sc = p_scale[p];
    let sh = p_shift[p];
    var dsc = 0.0;
    var dsh = 0.0;
    for (var l = 0u; l < pd.len; l++) {
        let i = (s * pd.len + l) * pd.width + d;
        let y = p_y[i];
        let g = p_dout[i] * silu_grad(y * sc + sh);
        dsc += g * y;
        dsh += g;
    }
    p_dscale[p] = dsc;
    p_dshift[p] = dsh;
}
