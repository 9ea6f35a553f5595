// The elitist splice of round t >= 1 (models/README.md §6 step 2): slot n < E'_{t-1} of
// job j takes row e_n of round t-1's tensor (stage-I poses, candidates or rewards, `width`
// floats a row) from a history buffer, replacing the network's output for that slot; E' and
// e come from round t-1's Pareto outputs. One invocation per output float.

struct Params {
    n: u32, width: u32, jobs: u32, src_off: u32,
    // pout_row: (t-1) * stride, the first Pareto output row of round t-1.
    pout_row: u32, _p0: u32, _p1: u32, _p2: u32,
}

// Binding 0 (`pu`), `p` and `load_params`: prelude.wgsl, prepended by pipelines.rs.
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read> pout: array<u32>;
@group(0) @binding(3) var<storage, read_write> dst: array<f32>;

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    load_params(li);
    let i = gid.x + gid.y * nwg.x * 256u;
    if (i >= p.jobs * p.n * p.width) { return; }
    let row = i / p.width;
    let j = row / p.n;
    let slot = row % p.n;
    // pareto.wgsl's layout: ranks, crowding, guidance [N] each, final, E', elites [N].
    let o = (p.pout_row + j) * (4u * p.n + 2u);
    if (slot >= pout[o + 3u * p.n + 1u]) { return; }
    let e = pout[o + 3u * p.n + 2u + slot];
    dst[i] = src[p.src_off + (j * p.n + e) * p.width + i % p.width];
}
