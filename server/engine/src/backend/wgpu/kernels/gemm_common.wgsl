// Shared by gemm.wgsl (64 x 64 tiles), gemm128.wgsl (128 x 128) and gemm_small.wgsl (128 x 8,
// whose B tile is the first 16 vec4s): parameters, bindings, the
// tile loads and the epilogue. pipelines.rs appends this to each of them (WGSL has no #include);
// the tile constants BM, BN, BK and AS are declared by the including kernel (module-scope declarations
// may come in any order). Both tiles move 1024 A values and 256 B vec4s per K step, four and one
// per thread of the 256: BM * BK = 1024 and BK * BN / 4 = 256.

struct Params {
    rows: u32, k: u32, n: u32, flags: u32,
    a_off: u32, a_ld: u32, a_grp: u32, a_gs: u32,
    c_off: u32, c_ld: u32, c_grp: u32, c_gs: u32,
    w_off: u32, b_off: u32, x_off: u32, x_div: u32,
    x_mod: u32, tiles_n: u32, pos_off: u32, pos_mod: u32,
    // LN: gamma and beta (weights buffer), eps; POOL: rows pooled; WT: where LN(A) goes.
    ln_g: u32, ln_b: u32, eps: f32, pool: u32,
    wt_off: u32, wt_ld: u32,
    // ZOUT: the noise at extra[e_off + r 3 + c]; EMBED3 (ZOUT): W^T [3, k] and bias, and
    // (EMBED3) the per-scene vectors in extra.
    e_off: u32, e3_w: u32, e3_b: u32, e3_x: u32,
    // LN only in the column tiles before ln_cols (0: all), a multiple of both tiles' width:
    // products of a row's normalised and raw A stacked in one dispatch.
    ln_cols: u32,
    // Split-K (see tile_origin): each workgroup sums one slice of k_split k's; slice z > 0 stores
    // its raw sum z c_zs floats after C, slice 0 the whole epilogue. The reader of such a
    // product sums its a_nz slices, a_zs floats apart (a_at).
    k_split: u32, c_zs: u32, a_nz: u32, a_zs: u32, _p1: u32,
    // DECODE / EMBED3: pose offset and scale; ZOUT: (c_a, c_s).
    f0: vec4<f32>, f1: vec4<f32>,
}

// Binding 0 (`pu`), `p` and `load_params`: prelude.wgsl, prepended by pipelines.rs.
// A and the weights are bound as vec4s for the whole-vec4 loads of A4 and B4; af and wf read
// one float (the host sizes every buffer to a whole number of vec4s).
@group(0) @binding(1) var<storage, read> a: array<vec4<f32>>;
// W^T [k, n] at w_off and bias [n] at b_off (the weights buffer).
@group(0) @binding(2) var<storage, read> w: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> extra: array<f32>;
@group(0) @binding(4) var<storage, read> rowmap: array<u32>;
@group(0) @binding(5) var<storage, read_write> c: array<f32>;
// WT's output (LN(A) as the prologue computed it); bound to `c` again when unused.
@group(0) @binding(6) var<storage, read_write> aout: array<f32>;

// Epilogue flags.
const RELU: u32 = 1u;
const ACCUMULATE: u32 = 2u;
const SIGMOID: u32 = 4u;
// v += extra[x_off + r n + j] (a residual from another buffer; extra modes off).
const RESID: u32 = 8u;
// flags bits 4-5: 1 = extra[x_off + ((r / x_div) % x_mod) n + j], 2 = extra[x_off + rowmap[r / x_div] n + j].
// v += w[pos_off + (r % pos_mod) n + j] (a positional table of the weights), before the mode's term.
const POSW: u32 = 64u;
// A prologues (applied as A is loaded; at most one of LN, POOL, EMBED3):
// layer norm of each A row (statistics computed by the workgroup first, see ln_stats).
const LN: u32 = 128u;
// The LN'd A written to aout too, by the workgroups of the first column tile.
const WT: u32 = 256u;
// Epilogue: (x, y) = denorm(v), heading = pi tanh(v), as pointwise.wgsl's decode.
const DECODE: u32 = 2048u;
// A[r, kk] = max_q a[r pool + q, kk] (the critic's temporal max-pool).
const POOL: u32 = 4096u;
// A[r, kk] = relu(sum_c norm(a[r, c]) w[e3_w + c k + kk] + w[e3_b + kk] + extra[e3_x + rowmap[r / x_div] k + kk]):
// anchor init's first layer (K = 3) computed as the second one loads it.
const EMBED3: u32 = 8192u;
// The raw A (the sum of its split-K slices, before any layer norm) written to aout too, by the
// workgroups of the first column tile: where a split product's reader materialises it.
const WRAW: u32 = 32768u;
// Loads (same values, same arithmetic, so the same bits): A4, each thread's 4 A values of a
// K step are 4 consecutive k of one row, one vec4 load (A's offset, row stride and k multiples
// of 4; no POOL or EMBED3); B4, each thread's 4 B columns one vec4 load (w_off and n multiples
// of 4).
const A4: u32 = 65536u;
const B4: u32 = 131072u;
// After the store (N <= BN: the workgroup holds its rows' whole outputs C, the stage-I pose
// head): Z = LN(A) + (f0.x C + f0.y extra[e_off + r 3 + c]) W_e + b_e + w[pos_off + (r % pos_mod) k + j]
// into aout, W_e^T [3, k] at e3_w, b_e at e3_b (stage II's noising step, pose embedding and
// A_AR residual, in stage II's order of additions); see zout.
const ZOUT: u32 = 16384u;

