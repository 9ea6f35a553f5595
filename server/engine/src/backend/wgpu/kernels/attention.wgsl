// Fused multi-head attention, one workgroup per (candidate, head, chunk of its query rows):
// the chunk's queries, scores and softmax weights stay in workgroup memory; every key and
// value row is read once per workgroup and used for all of the chunk's rows. Keys are the
// candidate's own P rows ("local", optionally under the rectangular causal mask) followed by
// its scene's shared rows (history + image, or image); masked keys get weight exactly 0.

struct Params {
    rows: u32, poses: u32, heads: u32, dh: u32,
    q_off: u32, q_ld: u32, o_off: u32, o_ld: u32,
    l_on: u32, l_k_off: u32, l_v_off: u32, l_ld: u32,
    causal: u32, s_len: u32, s_k_off: u32, s_v_off: u32,
    s_ld: u32, s_scene: u32, map_div: u32, scale: f32,
    qr: u32, _p0: u32, _p1: u32, _p2: u32,
}

// Binding 0 (`pu`), `p` and `load_params`: prelude.wgsl, prepended by pipelines.rs.
@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(2) var<storage, read> lkv: array<f32>;
@group(0) @binding(3) var<storage, read> skv: array<f32>;
@group(0) @binding(4) var<storage, read> rowmap: array<u32>;
@group(0) @binding(5) var<storage, read_write> o: array<f32>;

// Host-side bounds (backend/wgpu/mod.rs): qr <= QR, qr * width <= SCORES, qr * dh <= QS.
const QR: u32 = 8u;
const SCORES: u32 = 2816u;
const QS: u32 = 1024u;
const MASKED: f32 = -3.4e38;
var<workgroup> sc: array<f32, SCORES>; // [qr][width]
var<workgroup> qs: array<f32, QS>;     // [QR][dh] queries, then [split][QR][dh] partial sums
var<workgroup> inv: array<f32, QR>;
var<workgroup> red: array<f32, 64>; // the softmax's partial maxima, then sums

@compute @workgroup_size(64, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    load_params(li);
    let chunks = (p.poses + p.qr - 1u) / p.qr;
    let item = wid.x + wid.y * nwg.x;
    if (item >= (p.rows / p.poses) * chunks * p.heads) { return; }
    let j = item % p.heads;
    let cand = item / p.heads / chunks;
    let pose0 = (item / p.heads % chunks) * p.qr;
    let nr = min(p.qr, p.poses - pose0);
    let base = cand * p.poses;
    let row0 = base + pose0;
    let hc = j * p.dh;
    let nl = select(0u, p.poses, p.l_on != 0u);
    let width = nl + p.s_len;
    let sbase = rowmap[row0 / p.map_div] * p.s_scene;

    for (var e = li; e < QR * p.dh; e += 64u) {
        let r = e / p.dh;
        var v = 0.0;
        if (r < nr) { v = q[p.q_off + (row0 + r) * p.q_ld + hc + e % p.dh]; }
        qs[e] = v;
    }
    workgroupBarrier();

    for (var key = li; key < width; key += 64u) {
        var acc: array<f32, QR>;
        var kb: u32;
        if (key < nl) {
            kb = p.l_k_off + (base + key) * p.l_ld + hc;
        } else {
            kb = sbase + p.s_k_off + (key - nl) * p.s_ld + hc;
        }
        for (var i = 0u; i < p.dh; i++) {
            var kv: f32;
            if (key < nl) { kv = lkv[kb + i]; } else { kv = skv[kb + i]; }
            for (var r = 0u; r < QR; r++) { acc[r] = fma(qs[r * p.dh + i], kv, acc[r]); }
        }
        for (var r = 0u; r < QR; r++) {
            if (r < nr) {
                let masked = key < nl && p.causal != 0u && key > pose0 + r;
                sc[r * width + key] = select(acc[r] * p.scale, MASKED, masked);
            }
        }
    }
    workgroupBarrier();

    // Softmax: QR rows, 64 / QR = 8 threads per row, thread l of a row over keys l, l + 8, ...
    // (all 64 threads, where one thread per row left 56 idle over ~280 keys). The 8 partial
    // maxima and sums combine in a fixed tree, so the bits depend on the row's keys only.
    let r = li / 8u;
    let l = li % 8u;
    let sr = r * width;
    var m = MASKED;
    if (r < nr) {
        for (var key = l; key < width; key += 8u) { m = max(m, sc[sr + key]); }
    }
    red[li] = m;
    workgroupBarrier();
    for (var half = 4u; half > 0u; half >>= 1u) {
        if (l < half) { red[li] = max(red[li], red[li + half]); }
        workgroupBarrier();
    }
    let mx = red[r * 8u];
    workgroupBarrier();
    var sum = 0.0;
    if (r < nr) {
        for (var key = l; key < width; key += 8u) {
            let s = sc[sr + key];
            let e = select(exp(s - mx), 0.0, s == MASKED);
            sc[sr + key] = e;
            sum += e;
        }
    }
    red[li] = sum;
    workgroupBarrier();
    for (var half = 4u; half > 0u; half >>= 1u) {
        if (l < half) { red[li] += red[li + half]; }
        workgroupBarrier();
    }
    if (l == 0u && r < nr) { inv[r] = 1.0 / red[li]; }
    workgroupBarrier();

    // Output: 64 / dh threads per dimension split the keys; each value is read once for all rows.
    let split = max(1u, 64u / p.dh);
    let part = li / p.dh;
    for (var i = li % p.dh; i < p.dh; i += 64u) {
        var acc: array<f32, QR>;
        if (part < split) {
            for (var key = part; key < width; key += split) {
                var v: f32;
                if (key < nl) {
                    v = lkv[p.l_v_off + (base + key) * p.l_ld + hc + i];
                } else {
                    v = skv[sbase + p.s_v_off + (key - nl) * p.s_ld + hc + i];
                }
                for (var r = 0u; r < QR; r++) {
                    if (r < nr) { acc[r] = fma(sc[r * width + key], v, acc[r]); }
                }
            }
        }
        if (split == 1u && part == 0u) {
            for (var r = 0u; r < nr; r++) { o[p.o_off + (row0 + r) * p.o_ld + hc + i] = acc[r] * inv[r]; }
        } else if (split > 1u && part < split) {
            for (var r = 0u; r < QR; r++) { qs[(part * QR + r) * p.dh + i] = acc[r]; }
        }
    }
    if (split > 1u) {
        workgroupBarrier();
        for (var e = li; e < nr * p.dh; e += 64u) {
            let r = e / p.dh;
            let i = e % p.dh;
            var t = 0.0;
            for (var s = 0u; s < split; s++) { t += qs[(s * QR + r) * p.dh + i]; }
            o[p.o_off + (row0 + r) * p.o_ld + hc + i] = t * inv[r];
        }
    }
}

