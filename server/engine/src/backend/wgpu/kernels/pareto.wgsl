// The Pareto step of round t (models/README.md §6), one workgroup per
// scene: non-dominated ranks (Deb's fronts, peeled level by level), the front, pymoo's crowding
// distance behind its duplicate filter, Gumbel-max guidance (elitist: plus wbar . r / tau_w),
// the elites (elitist: the front's best w . r first), the next round's anchors, and in the
// scene's last round the preference-weighted final pick. Scenes past their own K are left alone.
// The elitist splice of round t's elites into round t+1 is splice.wgsl's.

struct Params {
    n: u32, poses: u32, round: u32, k_max: u32,
    // inf_bits: +inf from the host (a WGSL constant cannot be infinite).
    // jobs: scenes this round; stride: scenes per round in `pout` (the chunk's).
    jobs: u32, tau: f32, inf_bits: u32, stride: u32,
    // n_elite: E (0 in the paper loop); elitist: 1 for the elitist loop; tau_w: tau_preference.
    // anchors_off: where the next anchors go in `anchors` (round t + 1's first float).
    n_elite: u32, elitist: u32, tau_w: f32, anchors_off: u32,
    // r_off, c_off: the round's first float of `rewards` and `cand` (its rows of the histories,
    // where the critic and the output head wrote them).
    r_off: u32, c_off: u32, _p0: u32, _p1: u32,
}

// Binding 0 (`pu`), `p` and `load_params`: prelude.wgsl, prepended by pipelines.rs.
@group(0) @binding(1) var<storage, read> rewards: array<f32>;
@group(0) @binding(2) var<storage, read> cand: array<f32>;
// G(t, m, n) per scene from info[GUMBEL]: [K - 1][M][N], rounded once from float64.
@group(0) @binding(3) var<storage, read> gumbel: array<f32>;
// Per scene (INFO words): K, M, the five preference weights w, then the five of wbar (f32 bits).
@group(0) @binding(4) var<storage, read> info: array<u32>;
@group(0) @binding(5) var<storage, read_write> anchors: array<f32>;
// Per (round, scene): ranks [N], crowding bits [N] (0 off the front), guidance [N], final,
// E' (0 in the paper loop and the last round), elites [N] (the first E' used).
@group(0) @binding(6) var<storage, read_write> pout: array<u32>;

const MAX_N: u32 = 256u;
const O: u32 = 5u;
const INFO: u32 = 16u;
const W: u32 = 2u;    // w in info
const WBAR: u32 = 7u; // wbar in info
const GUMBEL: u32 = 12u; // the scene's first Gumbel draw in `gumbel`

var<workgroup> r: array<f32, 1280>; // MAX_N * O
var<workgroup> rank: array<u32, MAX_N>;
var<workgroup> flag: array<u32, MAX_N>;
var<workgroup> dup: array<u32, MAX_N>;
var<workgroup> sv: array<f32, MAX_N>;
var<workgroup> crowd: array<f32, MAX_N>;
var<workgroup> guide: array<u32, MAX_N>;
var<workgroup> elite: array<u32, MAX_N>;
var<workgroup> score_w: array<f32, MAX_N>;    // w . r (elites, final pick)
var<workgroup> score_bar: array<f32, MAX_N>;  // wbar . r (elitist guidance)
var<workgroup> shared_count: u32;
var<workgroup> shared_k: u32;
var<workgroup> shared_m: u32;

fn dominates(a: u32, b: u32) -> bool {
    var better = false;
    for (var k = 0u; k < O; k++) {
        let x = r[a * O + k];
        let y = r[b * O + k];
        if (x < y) { return false; }
        better = better || x > y;
    }
    return better;
}

fn same(a: u32, b: u32) -> bool {
    for (var k = 0u; k < O; k++) {
        if (r[a * O + k] != r[b * O + k]) { return false; }
    }
    return true;
}

fn on_front(n: u32) -> bool {
    return rank[n] == 1u;
}

// v . r_a summed left to right, v the five weights at info[at..].
fn weighted(a: u32, at: u32) -> f32 {
    var s = 0.0;
    for (var k = 0u; k < O; k++) { s += bitcast<f32>(info[at + k]) * r[a * O + k]; }
    return s;
}