// [BK][AS]: a thread's 4 rows are one vec4; each kernel's row stride AS = BM / 4 + 1 vec4s
// (one of padding) spreads the column-wise stores of stash_tiles over the banks: with 32 banks
// of 4 bytes, 16 consecutive k (the 64 tile) fall on 8 bank quads, two each, and 8 (the 128
// tile) on 8, one each, where the unpadded stride put every k of a warp on one bank.
var<workgroup> as_: array<vec4<f32>, 272>; // 16 x 17 (64 tile) or 8 x 33 (128 tile)
var<workgroup> bs: array<vec4<f32>, 256>; // [BK][BN / 4]
// LN: four partial sums per row, then each row's mean and 1 / std.
var<workgroup> ln_part: array<f32, 512>;
var<workgroup> ln_mean: array<f32, 128>;
var<workgroup> ln_rstd: array<f32, 128>;

// The workgroup's output tile (its first row and first column) and its range [kb, ke) of k.
// Split-K (k_split > 0, a multiple of both tiles' BK): consecutive workgroups take the
// ceil(k / k_split) slices of one tile, so a small batch fills more of the GPU; each slice
// sums its k's in order, and the reader adds the slices in order (a_at), whatever the batch,
// so the bits stay batch-invariant and equal between the tiles.
fn tile_origin(wid: vec3<u32>, nwg: vec3<u32>) -> vec4<u32> {
    var tile = wid.x + wid.y * nwg.x;
    var kb = 0u;
    var ke = p.k;
    if (p.k_split != 0u) {
        let nz = (p.k + p.k_split - 1u) / p.k_split;
        kb = (tile % nz) * p.k_split;
        ke = min(kb + p.k_split, p.k);
        tile = tile / nz;
    }
    return vec4<u32>((tile / p.tiles_n) * BM, (tile % p.tiles_n) * BN, kb, ke);
}

fn af(i: u32) -> f32 { return a[i >> 2u][i & 3u]; }
fn wf(i: u32) -> f32 { return w[i >> 2u][i & 3u]; }

// Float i of A: the sum of its a_nz split-K slices in slice order (the float itself unsplit).
fn a_at(i: u32) -> f32 {
    var v = af(i);
    for (var z = 1u; z < p.a_nz; z++) { v += af(i + z * p.a_zs); }
    return v;
}

// Floats i..i+3 of A (i a multiple of 4) as a_at: the same additions, a vec4 at a time.
fn a_at4(i: u32) -> vec4<f32> {
    var v = a[i >> 2u];
    for (var z = 1u; z < p.a_nz; z++) { v += a[(i + z * p.a_zs) >> 2u]; }
    return v;
}

fn a_index(r: u32, kk: u32) -> u32 {
    return p.a_off + ((r / p.a_grp) * p.a_gs + r % p.a_grp) * p.a_ld + kk;
}

fn c_index(r: u32, j: u32) -> u32 {
    return p.c_off + ((r / p.c_grp) * p.c_gs + r % p.c_grp) * p.c_ld + j;
}

// Row sums of the tile's rows in a fixed order whatever the tile: partial q of row r sums
// the elements kk = q, q + 4, ... in order, the row's total is (s0 + s1) + (s2 + s3). Both
// tiles run the same arithmetic per row (the 64-row tile one partial per thread, the 128-row
// two), so they give the same bits, and a row's statistics use that row only.
fn row_sums(li: u32, m0: u32, centred: bool) {
    for (var e = li; e < BM * 4u; e += 256u) {
        let mm = e / 4u;
        let r = m0 + mm;
        var s = 0.0;
        if (r < p.rows) {
            var mean = 0.0;
            if (centred) { mean = ln_mean[mm]; }
            let base = a_index(r, 0u);
            for (var kk = e % 4u; kk < p.k; kk += 4u) {
                let x = a_at(base + kk);
                if (centred) { let d = x - mean; s += d * d; } else { s += x; }
            }
        }
        ln_part[e] = s;
    }
    workgroupBarrier();
}

