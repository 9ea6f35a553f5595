// The gate of an elite-reusing round's spill pass (reuse.rs): opens (writes each gated
// dispatch's nominal workgroup counts into its indirect arguments) iff some running scene kept
// fewer than n_elite elites in round t-1 (E' of pareto.wgsl's output), else writes zeros, so
// the spill's dispatches run no workgroups. Gated dispatch s has 6 words in `args` from 6 s:
// the live x, y, z, then the nominal ones (written once, when the recording is built).

struct Params {
    first: u32, count: u32, pout_row: u32, jobs: u32,
    n: u32, n_elite: u32, _p0: u32, _p1: u32,
}

// Binding 0 (`pu`), `p` and `load_params`: prelude.wgsl, prepended by pipelines.rs.
@group(0) @binding(1) var<storage, read> pout: array<u32>;
@group(0) @binding(2) var<storage, read_write> args: array<u32>;

@compute @workgroup_size(64, 1, 1)
fn main(@builtin(local_invocation_index) li: u32) {
    load_params(li);
    var open = false;
    for (var j = 0u; j < p.jobs; j++) {
        // pareto.wgsl's layout: ranks, crowding, guidance [N] each, final, E', elites [N].
        let e = pout[(p.pout_row + j) * (4u * p.n + 2u) + 3u * p.n + 1u];
        open = open || e < p.n_elite;
    }
    for (var s = li; s < p.count; s += 64u) {
        let at = (p.first + s) * 6u;
        for (var k = 0u; k < 3u; k++) {
            args[at + k] = select(0u, args[at + 3u + k], open);
        }
    }
}
