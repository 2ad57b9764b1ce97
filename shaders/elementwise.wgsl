// Element-wise ops. `unary`: fill, affine (a*x+b), GELU (exact-erf form), SiLU, sin, cos.
// `unary_backward`: dx = dy * f'(x) for GELU and SiLU.
// `binary`: add / sub / mul of two tensors with broadcasting (strides 0 on broadcast axes),
// shapes collapsed on the host to at most 8 axes; op 3 copies b broadcast to the output shape.

struct Unary { op: u32, n: u32, a: f32, b: f32 }
struct Binary { op: u32, n: u32, rank: u32, pad: u32,
                dims: array<vec4<u32>, 2>, sa: array<vec4<u32>, 2>, sb: array<vec4<u32>, 2> }

@group(0) @binding(0) var<uniform> u: Unary;
@group(0) @binding(1) var<storage, read> ux: array<f32>;
@group(0) @binding(2) var<storage, read_write> uy: array<f32>;

// erf by Abramowitz & Stegun 7.1.26 (|error| < 1.5e-7): WGSL has no erf.
fn erf_as(x: f32) -> f32 {
    let s = sign(x);
    let a = abs(x);
    let t = 1.0 / (1.0 + 0.3275911 * a);
    let poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))));
    return s * (1.0 - poly * exp(-a * a));
}

fn gelu(x: f32) -> f32 {
    return 0.5 * x * (1.0 + erf_as(x * 0.70710678118654752));
}

// exp(-x) clamped as the CPU's exp is: unclamped it overflows for x < -88, and WGSL lets the
// compiler assume that no infinity occurs.
fn sigmoid(x: f32) -> f32 {
    return 1.0 / (1.0 + exp(clamp(-x, -87.0, 88.0)));
}

fn silu(x: f32) -> f32 {
    return x * sigmoid(x);
}

@compute @workgroup_size(64)
fn unary(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= u.n) { return; }
    switch u.op {
        case 0u: { uy[i] = u.a; }
        case 1u: { uy[i] = u.a * ux[i] + u.b; }
        case 2u: { uy[i] = gelu(ux[i]); }
        case 3u: { uy[i] = silu(ux[i]); }
        case 4u: { uy[i] = sin(ux[i]); }
        default: { uy[i] = cos(ux[i]); }
    }
}

@group(0) @binding(0) var<uniform> bp: Binary;
@group(0) @binding(1) var<storage, read> ba: array<f32>;
@group(0) @binding(2) var<storage, read> bb: array<f32>;
@group(0) @binding(3) var<storage, read_write> bout: array<f32>;

@compute @workgroup_size(64)
fn binary(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= bp.n) { return; }
    var ia = 0u;
    var ib = 0u;
    if (bp.rank == 1u) {
        // One axis needs no integer division (slow on CPU adapters).
        ia = i * bp.sa[0][0];
        ib = i * bp.sb[0][0];
    } else {
        // Decompose the output index from the last axis up, accumulating each input's offset.
        var rest = i;
        for (var d = bp.rank; d > 0u; d--) {
            let k = d - 1u;
            let n = bp.dims[k / 4u][k % 4u];
            let c = rest % n;
            rest = rest / n;
            ia += c * bp.sa[k / 4u][k % 4u];
            ib += c * bp.sb[k / 4u][k % 4u];
        }
    }
    let a = ba[ia];
    let b = bb[ib];
    switch bp.op {
        case 0u: { bout[i] = a + b; }
        case 1u: { bout[i] = a - b; }
        case 2u: { bout[i] = a * b; }
        case 3u: { bout[i] = b; }
        case 4u: { bout[i] = min(a, b); }
        default: { bout[i] = select(0.0, 1.0, a <= b); }
    }
}

@group(0) @binding(0) var<uniform> dp: Unary;
@group(0) @binding(1) var<storage, read> dx_x: array<f32>;
@group(0) @binding(2) var<storage, read> dx_dy: array<f32>;
@group(0) @binding(3) var<storage, read_write> dx_out: array<f32>;

@compute @workgroup_size(64)
fn unary_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 64u;
    if (i >= dp.n) { return; }
    let x = dx_x[i];
    var d: f32;
    if (dp.op == 2u) {
        // d/dx [x Phi(x)] = Phi(x) + x phi(x)
        d = 0.5 * (1.0 + erf_as(x * 0.70710678118654752)) + x * 0.3989422804014327 * exp(-0.5 * x * x);
    } else {
        let s = sigmoid(x);
        d = s * (1.0 + x * (1.0 - s));
    }
    dx_out[i] = dx_dy[i] * d;
}
