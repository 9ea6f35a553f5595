// C[r, j] = epilogue(sum_k A[r, k] W^T[k, j] + bias[j]) for a row-major A with grouped rows.
// 64x64 output tile per workgroup, 16 x 16 threads with a 4 x 4 register block each,
// K in steps of 16 through workgroup memory. Every output sums k = 0..K-1 in order (split-K: each
// slice's k in order, the slices added in order by the reader), so a row's bits never depend
// on how many rows the call has (batch invariance).

// Parameters, bindings, fetch_tiles, stash_tiles and store: gemm_common.wgsl, appended by pipelines.rs.

const BM: u32 = 64u;
const BN: u32 = 64u;
const BK: u32 = 16u;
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
    var acc: array<vec4<f32>, 4>;
    var f = fetch_tiles(li, m0, n0, kb, ke);
    for (var k0 = kb; k0 < ke; k0 += BK) {
        stash_tiles(li, f);
        workgroupBarrier();
        if (k0 + BK < ke) { f = fetch_tiles(li, m0, n0, k0 + BK, ke); }
        for (var kk = 0u; kk < BK; kk++) {
            let av = as_[kk * AS + ty];
            let bv = bs[kk * 16u + tx];
            acc[0] = fma(vec4<f32>(av[0]), bv, acc[0]);
            acc[1] = fma(vec4<f32>(av[1]), bv, acc[1]);
            acc[2] = fma(vec4<f32>(av[2]), bv, acc[2]);
            acc[3] = fma(vec4<f32>(av[3]), bv, acc[3]);
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i++) {
        let r = m0 + ty * 4u + i;
        if (r >= p.rows) { break; }
        for (var q = 0u; q < 4u; q++) {
            let j = n0 + tx * 4u + q;
            if (j >= p.n) { break; }
            store_slice(r, j, acc[i][q], kb);
        }
    }
    if ((p.flags & ZOUT) != 0u) { zout(li, m0); }
}
