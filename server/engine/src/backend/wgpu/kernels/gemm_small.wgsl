// gemm.wgsl's product for narrow outputs (the pose heads, N = 3, and the critic's head, N = 5,
// which the 64-wide tile ran with 61 or 59 of its 64 columns idle): a 128 x 8 output tile per
// workgroup, 256 threads with a 1 x 4 register block each (row li / 2, column quad li % 2),
// K in steps of 8. The same tile loads as gemm128.wgsl (fetch_tiles and stash_tiles with
// BM = 128, BK = 8) and the same per-output summation (fma over k = 0..K-1 in order), so it
// gives the other tiles' bits.

// Parameters, bindings, fetch_tiles, stash_tiles and store: gemm_common.wgsl, appended by pipelines.rs.

const BM: u32 = 128u;
const BN: u32 = 8u;
const BK: u32 = 8u;
const AS: u32 = BM / 4u + 1u;

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    load_params(li);
    let origin = tile_origin(wid, nwg);
    let m0 = origin.x;
    let n0 = origin.y;
    let kb = origin.z;
    let ke = origin.w;
    if (m0 >= p.rows) { return; }
    if (ln_on(n0)) { ln_stats(li, m0); }
    let mm = li / 2u;
    let quad = li % 2u;
    var acc = vec4<f32>(0.0);
    var f = fetch_tiles(li, m0, n0, kb, ke);
    for (var k0 = kb; k0 < ke; k0 += BK) {
        stash_tiles(li, f);
        workgroupBarrier();
        if (k0 + BK < ke) { f = fetch_tiles(li, m0, n0, k0 + BK, ke); }
        for (var kk = 0u; kk < BK; kk++) {
            let av = as_[kk * AS + mm / 4u][mm % 4u];
            acc = fma(vec4<f32>(av), bs[kk * 2u + quad], acc);
        }
        workgroupBarrier();
    }
    let r = m0 + mm;
    if (r < p.rows) {
        for (var q = 0u; q < 4u; q++) {
            let j = n0 + quad * 4u + q;
            if (j < p.n) { store_slice(r, j, acc[q], kb); }
        }
    }
    if ((p.flags & ZOUT) != 0u) { zout(li, m0); }
}
