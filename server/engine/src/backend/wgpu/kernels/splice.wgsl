// Step 2 of elitist round t >= 1 (models/README.md §6): slot n of job j becomes
// (1 - a) parent + a refined in its rows of stage-I poses, candidates and rewards, the parent
// being round t-1's row its anchor came from (elite e_n for n < E'_{t-1}, else guidance draw
// g[(n - E') mod M]) and a the manifest's elite_step or offspring_step. a = 0 copies the
// parent and a = 1 keeps the network's row, exactly (format 2's splice). Both rounds' rows are
// in the history buffers (the network writes round t's there), disjoint ranges. One dispatch
// for the three tensors, one invocation per output float: the first jobs N span floats are
// Y1's, the next as many T_pred's, then jobs N O rewards.

struct Params {
    n: u32, span: u32, width_r: u32, jobs: u32,
    // src_off: round t-1's first float in the pose histories (src_off_r: rewards');
    // pout_row: (t-1) * stride, the first Pareto output row of round t-1.
    src_off: u32, src_off_r: u32, pout_row: u32, _p0: u32,
    // dst_off: round t's first float in the pose histories (dst_off_r: the rewards');
    // elite_step, offspring_step: the manifest's a of the two kinds of slot.
    dst_off: u32, dst_off_r: u32, elite_step: f32, offspring_step: f32,
}

// Binding 0 (`pu`), `p` and `load_params`: prelude.wgsl, prepended by pipelines.rs.
@group(0) @binding(1) var<storage, read_write> y1: array<f32>;
@group(0) @binding(2) var<storage, read_write> cand: array<f32>;
@group(0) @binding(3) var<storage, read_write> rewards: array<f32>;
@group(0) @binding(4) var<storage, read> pout: array<u32>;
// Per scene (INFO words, pareto.wgsl's): K, M, ...
@group(0) @binding(5) var<storage, read> info: array<u32>;

const INFO: u32 = 16u;

fn stepped(parent: f32, refined: f32, a: f32) -> f32 {
    if (a == 0.0) { return parent; }
    return (1.0 - a) * parent + a * refined;
}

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
    let n_el = pout[o + 3u * p.n + 1u];
    var e = 0u;
    var a = p.elite_step;
    if (slot < n_el) {
        e = pout[o + 3u * p.n + 2u + slot];
    } else {
        a = p.offspring_step;
        e = pout[o + 2u * p.n + (slot - n_el) % info[j * INFO + 1u]];
    }
    if (a == 1.0) { return; }
    let at = (j * p.n + e) * width + i % width;
    if (tensor == 0u) {
        y1[p.dst_off + i] = stepped(y1[p.src_off + at], y1[p.dst_off + i], a);
    } else if (tensor == 1u) {
        cand[p.dst_off + i] = stepped(cand[p.src_off + at], cand[p.dst_off + i], a);
    } else {
        rewards[p.dst_off_r + i] = stepped(rewards[p.src_off_r + at], rewards[p.dst_off_r + i], a);
    }
}