// --- by_block: the same attention, one workgroup per (scene, head, block of 64 query rows) ---
// For calls with shared keys (stage I, stage II's cross attention): the block's rows are up to
// 64 / P candidates of one scene, one row per thread, so each shared key and value row is
// loaded once per block (FT at a time, coalesced, into workgroup memory) instead of once per
// candidate. One pass: the online softmax (running maximum m, sum l and output, rescaled per
// tile) takes the row's own candidate's local keys first, then the shared keys in order, as
// `main`'s order of keys. A row's arithmetic reads only its own row, candidate and scene, in a
// fixed order, so its bits do not depend on the batch. Host bounds: dh <= BDH, the call's rows
// a multiple of map_div (rows per scene slot).
const FT: u32 = 16u;
const BDH: u32 = 64u;
// The model's head width when the pipeline sets it (pipelines.rs), else 0 and the loops run to
// p.dh: a constant bound lets the compiler unroll the loops over dimensions and keep `qv` and
// `acc` in registers rather than local memory.
override DH: u32 = 0u;
var<workgroup> kt: array<f32, 1024>; // [FT][dh] keys of the tile
var<workgroup> vt: array<f32, 1024>; // [FT][dh] values

@compute @workgroup_size(64, 1, 1)
fn by_block(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_index) li: u32) {
    load_params(li);
    let dh = select(p.dh, DH, DH != 0u);
    let blocks = (p.map_div + 63u) / 64u;
    let item = wid.x + wid.y * nwg.x;
    if (item >= (p.rows / p.map_div) * blocks * p.heads) { return; }
    let j = item % p.heads;
    let slot = item / p.heads / blocks;
    let within = (item / p.heads % blocks) * 64u + li;
    let live = within < p.map_div;
    let row = slot * p.map_div + min(within, p.map_div - 1u);
    let hc = j * dh;
    let sbase = rowmap[slot] * p.s_scene;

    var qv: array<f32, BDH>;
    var acc: array<f32, BDH>;
    for (var i = 0u; i < dh; i++) { qv[i] = q[p.q_off + row * p.q_ld + hc + i]; }
    var m = MASKED;
    var l = 0.0;

    // Local keys: the row's candidate's P rows (under the causal mask: keys up to its pose).
    if (p.l_on != 0u) {
        let base = row / p.poses * p.poses;
        var n = p.poses;
        if (p.causal != 0u) { n = row % p.poses + 1u; }
        var s: array<f32, 64>;
        var mt = MASKED;
        for (var key = 0u; key < n; key++) {
            var t = 0.0;
            let kb = p.l_k_off + (base + key) * p.l_ld + hc;
            for (var i = 0u; i < dh; i++) { t = fma(qv[i], lkv[kb + i], t); }
            s[key] = t * p.scale;
            mt = max(mt, s[key]);
        }
        m = mt;
        for (var key = 0u; key < n; key++) {
            let e = exp(s[key] - m);
            l += e;
            let vb = p.l_v_off + (base + key) * p.l_ld + hc;
            for (var i = 0u; i < dh; i++) { acc[i] = fma(e, lkv[vb + i], acc[i]); }
        }
    }

    // Shared keys, FT rows of keys and values at a time.
    for (var k0 = 0u; k0 < p.s_len; k0 += FT) {
        let nt = min(FT, p.s_len - k0);
        workgroupBarrier();
        for (var e = li; e < nt * dh; e += 64u) {
            let at = sbase + (k0 + e / dh) * p.s_ld + hc + e % dh;
            kt[e] = skv[p.s_k_off + at];
            vt[e] = skv[p.s_v_off + at];
        }
        workgroupBarrier();
        var s: array<f32, FT>;
        var mt = m;
        for (var key = 0u; key < nt; key++) {
            var t = 0.0;
            for (var i = 0u; i < dh; i++) { t = fma(qv[i], kt[key * dh + i], t); }
            s[key] = t * p.scale;
            mt = max(mt, s[key]);
        }
        let c = exp(m - mt);
        m = mt;
        l *= c;
        for (var i = 0u; i < dh; i++) { acc[i] *= c; }
        for (var key = 0u; key < nt; key++) {
            let e = exp(s[key] - m);
            l += e;
            for (var i = 0u; i < dh; i++) { acc[i] = fma(e, vt[key * dh + i], acc[i]); }
        }
    }

    if (live) {
        let inv_l = 1.0 / l;
        for (var i = 0u; i < dh; i++) { o[p.o_off + row * p.o_ld + hc + i] = acc[i] * inv_l; }
    }
}
