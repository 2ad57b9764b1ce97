// Softmax over the rows of logits [rows, classes], one row per invocation, with the softmax
// cross-entropy loss against a class id per row: loss = logsumexp(row) - row[label], computed
// as (max - row[label]) + log(Σ exp(row - max)) so that neither large logits overflow nor a
// small loss cancels. With `labelled` 0 only the probabilities are written (labels and loss
// are not touched). A label >= classes cannot be caught here: its row's loss is NaN (the host
// checks labels where it has them, on the CPU backend).

struct Params { rows: u32, classes: u32, labelled: u32 }

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> logits: array<f32>;
@group(0) @binding(2) var<storage, read> labels: array<u32>;
@group(0) @binding(3) var<storage, read_write> probs: array<f32>;
@group(0) @binding(4) var<storage, read_write> loss: array<f32>;

fn nan() -> f32 {
    return bitcast<f32>(0x7fc00000u);
}

@compute @workgroup_size(64)
fn cross_entropy(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = gid.x + gid.y * nwg.x * 64u;
    if (r >= p.rows) { return; }
    let base = r * p.classes;
    var m = -3.40282347e+38;
    for (var j = 0u; j < p.classes; j++) { m = max(m, logits[base + j]); }
    var s = 0.0;
    for (var j = 0u; j < p.classes; j++) {
        let e = exp(logits[base + j] - m);
        probs[base + j] = e;
        s += e;
    }
    let inv = 1.0 / s;
    for (var j = 0u; j < p.classes; j++) { probs[base + j] *= inv; }
    if (p.labelled != 0u) {
        let l = labels[r];
        if (l < p.classes) {
            loss[r] = (m - logits[base + l]) + log(s);
        } else {
            loss[r] = nan();
        }
    }
}

// ---- Backward, from the saved probabilities, one element per invocation:
// dlogits[r, c] = g[r] · (probs[r, c] - [c == label[r]]) (NaN for a row whose label is out of
// range).

@group(0) @binding(1) var<storage, read> b_probs: array<f32>;
@group(0) @binding(2) var<storage, read> b_labels: array<u32>;
@group(0) @binding(3) var<storage, read> b_g: array<f32>;
@group(0) @binding(4) var<storage, read_write> b_dlogits: array<f32>;

@compute @workgroup_size(64)
fn cross_entropy_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    if (t >= p.rows * p.classes) { return; }
    let r = t / p.classes;
    let c = t % p.classes;
    let l = b_labels[r];
    let hot = select(0.0, 1.0, c == l);
    b_dlogits[t] = select(nan(), b_g[r] * (b_probs[t] - hot), l < p.classes);
}
