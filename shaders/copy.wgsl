// Data movement. `copy_block`: with both tensors viewed as [outer, n, inner], copies
// src[o, s0 + j, i] to dst[o, d0 + j, i] for j < count (slice and concat along any axis).
// `gather_rows`: out[r, :] = table[ids[r], :] (embedding lookup; ids past the table give 0).

struct Block { total: u32, inner: u32, count: u32, n_src: u32, s0: u32, n_dst: u32, d0: u32 }
struct Gather { total: u32, width: u32, rows: u32 }

@group(0) @binding(0) var<uniform> cb: Block;
@group(0) @binding(1) var<storage, read> c_src: array<f32>;
@group(0) @binding(2) var<storage, read_write> c_dst: array<f32>;

@compute @workgroup_size(64)
fn copy_block(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    if (t >= cb.total) { return; }
    let i = t % cb.inner;
    let j = (t / cb.inner) % cb.count;
    let o = t / (cb.inner * cb.count);
    c_dst[(o * cb.n_dst + cb.d0 + j) * cb.inner + i] = c_src[(o * cb.n_src + cb.s0 + j) * cb.inner + i];
}

@group(0) @binding(0) var<uniform> gp: Gather;
@group(0) @binding(1) var<storage, read> g_table: array<f32>;
@group(0) @binding(2) var<storage, read> g_ids: array<u32>;
@group(0) @binding(3) var<storage, read_write> g_out: array<f32>;

@compute @workgroup_size(64)
fn gather_rows(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    if (t >= gp.total) { return; }
    let r = t / gp.width;
    let c = t % gp.width;
    let id = g_ids[r];
    g_out[t] = select(0.0, g_table[id * gp.width + c], id < gp.rows);
}

// `scatter_rows_add`: the gradient of gather_rows, d_table[v, c] = sum over r with ids[r] == v of
// d_out[r, c]; one table element per invocation, so no atomics and a fixed summation order.
struct Scatter { total: u32, width: u32, n: u32 }

@group(0) @binding(0) var<uniform> sc: Scatter;
@group(0) @binding(1) var<storage, read> s_dout: array<f32>;
@group(0) @binding(2) var<storage, read> s_ids: array<u32>;
@group(0) @binding(3) var<storage, read_write> s_dtable: array<f32>;

@compute @workgroup_size(64)
fn scatter_rows_add(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    if (t >= sc.total) { return; }
    let v = t / sc.width;
    let c = t % sc.width;
    var acc = 0.0;
    for (var r = 0u; r < sc.n; r++) {
        if (s_ids[r] == v) { acc += s_dout[r * sc.width + c]; }
    }
    s_dtable[t] = acc;
}
