// Shared by gemm.wgsl (64 x 64 tiles) and gemm128.wgsl (128 x 128): parameters, bindings, the
// tile loads and the epilogue. pipelines.rs appends this to each of them (WGSL has no #include);
// the tile constants BM, BN, BK are declared by the including kernel (module-scope declarations
// may come in any order). Both tiles move 1024 A values and 256 B vec4s per K step, four and one
// per thread of the 256: BM * BK = 1024 and BK * BN / 4 = 256.

struct Params {
    rows: u32, k: u32, n: u32, flags: u32,
    a_off: u32, a_ld: u32, a_grp: u32, a_gs: u32,
    c_off: u32, c_ld: u32, c_grp: u32, c_gs: u32,
    w_off: u32, b_off: u32, x_off: u32, x_div: u32,
    x_mod: u32, tiles_n: u32, pos_off: u32, _p1: u32,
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
// flags bits 4-5: 1 = extra[x_off + ((r / x_div) % x_mod) n + j], 2 = extra[x_off + rowmap[r / x_div] n + j],
// 3 = w[pos_off + (r % x_mod) n + j] (a positional table of the weights), then mode 2's term.

var<workgroup> as_: array<vec4<f32>, 256>; // [BK][BM / 4]: a thread's 4 rows are one vec4
var<workgroup> bs: array<vec4<f32>, 256>; // [BK][BN / 4]

fn a_index(r: u32, kk: u32) -> u32 {
    return p.a_off + ((r / p.a_grp) * p.a_gs + r % p.a_grp) * p.a_ld + kk;
}

fn c_index(r: u32, j: u32) -> u32 {
    return p.c_off + ((r / p.c_grp) * p.c_gs + r % p.c_grp) * p.c_ld + j;
}

// The tiles of the K step at k0 into workgroup memory (the caller puts the barriers around it).
fn load_tiles(li: u32, m0: u32, n0: u32, k0: u32) {
    // A tile: 1024 values, 4 per thread, read along k (coalesced); stored k-major.
    for (var i = 0u; i < 4u; i++) {
        let e = li + i * 256u;
        let mm = e / BK;
        let kk = e % BK;
        let r = m0 + mm;
        let kg = k0 + kk;
        var v = 0.0;
        if (r < p.rows && kg < p.k) { v = a[a_index(r, kg)]; }
        as_[kk * (BM / 4u) + mm / 4u][mm % 4u] = v;
    }
    // B tile: BK x BN, one vec4 (4 columns) per thread.
    let kk = li / (BN / 4u);
    let jj = (li % (BN / 4u)) * 4u;
    let kg = k0 + kk;
    var v = vec4<f32>(0.0);
    if (kg < p.k) {
        let base = p.w_off + kg * p.n + n0 + jj;
        for (var q = 0u; q < 4u; q++) {
            if (n0 + jj + q < p.n) { v[q] = w[base + q]; }
        }
    }
    bs[kk * (BN / 4u) + li % (BN / 4u)] = v;
}

// Output (r, j) from its sum over k: bias, the extra vector, accumulation, activation.
fn store(r: u32, j: u32, sum: f32) {
    let mode = (p.flags >> 4u) & 3u;
    var v = sum + w[p.b_off + j];
    if (mode == 1u) {
        v += extra[p.x_off + ((r / p.x_div) % p.x_mod) * p.n + j];
    } else if (mode >= 2u) {
        if (mode == 3u) { v += w[p.pos_off + (r % p.x_mod) * p.n + j]; }
        v += extra[p.x_off + rowmap[r / p.x_div] * p.n + j];
    }
    let ci = c_index(r, j);
    if ((p.flags & ACCUMULATE) != 0u) { v += c[ci]; }
    if ((p.flags & RELU) != 0u) { v = max(v, 0.0); }
    if ((p.flags & SIGMOID) != 0u) { v = 1.0 / (1.0 + exp(-v)); }
    c[ci] = v;
}
