// gemm.wgsl's product for large shapes: a 128 x 128 output tile per workgroup, 16 x 16 threads
// with an 8 x 8 register block each (two 4-row by two 4-column quads, 64 apart, so workgroup
// reads are whole vec4s), K in steps of 8. Same parameters and the same per-output summation
// (fma over k = 0..K-1 in order), so it gives gemm.wgsl's bits.

// Parameters, bindings, fetch_tiles, stash_tiles and store: gemm_common.wgsl, appended by pipelines.rs.

const BM: u32 = 128u;
const BN: u32 = 128u;
const BK: u32 = 8u;
const AS: u32 = BM / 4u + 1u;

@compute @workgroup_size(16, 16, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32, @builtin(local_invocation_id) lid: vec3<u32>) {
    load_params(li);
    let origin = tile_origin(wid, nwg);
    let m0 = origin.x;
    let n0 = origin.y;
    let kb = origin.z;
    let ke = origin.w;
    if (m0 >= p.rows) { return; }
    let tx = lid.x;
    let ty = lid.y;
    if (ln_on(n0)) { ln_stats(li, m0); }
    var acc: array<vec4<f32>, 16>; // [row i][column quad h]: acc[i * 2 + h]
    var f = fetch_tiles(li, m0, n0, kb, ke);
    for (var k0 = kb; k0 < ke; k0 += BK) {
        stash_tiles(li, f);
        workgroupBarrier();
        if (k0 + BK < ke) { f = fetch_tiles(li, m0, n0, k0 + BK, ke); }
        for (var kk = 0u; kk < BK; kk++) {
            let a0 = as_[kk * AS + ty];
            let a1 = as_[kk * AS + 16u + ty];
            let b0 = bs[kk * 32u + tx];
            let b1 = bs[kk * 32u + 16u + tx];
            for (var i = 0u; i < 4u; i++) {
                acc[i * 2u] = fma(vec4<f32>(a0[i]), b0, acc[i * 2u]);
                acc[i * 2u + 1u] = fma(vec4<f32>(a0[i]), b1, acc[i * 2u + 1u]);
                acc[(i + 4u) * 2u] = fma(vec4<f32>(a1[i]), b0, acc[(i + 4u) * 2u]);
                acc[(i + 4u) * 2u + 1u] = fma(vec4<f32>(a1[i]), b1, acc[(i + 4u) * 2u + 1u]);
            }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 8u; i++) {
        let r = m0 + select(64u + ty * 4u + i - 4u, ty * 4u + i, i < 4u);
        if (r >= p.rows) { continue; }
        for (var q = 0u; q < 8u; q++) {
            let j = n0 + select(64u + tx * 4u + q - 4u, tx * 4u + q, q < 4u);
            if (j >= p.n) { continue; }
            store_slice(r, j, acc[i * 2u + q / 4u][q % 4u], kb);
        }
    }
    if ((p.flags & ZOUT) != 0u) { zout(li, m0); }
}