// LN: mean and 1 / sqrt(var + eps) of each of the tile's rows (two passes, as layernorm.wgsl).
fn ln_stats(li: u32, m0: u32) {
    row_sums(li, m0, false);
    for (var mm = li; mm < BM; mm += 256u) {
        let q = mm * 4u;
        ln_mean[mm] = ((ln_part[q] + ln_part[q + 1u]) + (ln_part[q + 2u] + ln_part[q + 3u])) / f32(p.k);
    }
    workgroupBarrier();
    row_sums(li, m0, true);
    for (var mm = li; mm < BM; mm += 256u) {
        let q = mm * 4u;
        let v = ((ln_part[q] + ln_part[q + 1u]) + (ln_part[q + 2u] + ln_part[q + 3u])) / f32(p.k);
        ln_rstd[mm] = 1.0 / sqrt(v + p.eps);
    }
    workgroupBarrier();
}

// norm(v) = 2 (v + f0[col]) / f1[col] - 1 (pose column col; pointwise.wgsl's norm_pose).
fn norm_pose(v: f32, col: u32) -> f32 {
    return 2.0 * (v + p.f0[col]) / p.f1[col] - 1.0;
}

// Whether the workgroup of the column tile at n0 normalises its A rows.
fn ln_on(n0: u32) -> bool {
    return (p.flags & LN) != 0u && (p.ln_cols == 0u || n0 < p.ln_cols);
}

// A[r, kg] of the prologues that build A from other values (POOL, EMBED3); the others are
// ln_apply of the raw A.
fn a_derived(r: u32, kg: u32) -> f32 {
    if ((p.flags & POOL) != 0u) {
        var m = a_at(a_index(r * p.pool, kg));
        for (var q = 1u; q < p.pool; q++) { m = max(m, a_at(a_index(r * p.pool + q, kg))); }
        return m;
    }
    var s = 0.0;
    for (var q = 0u; q < 3u; q++) {
        s = fma(norm_pose(a_at(a_index(r, q)), q), wf(p.e3_w + q * p.k + kg), s);
    }
    var v = s + wf(p.e3_b + kg);
    v += extra[p.e3_x + rowmap[r / p.x_div] * p.k + kg];
    return max(v, 0.0);
}

// The LN prologue on a raw A value (unchanged where the tile does not normalise).
fn ln_apply(x: f32, kg: u32, mm: u32, n0: u32) -> f32 {
    var v = x;
    if (ln_on(n0)) { v = (v - ln_mean[mm]) * ln_rstd[mm] * wf(p.ln_g + kg) + wf(p.ln_b + kg); }
    return v;
}

// One thread's share of the tiles of the K step at k0, fetched into registers so that the
// next step's global loads are in flight while the current step computes (double buffering:
// the values and the arithmetic are the same, only their timing moves).
struct Fetched {
    a: vec4<f32>, // A values e = li + i 256, i = 0..3
    b: vec4<f32>, // B's 4 columns at (li / (BN / 4), li % (BN / 4))
}

fn fetch_tiles(li: u32, m0: u32, n0: u32, k0: u32, ke: u32) -> Fetched {
    var f: Fetched;
    if ((p.flags & A4) != 0u) {
        // A tile: row li / (BK / 4), k's kq..kq+3, one vec4 (ke and k multiples of 4).
        let mm = li / (BK / 4u);
        let kq = (li % (BK / 4u)) * 4u;
        let r = m0 + mm;
        let kg = k0 + kq;
        if (r < p.rows && kg < ke) {
            let raw = a_at4(a_index(r, kg));
            for (var q = 0u; q < 4u; q++) { f.a[q] = ln_apply(raw[q], kg + q, mm, n0); }
            if (n0 == 0u && (p.flags & (WT | WRAW)) != 0u) {
                let out = select(f.a, raw, (p.flags & WRAW) != 0u);
                for (var q = 0u; q < 4u; q++) { aout[p.wt_off + r * p.wt_ld + kg + q] = out[q]; }
            }
        }
    } else {
        // A tile: 1024 values, 4 per thread, read along k (coalesced).
        for (var i = 0u; i < 4u; i++) {
            let e = li + i * 256u;
            let mm = e / BK;
            let r = m0 + mm;
            let kg = k0 + e % BK;
            var v = 0.0;
            if (r < p.rows && kg < ke) {
                var raw = 0.0;
                if ((p.flags & (POOL | EMBED3)) != 0u) {
                    v = a_derived(r, kg);
                } else {
                    raw = a_at(a_index(r, kg));
                    v = ln_apply(raw, kg, mm, n0);
                }
                if (n0 == 0u && (p.flags & (WT | WRAW)) != 0u) {
                    aout[p.wt_off + r * p.wt_ld + kg] = select(v, raw, (p.flags & WRAW) != 0u);
                }
            }
            f.a[i] = v;
        }
    }
    // B tile: BK x BN, one vec4 (4 columns) per thread (the first 16 of gemm_small's, all of
    // the square tiles': BK BN / 4 = 256).
    let kg = k0 + li / (BN / 4u);
    let jj = (li % (BN / 4u)) * 4u;
    if (kg < ke && li < BK * BN / 4u) {
        let base = p.w_off + kg * p.n + n0 + jj;
        if ((p.flags & B4) != 0u) {
            if (n0 + jj < p.n) { f.b = w[base >> 2u]; }
        } else {
            for (var q = 0u; q < 4u; q++) {
                if (n0 + jj + q < p.n) { f.b[q] = wf(base + q); }
            }
        }
    }
    return f;
}

