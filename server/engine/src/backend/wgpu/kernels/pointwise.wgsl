// Element-wise steps: pose normalisation, the noising step, the output decode, the critic's
// temporal max-pool. One invocation per output element.

struct Params {
    n: u32, a_off: u32, b_off: u32, y_off: u32,
    i0: u32, i1: u32, _p0: u32, _p1: u32,
    f0: vec4<f32>, f1: vec4<f32>,
}

// Binding 0 (`pu`), `p` and `load_params`: prelude.wgsl, prepended by pipelines.rs.
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;

// Every entry point's start: the parameters, then its element index. Each entry point keeps all
// three bindings in its interface (`_ = b[0]`), so they share one bind group layout.
fn begin(gid: vec3<u32>, nwg: vec3<u32>, li: u32) -> u32 {
    load_params(li);
    _ = b[0];
    return gid.x + gid.y * nwg.x * 256u;
}

// norm(v)_c = 2 (v_c + offset_c) / scale_c - 1; f0 = offset, f1 = scale.
@compute @workgroup_size(256, 1, 1)
fn norm_pose(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let i = begin(gid, nwg, li);
    if (i >= p.n) { return; }
    let c = i % 3u;
    y[p.y_off + i] = 2.0 * (a[p.a_off + i] + p.f0[c]) / p.f1[c] - 1.0;
}

// x_t = c_a Y1 + c_s eps; f0 = (c_a, c_s).
@compute @workgroup_size(256, 1, 1)
fn noise_mix(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let i = begin(gid, nwg, li);
    if (i >= p.n) { return; }
    y[p.y_off + i] = p.f0.x * a[p.a_off + i] + p.f0.y * b[p.b_off + i];
}

// (x, y) = denorm(o), heading = pi tanh(o_2); tanh from exp(-2|x|), which cannot overflow.
@compute @workgroup_size(256, 1, 1)
fn decode(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let i = begin(gid, nwg, li);
    if (i >= p.n) { return; }
    let c = i % 3u;
    let v = a[p.a_off + i];
    if (c < 2u) {
        y[p.y_off + i] = (v + 1.0) * p.f1[c] / 2.0 - p.f0[c];
    } else {
        let t = exp(-2.0 * abs(v));
        y[p.y_off + i] = 3.14159265358979 * sign(v) * (1.0 - t) / (1.0 + t);
    }
}

// v[n, j] = max_p A[n, p, j]; i0 = P, i1 = d.
@compute @workgroup_size(256, 1, 1)
fn maxpool(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let i = begin(gid, nwg, li);
    if (i >= p.n) { return; }
    let cand = i / p.i1;
    let j = i % p.i1;
    var m = a[p.a_off + cand * p.i0 * p.i1 + j];
    for (var q = 1u; q < p.i0; q++) { m = max(m, a[p.a_off + (cand * p.i0 + q) * p.i1 + j]); }
    y[p.y_off + i] = m;
}
