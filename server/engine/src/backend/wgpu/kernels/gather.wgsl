// The gather critic's reads (models/README.md §5b): for each candidate pose row r (metric
// T_pred[r] = (x, y, h)) and point q, the bilinear read of every raster channel at
// (x + cos h u_q - sin h v_q, y + sin h u_q + cos h v_q), taps (0,0), (0,1), (1,0), (1,1) in
// that order, a tap outside the raster reading 0. The raster is read straight from the scene's
// image features: raster[ch, i, j] = F[(i / ph) (W / pw) + j / pw, f0 + (ch ph + i % ph) pw + j % pw].
// Row r of `rows` gets g[r, q C + ch] at columns 0..Q C, then norm(T_pred[r]) (3 columns), then
// zeros up to its width `ld`; `norms` gets norm(T_pred[r]) ([rows, 3]: a candidate's 3 P inputs
// of gather.traj). One invocation per (row, point); the point-0 invocation writes the norm.

struct Params {
    n: u32, q: u32, c: u32, h: u32,
    w: u32, ph: u32, pw: u32, f0: u32,
    df: u32, ld: u32, t_off: u32, map_div: u32,
    pts_off: u32, img_len: u32, _p0: u32, _p1: u32,
    // (x0, y0, cell, 0), the pose offset, the pose scale.
    grid: vec4<f32>, off: vec4<f32>, scale: vec4<f32>,
}

// Binding 0 (`pu`), `p` and `load_params`: prelude.wgsl, prepended by pipelines.rs.
@group(0) @binding(1) var<storage, read> traj: array<f32>;
@group(0) @binding(2) var<storage, read> image: array<f32>;
@group(0) @binding(3) var<storage, read> wts: array<f32>;
@group(0) @binding(4) var<storage, read> rowmap: array<u32>;
@group(0) @binding(5) var<storage, read_write> rows: array<f32>;
@group(0) @binding(6) var<storage, read_write> norms: array<f32>;

// A raster coordinate held where its floor converts exactly (the host's `gather::coordinate`):
// below -1 or at least `size` it reads only zeros either way.
fn coordinate(v: f32, origin: f32, cell: f32, size: u32) -> f32 {
    return clamp((v - origin) / cell - 0.5, -2.0, f32(size) + 1.0);
}

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    load_params(li);
    let i = gid.x + gid.y * nwg.x * 256u;
    if (i >= p.n) { return; }
    let r = i / p.q;
    let q = i % p.q;
    let t = p.t_off + r * 3u;
    let x = traj[t];
    let y = traj[t + 1u];
    let hd = traj[t + 2u];
    let base = r * p.ld;
    if (q == 0u) {
        for (var c = 0u; c < 3u; c++) {
            let v = 2.0 * (traj[t + c] + p.off[c]) / p.scale[c] - 1.0;
            rows[base + p.q * p.c + c] = v;
            norms[r * 3u + c] = v;
        }
        for (var k = p.q * p.c + 3u; k < p.ld; k++) { rows[base + k] = 0.0; }
    }
    let u = wts[p.pts_off + 2u * q];
    let v = wts[p.pts_off + 2u * q + 1u];
    let s = sin(hd);
    let co = cos(hd);
    let px = x + co * u - s * v;
    let py = y + s * u + co * v;
    let a = coordinate(px, p.grid.x, p.grid.z, p.h);
    let b = coordinate(py, p.grid.y, p.grid.z, p.w);
    let ia = floor(a);
    let jb = floor(b);
    let fa = a - ia;
    let fb = b - jb;
    let i0 = i32(ia);
    let j0 = i32(jb);
    let img = rowmap[r / p.map_div] * p.img_len;
    let tiles_w = p.w / p.pw;
    for (var ch = 0u; ch < p.c; ch++) {
        var acc = 0.0;
        for (var di = 0; di < 2; di++) {
            let wi = select(1.0 - fa, fa, di == 1);
            for (var dj = 0; dj < 2; dj++) {
                let wj = select(1.0 - fb, fb, dj == 1);
                let ii = i0 + di;
                let jj = j0 + dj;
                if (ii < 0 || ii >= i32(p.h) || jj < 0 || jj >= i32(p.w)) { continue; }
                let iu = u32(ii);
                let ju = u32(jj);
                let token = (iu / p.ph) * tiles_w + ju / p.pw;
                let f = p.f0 + (ch * p.ph + iu % p.ph) * p.pw + ju % p.pw;
                acc += image[img + token * p.df + f] * (wi * wj);
            }
        }
        rows[base + q * p.c + ch] = acc;
    }
}
