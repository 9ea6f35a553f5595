//! The gather critic's reads (models/README.md §5b), shared by the backends on the host: the
//! raster the image tokens carry, and the bilinear reads around one pose, in float32.

use crate::manifest::Gather;

/// The reads' constants in float32 (origin, cell, points: the declaration's values rounded
/// once, as the wgpu kernel receives them), so both backends read the same numbers.
#[derive(Debug, Clone)]
pub struct GatherConsts {
    pub channels: usize,
    pub rows: usize,
    pub cols: usize,
    pub origin: [f32; 2],
    pub cell: f32,
    /// `[u_q, v_q]`.
    pub points: Vec<[f32; 2]>,
}

impl GatherConsts {
    pub fn new(g: &Gather) -> GatherConsts {
        GatherConsts {
            channels: g.channels,
            rows: g.rows,
            cols: g.cols,
            origin: g.origin.map(|v| v as f32),
            cell: g.cell as f32,
            points: g.points.iter().map(|p| p.map(|v| v as f32)).collect(),
        }
    }

    /// `Q C`.
    pub fn width(&self) -> usize {
        self.points.len() * self.channels
    }
}

/// `raster [C, H, W]` of one scene's `image_features [L, D_f]`:
/// `raster[ch, i, j] = F[(i div ph)(W/pw) + j div pw, f0 + (ch ph + i mod ph) pw + j mod pw]`.
pub fn raster(g: &Gather, d_image: usize, image_features: &[f32]) -> Vec<f32> {
    let (c, h, w) = (g.channels, g.rows, g.cols);
    let [ph, pw] = g.patch;
    let mut out = Vec::with_capacity(c * h * w);
    for ch in 0..c {
        for i in 0..h {
            for j in 0..w {
                let token = (i / ph) * (w / pw) + j / pw;
                let f = g.feature_offset + (ch * ph + i % ph) * pw + j % pw;
                out.push(image_features[token * d_image + f]);
            }
        }
    }
    out
}

/// A raster coordinate `(p - origin) / c - 0.5`, held where its floor converts exactly: a
/// coordinate below -1 or at least `size` reads only zeros either way.
pub fn coordinate(p: f32, origin: f32, cell: f32, size: usize) -> f32 {
    ((p - origin) / cell - 0.5).clamp(-2.0, size as f32 + 1.0)
}

/// The reads `g [Q C]` (`k = q C + ch`) around metric pose `(x, y, h)` of `raster [C, H, W]`:
/// point `q` at `(x + cos h u - sin h v, y + sin h u + cos h v)`, bilinear over the taps
/// (0,0), (0,1), (1,0), (1,1) in that order, a tap outside the raster reading 0.
pub fn reads(k: &GatherConsts, raster: &[f32], pose: &[f32], out: &mut [f32]) {
    let (x, y, hd) = (pose[0], pose[1], pose[2]);
    let (sin, cos) = (hd.sin(), hd.cos());
    let (c, h, w) = (k.channels, k.rows, k.cols);
    for (q, &[u, v]) in k.points.iter().enumerate() {
        let px = x + cos * u - sin * v;
        let py = y + sin * u + cos * v;
        let a = coordinate(px, k.origin[0], k.cell, h);
        let b = coordinate(py, k.origin[1], k.cell, w);
        let (i0, j0) = (a.floor(), b.floor());
        let (fa, fb) = (a - i0, b - j0);
        let g = &mut out[q * c..(q + 1) * c];
        g.fill(0.0);
        for (di, wi) in [(0i64, 1.0 - fa), (1, fa)] {
            for (dj, wj) in [(0i64, 1.0 - fb), (1, fb)] {
                let (i, j) = (i0 as i64 + di, j0 as i64 + dj);
                if i < 0 || i >= h as i64 || j < 0 || j >= w as i64 {
                    continue;
                }
                let wt = wi * wj;
                let cell = i as usize * w + j as usize;
                for (ch, gv) in g.iter_mut().enumerate() {
                    *gv += raster[ch * h * w + cell] * wt;
                }
            }
        }
    }
}
