// Copies `count` slots of `width` floats per job for `jobs` jobs between two slot layouts:
// slot c of job j goes from src_off + (j src_n + src_first + c) width to
// dst_off + (j dst_n + dst_first + c) width. The elite-reusing round (reuse.rs) gathers the
// slots it runs into compact rows for the network and scatters the results back to the
// history rows. `between` copies `a` to `b`, `within` inside `a` (the noise).

struct Params {
    jobs: u32, count: u32, width: u32, _p0: u32,
    src_off: u32, src_n: u32, src_first: u32, _p1: u32,
    dst_off: u32, dst_n: u32, dst_first: u32, _p2: u32,
}

// Binding 0 (`pu`), `p` and `load_params`: prelude.wgsl, prepended by pipelines.rs.
@group(0) @binding(1) var<storage, read_write> a: array<f32>;
@group(0) @binding(2) var<storage, read_write> b: array<f32>;

// The source and destination float of invocation `i`, or none past the end.
fn place(i: u32) -> vec3<u32> {
    let row = i / p.width;
    let j = row / p.count;
    let c = row % p.count;
    let k = i % p.width;
    let src = p.src_off + (j * p.src_n + p.src_first + c) * p.width + k;
    let dst = p.dst_off + (j * p.dst_n + p.dst_first + c) * p.width + k;
    return vec3<u32>(src, dst, select(0u, 1u, i < p.jobs * p.count * p.width));
}

@compute @workgroup_size(256, 1, 1)
fn between(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) li: u32) {
    load_params(li);
    let at = place(gid.x + gid.y * nwg.x * 256u);
    if (at.z == 1u) { b[at.y] = a[at.x]; }
}

@compute @workgroup_size(256, 1, 1)
fn within(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) li: u32) {
    load_params(li);
    let at = place(gid.x + gid.y * nwg.x * 256u);
    if (at.z == 1u) { a[at.y] = a[at.x]; }
}
