// gemm.wgsl's product for large shapes: a 128 x 128 output tile per workgroup, 16 x 16 threads
// with an 8 x 8 register block each (two 4-row by two 4-column quads, 64 apart, so workgroup
// reads are whole vec4s), K in steps of 8. Same parameters and the same per-output summation
// (fma over k = 0..K-1 in order), so it gives gemm.wgsl's bits exactly.

struct Params {
    rows: u32, k: u32, n: u32, flags: u32,
    a_off: u32, a_ld: u32, a_grp: u32, a_gs: u32,
    c_off: u32, c_ld: u32, c_grp: u32, c_gs: u32,
    w_off: u32, b_off: u32, x_off: u32, x_div: u32,
    x_mod: u32, tiles_n: u32, _p0: u32, _p1: u32,
}

// Binding 0 (`pu`), `p` and `load_params`: prelude.wgsl, prepended by pipelines.rs.
@group(0) @binding(1) var<storage, read> a: array<f32>;
// W^T [k, n] at w_off and bias [n] at b_off (the weights buffer).
@group(0) @binding(2) var<storage, read> w: array<f32>;
@group(0) @binding(3) var<storage, read> extra: array<f32>;
@group(0) @binding(4) var<storage, read> rowmap: array<u32>;
@group(0) @binding(5) var<storage, read_write> c: array<f32>;

const RELU: u32 = 1u;
const ACCUMULATE: u32 = 2u;
const SIGMOID: u32 = 4u;
// flags bits 4-5: 1 = extra[x_off + ((r / x_div) % x_mod) n + j], 2 = extra[x_off + rowmap[r / x_div] n + j].

const BM: u32 = 128u;
const BN: u32 = 128u;
const BK: u32 = 8u;

var<workgroup> as_: array<vec4<f32>, 256>; // [BK][BM / 4]
var<workgroup> bs: array<vec4<f32>, 256>; // [BK][BN / 4]

fn a_index(r: u32, kk: u32) -> u32 {
    return p.a_off + ((r / p.a_grp) * p.a_gs + r % p.a_grp) * p.a_ld + kk;
}

fn c_index(r: u32, j: u32) -> u32 {
    return p.c_off + ((r / p.c_grp) * p.c_gs + r % p.c_grp) * p.c_ld + j;
}

@compute @workgroup_size(16, 16, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32, @builtin(local_invocation_id) lid: vec3<u32>) {
    load_params(li);
    let tile = wid.x + wid.y * nwg.x;
    let m0 = (tile / p.tiles_n) * BM;
    let n0 = (tile % p.tiles_n) * BN;
    if (m0 >= p.rows) { return; }
    let tx = lid.x;
    let ty = lid.y;
    var acc: array<vec4<f32>, 16>; // [row i][column quad h]: acc[i * 2 + h]
    for (var k0 = 0u; k0 < p.k; k0 += BK) {
        for (var i = 0u; i < 4u; i++) {
            let e = li + i * 256u;
            let mm = e / BK;
            let kk = e % BK;
            let r = m0 + mm;
            let kg = k0 + kk;
            var v = 0.0;
            if (r < p.rows && kg < p.k) { v = a[a_index(r, kg)]; }
            as_[kk * 32u + mm / 4u][mm % 4u] = v;
        }
        {
            let kk = li / 32u;
            let jj = (li % 32u) * 4u;
            let kg = k0 + kk;
            var v = vec4<f32>(0.0);
            if (kg < p.k) {
                let base = p.w_off + kg * p.n + n0 + jj;
                for (var q = 0u; q < 4u; q++) {
                    if (n0 + jj + q < p.n) { v[q] = w[base + q]; }
                }
            }
            bs[kk * 32u + li % 32u] = v;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk++) {
            let a0 = as_[kk * 32u + ty];
            let a1 = as_[kk * 32u + 16u + ty];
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
    let mode = (p.flags >> 4u) & 3u;
    for (var i = 0u; i < 8u; i++) {
        let r = m0 + select(64u + ty * 4u + i - 4u, ty * 4u + i, i < 4u);
        if (r >= p.rows) { continue; }
        for (var q = 0u; q < 8u; q++) {
            let j = n0 + select(64u + tx * 4u + q - 4u, tx * 4u + q, q < 4u);
            if (j >= p.n) { continue; }
            var v = acc[i * 2u + q / 4u][q % 4u] + w[p.b_off + j];
            if (mode == 1u) {
                v += extra[p.x_off + ((r / p.x_div) % p.x_mod) * p.n + j];
            } else if (mode == 2u) {
                v += extra[p.x_off + rowmap[r / p.x_div] * p.n + j];
            }
            let ci = c_index(r, j);
            if ((p.flags & ACCUMULATE) != 0u) { v += c[ci]; }
            if ((p.flags & RELU) != 0u) { v = max(v, 0.0); }
            if ((p.flags & SIGMOID) != 0u) { v = 1.0 / (1.0 + exp(-v)); }
            c[ci] = v;
        }
    }
}
