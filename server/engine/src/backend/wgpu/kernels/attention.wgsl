// Fused multi-head attention, one workgroup per (query row, head): scores against the
// candidate's own P rows ("local", optionally with the rectangular causal mask) and against the
// scene's shared rows (history + image, or image) live in workgroup memory; softmax and the
// weighted sum of values follow without leaving it. Masked keys get weight exactly 0.

struct Params {
    rows: u32, poses: u32, heads: u32, dh: u32,
    q_off: u32, q_ld: u32, o_off: u32, o_ld: u32,
    l_on: u32, l_k_off: u32, l_v_off: u32, l_ld: u32,
    causal: u32, s_len: u32, s_k_off: u32, s_v_off: u32,
    s_ld: u32, s_scene: u32, map_div: u32, scale: f32,
}

// Parameters are read through workgroup memory: lavapipe specialises (recompiles) a shader
// on uniform values that steer control flow, which costs ~65 ms a dispatch.
@group(0) @binding(0) var<uniform> pu: Params;
var<workgroup> p_wg: Params;
var<private> p: Params;

fn load_params(li: u32) {
    if (li == 0u) { p_wg = pu; }
    p = workgroupUniformLoad(&p_wg);
}
@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(2) var<storage, read> lkv: array<f32>;
@group(0) @binding(3) var<storage, read> skv: array<f32>;
@group(0) @binding(4) var<storage, read> rowmap: array<u32>;
@group(0) @binding(5) var<storage, read_write> o: array<f32>;

const MAX_KEYS: u32 = 1024u;
const MAX_DH: u32 = 256u;
const MASKED: f32 = -3.4e38;
var<workgroup> sc: array<f32, MAX_KEYS>;
var<workgroup> qs: array<f32, MAX_DH>;
var<workgroup> red: array<f32, 64>;

@compute @workgroup_size(64, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    load_params(li);
    let item = wid.x + wid.y * nwg.x;
    if (item >= p.rows * p.heads) { return; }
    let row = item / p.heads;
    let j = item % p.heads;
    let pose = row % p.poses;
    let base = row - pose;
    let hc = j * p.dh;
    let nl = select(0u, p.poses, p.l_on != 0u);
    let width = nl + p.s_len;
    let sbase = rowmap[row / p.map_div] * p.s_scene;
    for (var i = li; i < p.dh; i += 64u) { qs[i] = q[p.q_off + row * p.q_ld + hc + i]; }
    workgroupBarrier();

    var mx = -3.0e38;
    for (var key = li; key < width; key += 64u) {
        var s = MASKED;
        var kb: u32;
        var live = true;
        if (key < nl) {
            kb = p.l_k_off + (base + key) * p.l_ld + hc;
            live = p.causal == 0u || key <= pose;
            if (live) {
                var acc = 0.0;
                for (var i = 0u; i < p.dh; i++) { acc = fma(qs[i], lkv[kb + i], acc); }
                s = acc * p.scale;
            }
        } else {
            kb = sbase + p.s_k_off + (key - nl) * p.s_ld + hc;
            var acc = 0.0;
            for (var i = 0u; i < p.dh; i++) { acc = fma(qs[i], skv[kb + i], acc); }
            s = acc * p.scale;
        }
        if (live) { mx = max(mx, s); }
        sc[key] = select(MASKED, s, live);
    }
    red[li] = mx;
    workgroupBarrier();
    for (var s = 32u; s > 0u; s >>= 1u) {
        if (li < s) { red[li] = max(red[li], red[li + s]); }
        workgroupBarrier();
    }
    let m = red[0];
    workgroupBarrier();
    var sum = 0.0;
    for (var key = li; key < width; key += 64u) {
        let e = select(exp(sc[key] - m), 0.0, sc[key] == MASKED);
        sc[key] = e;
        sum += e;
    }
    red[li] = sum;
    workgroupBarrier();
    for (var s = 32u; s > 0u; s >>= 1u) {
        if (li < s) { red[li] += red[li + s]; }
        workgroupBarrier();
    }
    let inv = 1.0 / red[0];
    workgroupBarrier();

    // Output: 64 / dh threads per dimension split the keys, partial sums combined in order.
    let split = max(1u, 64u / p.dh);
    let part = li / p.dh;
    for (var i = li % p.dh; i < p.dh; i += 64u) {
        var acc = 0.0;
        if (part < split) {
            for (var key = part; key < width; key += split) {
                let wgt = sc[key];
                if (wgt != 0.0) {
                    var v: f32;
                    if (key < nl) {
                        v = lkv[p.l_v_off + (base + key) * p.l_ld + hc + i];
                    } else {
                        v = skv[sbase + p.s_v_off + (key - nl) * p.s_ld + hc + i];
                    }
                    acc = fma(wgt, v, acc);
                }
            }
        }
        // Threads past split * dh (when dh does not divide 64) hold nothing.
        if (split == 1u && part == 0u) {
            o[p.o_off + row * p.o_ld + hc + i] = acc * inv;
        } else if (split > 1u) {
            red[li] = acc;
        }
    }
    if (split > 1u) {
        workgroupBarrier();
        if (li < p.dh) {
            var t = 0.0;
            for (var s = 0u; s < split; s++) { t += red[s * p.dh + li]; }
            o[p.o_off + row * p.o_ld + hc + li] = t * inv;
        }
    }
}