// The fetched values into workgroup memory, A stored k-major (the caller puts the barriers
// around it).
fn stash_tiles(li: u32, f: Fetched) {
    if ((p.flags & A4) != 0u) {
        let mm = li / (BK / 4u);
        let kq = (li % (BK / 4u)) * 4u;
        for (var q = 0u; q < 4u; q++) { as_[(kq + q) * AS + mm / 4u][mm % 4u] = f.a[q]; }
    } else {
        for (var i = 0u; i < 4u; i++) {
            let e = li + i * 256u;
            let mm = e / BK;
            as_[(e % BK) * AS + mm / 4u][mm % 4u] = f.a[i];
        }
    }
    if (li < BK * BN / 4u) { bs[(li / (BN / 4u)) * (BN / 4u) + li % (BN / 4u)] = f.b; }
}

// Output (r, j) from its sum over k: bias, the extra vector, accumulation, activation.
fn store(r: u32, j: u32, sum: f32) {
    let mode = (p.flags >> 4u) & 3u;
    var v = sum + wf(p.b_off + j);
    if ((p.flags & POSW) != 0u) { v += wf(p.pos_off + (r % p.pos_mod) * p.n + j); }
    if (mode == 1u) {
        v += extra[p.x_off + ((r / p.x_div) % p.x_mod) * p.n + j];
    } else if (mode == 2u) {
        v += extra[p.x_off + rowmap[r / p.x_div] * p.n + j];
    }
    let ci = c_index(r, j);
    if ((p.flags & ACCUMULATE) != 0u) { v += c[ci]; }
    if ((p.flags & RESID) != 0u) { v += extra[p.x_off + r * p.n + j]; }
    if ((p.flags & RELU) != 0u) { v = max(v, 0.0); }
    if ((p.flags & SIGMOID) != 0u) { v = 1.0 / (1.0 + exp(-v)); }
    if ((p.flags & DECODE) != 0u) {
        if (j < 2u) {
            v = (v + 1.0) * p.f1[j] / 2.0 - p.f0[j];
        } else {
            let t = exp(-2.0 * abs(v));
            v = 3.14159265358979 * sign(v) * (1.0 - t) / (1.0 + t);
        }
    }
    c[ci] = v;
}

// Output (r, j) of the slice that starts at kb: slice 0 (and an unsplit product) through the
// epilogue, any other slice its raw sum, (kb / k_split) c_zs floats after C.
fn store_slice(r: u32, j: u32, sum: f32, kb: u32) {
    if (kb == 0u) {
        store(r, j, sum);
    } else {
        c[c_index(r, j) + (kb / p.k_split) * p.c_zs] = sum;
    }
}

// ZOUT's epilogue over the tile's rows: every thread of the workgroup calls it after its stores.
fn zout(li: u32, m0: u32) {
    storageBarrier();
    let d = p.k;
    for (var e = li; e < BM * d; e += 256u) {
        let mm = e / d;
        let j = e % d;
        let r = m0 + mm;
        if (r >= p.rows) { break; }
        var s = 0.0;
        for (var q = 0u; q < 3u; q++) {
            let xt = p.f0.x * c[c_index(r, q)] + p.f0.y * extra[p.e_off + r * 3u + q];
            s = fma(xt, wf(p.e3_w + q * d + j), s);
        }
        var v = s + wf(p.e3_b + j);
        v += wf(p.pos_off + (r % p.pos_mod) * d + j);
        v += (a_at(a_index(r, j)) - ln_mean[mm]) * ln_rstd[mm] * wf(p.ln_g + j) + wf(p.ln_b + j);
        aout[p.wt_off + r * p.wt_ld + j] = v;
    }
}
