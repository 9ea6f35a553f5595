// C[r, j] = epilogue(sum_k A[r, k] W^T[k, j] + bias[j]) for a row-major A with grouped rows.
// 64x64 output tile per workgroup, 16 x 16 threads with a 4 x 4 register block each,
// K in steps of 16 through workgroup memory. Every output sums k = 0..K-1 in order, so a row's
// bits never depend on how many rows the call has (batch invariance).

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

const BM: u32 = 64u;
const BN: u32 = 64u;
const BK: u32 = 16u;

var<workgroup> as_: array<vec4<f32>, 256>; // [BK][BM / 4]: a thread's 4 rows are one vec4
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
    var acc: array<vec4<f32>, 4>;
    for (var k0 = 0u; k0 < p.k; k0 += BK) {
        // A tile: 1024 values, 4 per thread, read along k (coalesced); stored k-major.
        for (var i = 0u; i < 4u; i++) {
            let e = li + i * 256u;
            let mm = e / BK;
            let kk = e % BK;
            let r = m0 + mm;
            let kg = k0 + kk;
            var v = 0.0;
            if (r < p.rows && kg < p.k) { v = a[a_index(r, kg)]; }
            as_[kk * 16u + mm / 4u][mm % 4u] = v;
        }
        // B tile: 16 x 64, one vec4 (4 columns) per thread.
        {
            let kk = li / 16u;
            let jj = (li % 16u) * 4u;
            let kg = k0 + kk;
            var v = vec4<f32>(0.0);
            if (kg < p.k) {
                let base = p.w_off + kg * p.n + n0 + jj;
                for (var q = 0u; q < 4u; q++) {
                    if (n0 + jj + q < p.n) { v[q] = w[base + q]; }
                }
            }
            bs[kk * 16u + li % 16u] = v;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk++) {
            let av = as_[kk * 16u + ty];
            let bv = bs[kk * 16u + tx];
            acc[0] = fma(vec4<f32>(av[0]), bv, acc[0]);
            acc[1] = fma(vec4<f32>(av[1]), bv, acc[1]);
            acc[2] = fma(vec4<f32>(av[2]), bv, acc[2]);
            acc[3] = fma(vec4<f32>(av[3]), bv, acc[3]);
        }
        workgroupBarrier();
    }
    let mode = (p.flags >> 4u) & 3u;
    for (var i = 0u; i < 4u; i++) {
        let r = m0 + ty * 4u + i;
        if (r >= p.rows) { break; }
        for (var q = 0u; q < 4u; q++) {
            let j = n0 + tx * 4u + q;
            if (j >= p.n) { break; }
            var v = acc[i][q] + w[p.b_off + j];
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
