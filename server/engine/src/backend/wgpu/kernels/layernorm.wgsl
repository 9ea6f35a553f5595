// y = (x - mean) / sqrt(var + eps) * weight + bias over rows of width d; one workgroup per row,
// two passes (mean, then the variance of the centred row) as the CPU backend.

struct Params {
    rows: u32, d: u32, x_off: u32, y_off: u32,
    g_off: u32, b_off: u32, eps: f32, _p0: u32,
}

// Binding 0 (`pu`), `p` and `load_params`: prelude.wgsl, prepended by pipelines.rs.
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;

var<workgroup> red: array<f32, 64>;

fn reduce(li: u32, v: f32) -> f32 {
    red[li] = v;
    workgroupBarrier();
    for (var s = 32u; s > 0u; s >>= 1u) {
        if (li < s) { red[li] += red[li + s]; }
        workgroupBarrier();
    }
    let total = red[0];
    workgroupBarrier();
    return total;
}

@compute @workgroup_size(64, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    load_params(li);
    let row = wid.x + wid.y * nwg.x;
    if (row >= p.rows) { return; }
    let xb = p.x_off + row * p.d;
    var s = 0.0;
    for (var i = li; i < p.d; i += 64u) { s += x[xb + i]; }
    let mean = reduce(li, s) / f32(p.d);
    var q = 0.0;
    for (var i = li; i < p.d; i += 64u) { let c = x[xb + i] - mean; q += c * c; }
    let rstd = 1.0 / sqrt(reduce(li, q) / f32(p.d) + p.eps);
    let yb = p.y_off + row * p.d;
    for (var i = li; i < p.d; i += 64u) {
        y[yb + i] = (x[xb + i] - mean) * rstd * w[p.g_off + i] + w[p.b_off + i];
    }
}