@compute @workgroup_size(64, 1, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    load_params(li);
    let j = wid.x + wid.y * nwg.x;
    if (j >= p.jobs) { return; }
    let inf = bitcast<f32>(p.inf_bits);
    if (li == 0u) {
        shared_k = info[j * INFO];
        shared_m = info[j * INFO + 1u];
    }
    let k_scene = workgroupUniformLoad(&shared_k);
    let m_scene = workgroupUniformLoad(&shared_m);
    if (p.round >= k_scene) { return; }
    let n = p.n;
    let out = (p.round * p.stride + j) * (4u * n + 2u);

    for (var i = li; i < n * O; i += 64u) { r[i] = rewards[p.r_off + j * n * O + i]; }
    for (var i = li; i < n; i += 64u) { rank[i] = 0u; }
    workgroupBarrier();

    // Level by level: the unranked points no unranked point dominates.
    for (var level = 1u; level <= n; level++) {
        for (var a = li; a < n; a += 64u) {
            var free = rank[a] == 0u;
            if (free) {
                for (var b = 0u; b < n; b++) {
                    if (rank[b] == 0u && dominates(b, a)) { free = false; break; }
                }
            }
            flag[a] = u32(free);
        }
        workgroupBarrier();
        for (var a = li; a < n; a += 64u) {
            if (flag[a] != 0u) { rank[a] = level; }
        }
        workgroupBarrier();
        if (li == 0u) {
            var left = 0u;
            for (var a = 0u; a < n; a++) { left += u32(rank[a] == 0u); }
            shared_count = left;
        }
        if (workgroupUniformLoad(&shared_count) == 0u) { break; }
    }

    // Front size and duplicates (a later copy of an earlier front member).
    if (li == 0u) {
        var size = 0u;
        for (var a = 0u; a < n; a++) { size += u32(on_front(a)); }
        shared_count = size;
    }
    let front_size = workgroupUniformLoad(&shared_count);
    for (var a = li; a < n; a += 64u) {
        var d = 0u;
        if (on_front(a)) {
            for (var b = 0u; b < a; b++) {
                if (on_front(b) && same(a, b)) { d = 1u; break; }
            }
        }
        dup[a] = d;
        crowd[a] = select(0.0, inf, front_size <= 2u);
    }
    workgroupBarrier();
    if (li == 0u) {
        var u = 0u;
        for (var a = 0u; a < n; a++) { u += u32(on_front(a) && dup[a] == 0u); }
        shared_count = u;
    }
    let uniq = workgroupUniformLoad(&shared_count);
    if (front_size > 2u) {
        for (var k = 0u; k < O; k++) {
            // Stable sort positions of the unique front members on objective k.
            for (var a = li; a < n; a += 64u) {
                if (on_front(a) && dup[a] == 0u) {
                    let v = r[a * O + k];
                    var pos = 0u;
                    for (var b = 0u; b < n; b++) {
                        if (on_front(b) && dup[b] == 0u) {
                            let w = r[b * O + k];
                            pos += u32(w < v || (w == v && b < a));
                        }
                    }
                    flag[a] = pos;
                    sv[pos] = v;
                }
            }
            workgroupBarrier();
            let range = sv[uniq - 1u] - sv[0];
            if (range != 0.0) {
                for (var a = li; a < n; a += 64u) {
                    if (on_front(a) && dup[a] == 0u) {
                        let s = flag[a];
                        var last = inf;
                        var next = inf;
                        if (s > 0u) { last = (sv[s] - sv[s - 1u]) / range; }
                        if (s + 1u < uniq) { next = (sv[s + 1u] - sv[s]) / range; }
                        crowd[a] = crowd[a] + (last + next);
                    }
                }
            }
            workgroupBarrier();
        }
        for (var a = li; a < n; a += 64u) {
            if (on_front(a) && dup[a] == 0u) { crowd[a] = crowd[a] / f32(O); }
        }
        workgroupBarrier();
    }

    for (var a = li; a < n; a += 64u) {
        pout[out + a] = rank[a];
        pout[out + n + a] = select(0u, bitcast<u32>(crowd[a]), on_front(a));
    }

    for (var a = li; a < n; a += 64u) {
        score_w[a] = weighted(a, j * INFO + W);
        score_bar[a] = weighted(a, j * INFO + WBAR);
    }
    workgroupBarrier();

    // Guidance, elites and the next anchors (not in the scene's last round).
    if (p.round + 1u < k_scene) {
        // This scene's draws start at info word 12: [K - 1][M][N], only those used.
        let gb = info[j * INFO + GUMBEL] + p.round * m_scene * n;
        for (var m = li; m < m_scene; m += 64u) {
            var best = -inf;
            var arg = n;
            for (var a = 0u; a < n; a++) {
                if (on_front(a)) {
                    var l = min(max(crowd[a], 0.0), 1.0) / p.tau;
                    if (p.elitist != 0u) { l = l + score_bar[a] / p.tau_w; }
                    let v = l + gumbel[gb + m * n + a];
                    // The first member starts the search, so a NaN score cannot leave it unset.
                    if (arg == n || v > best) { best = v; arg = a; }
                }
            }
            guide[m] = arg;
            pout[out + 2u * n + m] = arg;
        }
        // Elites: a member's place in descending w . r, ties by ascending index.
        let n_el = select(0u, min(p.n_elite, front_size), p.elitist != 0u);
        for (var a = li; a < n; a += 64u) {
            if (on_front(a)) {
                let s = score_w[a];
                var pos = 0u;
                for (var b = 0u; b < n; b++) {
                    if (on_front(b)) {
                        let x = score_w[b];
                        pos += u32(x > s || (x == s && b < a));
                    }
                }
                if (pos < n_el) {
                    elite[pos] = a;
                    pout[out + 3u * n + 2u + pos] = a;
                }
            }
        }
        if (li == 0u) { pout[out + 3u * n + 1u] = n_el; }
        workgroupBarrier();
        let len = p.poses * 3u;
        for (var e = li; e < n * len; e += 64u) {
            let slot = e / len;
            var c = 0u;
            if (slot < n_el) {
                c = elite[slot];
            } else {
                c = guide[(slot - n_el) % m_scene];
            }
            anchors[p.anchors_off + j * n * len + e] = cand[p.c_off + (j * n + c) * len + e % len];
        }
    } else if (li == 0u) {
        pout[out + 3u * n + 1u] = 0u;
        var best = -inf;
        var arg = n;
        for (var a = 0u; a < n; a++) {
            if (on_front(a)) {
                let s = score_w[a];
                if (arg == n || s > best) { best = s; arg = a; }
            }
        }
        pout[out + 3u * n] = arg;
    }
}
