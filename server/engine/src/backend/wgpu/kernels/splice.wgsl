// The elitist splice of round t >= 1 (models/README.md §6 step 2): slot n < E'_{t-1} of
// job j takes row e_n of round t-1's stage-I poses, candidates and rewards, replacing the
// network's output for that slot; E' and e come from round t-1's Pareto outputs. Both rounds'
// rows are in the history buffers (the network writes round t's there), disjoint ranges. One dispatch for the three tensors, one invocation per output float: the first
// jobs N span floats are Y1's, the next as many T_pred's, then jobs N O rewards.

struct Params {
    n: u32, span: u32, width_r: u32, jobs: u32,
    // src_off: round t-1's first float in the pose histories (src_off_r: rewards');
    // pout_row: (t-1) * stride, the first Pareto output row of round t-1.
    src_off: u32, src_off_r: u32, pout_row: u32, _p0: u32,
    // dst_off: round t's first float in the pose histories (dst_off_r: the rewards').
    dst_off: u32, dst_off_r: u32, _p1: u32, _p2: u32,
}

// Binding 0 (`pu`), `p` and `load_params`: prelude.wgsl, prepended by pipelines.rs.
@group(0) @binding(1) var<storage, read_write> y1: array<f32>;
@group(0) @binding(2) var<storage, read_write> cand: array<f32>;
@group(0) @binding(3) var<storage, read_write> rewards: array<f32>;
@group(0) @binding(4) var<storage, read> pout: array<u32>;

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    load_params(li);
    var i = gid.x + gid.y * nwg.x * 256u;
    let poses = p.jobs * p.n * p.span;
    var tensor = 0u;
    if (i >= poses) { i -= poses; tensor = 1u; }
    if (tensor == 1u && i >= poses) { i -= poses; tensor = 2u; }
    if (tensor == 2u && i >= p.jobs * p.n * p.width_r) { return; }
    let width = select(p.span, p.width_r, tensor == 2u);
    let row = i / width;
    let j = row / p.n;
    let slot = row % p.n;
    // pareto.wgsl's layout: ranks, crowding, guidance [N] each, final, E', elites [N].
    let o = (p.pout_row + j) * (4u * p.n + 2u);
    if (slot >= pout[o + 3u * p.n + 1u]) { return; }
    let e = pout[o + 3u * p.n + 2u + slot];
    let at = (j * p.n + e) * width + i % width;
    if (tensor == 0u) {
        y1[p.dst_off + i] = y1[p.src_off + at];
    } else if (tensor == 1u) {
        cand[p.dst_off + i] = cand[p.src_off + at];
    } else {
        rewards[p.dst_off_r + i] = rewards[p.src_off_r + at];
    }
}
