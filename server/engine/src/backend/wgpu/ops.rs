//! One recorded dispatch per network operation: the parameter layouts of the WGSL kernels.

use super::pipelines::{Kernel, Recorder};
use super::pool::Set;
use super::weights::{Lin, Ln};
use super::Net;
use wgpu::Buffer;

pub const RELU: u32 = 1;
pub const ACCUMULATE: u32 = 2;
pub const SIGMOID: u32 = 4;
/// A group size no row index reaches: rows are contiguous.
const FLAT: u32 = u32::MAX;

/// A row-major operand: logical row `r` lives at row `(r / grp) gs + r % grp` from `off`.
#[derive(Clone, Copy)]
pub struct Mat<'a> {
    pub buf: &'a Buffer,
    pub off: u32,
    pub ld: u32,
    pub grp: u32,
    pub gs: u32,
}

impl<'a> Mat<'a> {
    pub fn at(buf: &'a Buffer, off: usize, ld: usize) -> Mat<'a> {
        Mat {
            buf,
            off: off as u32,
            ld: ld as u32,
            grp: FLAT,
            gs: 0,
        }
    }
    /// Groups of `grp` logical rows, `gs` physical rows apart.
    pub fn grouped(self, grp: usize, gs: usize) -> Mat<'a> {
        Mat {
            grp: grp as u32,
            gs: gs as u32,
            ..self
        }
    }
}

/// A vector added to each output row before the activation.
#[derive(Clone, Copy)]
pub enum Extra<'a> {
    None,
    /// `buf[off + ((r / div) % modulo) n + j]` (positional tables).
    Cyclic {
        buf: &'a Buffer,
        off: u32,
        div: u32,
        modulo: u32,
    },
    /// `buf[off + rowmap[r / div] n + j]` (one vector per scene).
    PerScene {
        buf: &'a Buffer,
        off: u32,
        div: u32,
    },
    /// Row `r % rows` of the positional table at float `pos` of the weights buffer, then the
    /// per-scene vector as `PerScene` (anchor init: `time_embed[p]`, then `c_t`).
    PositionalPerScene {
        pos: u32,
        rows: u32,
        buf: &'a Buffer,
        off: u32,
        div: u32,
    },
}

impl<'a> Extra<'a> {
    /// Row `r % rows` of the positional table at float `off` of `buf`.
    pub fn positional(buf: &'a Buffer, off: u32, rows: usize) -> Extra<'a> {
        Extra::Cyclic {
            buf,
            off,
            div: 1,
            modulo: rows as u32,
        }
    }
}

/// The GEMM tile for a shape: 128 x 128 (`gemm128.wgsl`) where there are enough tiles to fill
/// a GPU, else 64 x 64 (`gemm.wgsl`); both give the same bits. The threshold is a guess not yet
/// measured on a GPU: `EVADRIVE_WGPU_GEMM=64|128` forces one (for `bench-gpu.sh` A/B runs).
pub fn gemm_tile(rows: usize, n: usize) -> u32 {
    static FORCED: std::sync::OnceLock<Option<u32>> = std::sync::OnceLock::new();
    let forced = *FORCED.get_or_init(|| {
        std::env::var("EVADRIVE_WGPU_GEMM")
            .ok()
            .and_then(|v| v.parse().ok())
            .filter(|t| *t == 64 || *t == 128)
    });
    forced.unwrap_or(if rows >= 8192 && n >= 128 { 128 } else { 64 })
}

/// `c = epilogue(a W^T + b)` over `rows` rows.
#[allow(clippy::too_many_arguments)]
pub fn gemm(
    rec: &mut Recorder,
    weights: &Buffer,
    rowmap: &Buffer,
    lin: Lin,
    rows: usize,
    a: Mat<'_>,
    c: Mat<'_>,
    flags: u32,
    extra: Extra<'_>,
) {
    let tile = gemm_tile(rows, lin.n_out as usize);
    gemm_with_tile(rec, weights, rowmap, lin, rows, a, c, flags, extra, tile);
}

/// `gemm` with the tile (64 or 128) chosen by the caller.
#[allow(clippy::too_many_arguments)]
pub fn gemm_with_tile(
    rec: &mut Recorder,
    weights: &Buffer,
    rowmap: &Buffer,
    lin: Lin,
    rows: usize,
    a: Mat<'_>,
    c: Mat<'_>,
    flags: u32,
    extra: Extra<'_>,
    tile: u32,
) {
    let kernel = if tile == 128 {
        Kernel::Gemm128
    } else {
        Kernel::Gemm
    };
    let tiles_n = lin.n_out.div_ceil(tile);
    let tiles_m = (rows as u32).div_ceil(tile);
    let (mode, xb, x_off, x_div, x_mod, pos_off) = match extra {
        Extra::None => (0, weights, 0, 1, 1, 0),
        Extra::Cyclic {
            buf,
            off,
            div,
            modulo,
        } => (1, buf, off, div, modulo, 0),
        Extra::PerScene { buf, off, div } => (2, buf, off, div, 1, 0),
        Extra::PositionalPerScene {
            pos,
            rows,
            buf,
            off,
            div,
        } => (3, buf, off, div, rows, pos),
    };
    let params = vec![
        rows as u32,
        lin.n_in,
        lin.n_out,
        flags | (mode << 4),
        a.off,
        a.ld,
        a.grp,
        a.gs,
        c.off,
        c.ld,
        c.grp,
        c.gs,
        lin.w,
        lin.b,
        x_off,
        x_div,
        x_mod,
        tiles_n,
        pos_off,
        0,
    ];
    rec.dispatch(
        kernel,
        params,
        &[a.buf, weights, xb, rowmap, c.buf],
        tiles_m * tiles_n,
    );
}

/// `y[y_off..] = LN(x[x_off..])` over `rows` rows of width `d`.
#[allow(clippy::too_many_arguments)]
pub fn layer_norm(
    rec: &mut Recorder,
    weights: &Buffer,
    ln: Ln,
    rows: usize,
    d: usize,
    eps: f32,
    (x, x_off): (&Buffer, usize),
    (y, y_off): (&Buffer, usize),
) {
    let params = vec![
        rows as u32,
        d as u32,
        x_off as u32,
        y_off as u32,
        ln.g,
        ln.b,
        eps.to_bits(),
        0,
    ];
    rec.dispatch(Kernel::LayerNorm, params, &[x, weights, y], rows as u32);
}

/// Keys and values: `buf` with row stride `ld`, keys at `k_off`, values at `v_off`.
#[derive(Clone, Copy)]
pub struct Kv<'a> {
    pub buf: &'a Buffer,
    pub k_off: usize,
    pub v_off: usize,
    pub ld: usize,
}

/// Shared keys: `len` rows per scene, `scene` floats apart, scene from `rowmap[row / div]`.
#[derive(Clone, Copy)]
pub struct SharedKv<'a> {
    pub kv: Kv<'a>,
    pub len: usize,
    pub scene: usize,
    pub div: usize,
}

/// Bounds of `kernels/attention.wgsl` (`QR`, `SCORES`, `QS / QR`).
pub const ATTN_ROWS: usize = 8;
pub const ATTN_SCORES: usize = 2816;
pub const ATTN_MAX_DH: usize = 128;

pub struct AttnShape {
    pub rows: usize,
    pub poses: usize,
    pub heads: usize,
    pub dh: usize,
}

/// `o = concat_j softmax(Q_j K_j^T / sqrt(d_h)) V_j` with local (own `P` rows, optionally
/// causal) and shared keys in one softmax; `rows` is a multiple of `poses`.
#[allow(clippy::too_many_arguments)]
pub fn attention(
    rec: &mut Recorder,
    rowmap: &Buffer,
    s: &AttnShape,
    q: Mat<'_>,
    local: Option<(Kv<'_>, bool)>,
    shared: Option<SharedKv<'_>>,
    o: Mat<'_>,
) {
    let (l_on, lk, causal) = match local {
        Some((kv, c)) => (1, kv, c as u32),
        None => (
            0,
            Kv {
                buf: q.buf,
                k_off: 0,
                v_off: 0,
                ld: 0,
            },
            0,
        ),
    };
    let (sk, len, scene, div) = match shared {
        Some(s) => (s.kv, s.len, s.scene, s.div),
        None => (lk, 0, 0, 1),
    };
    // Query rows per workgroup: their scores must fit the kernel's workgroup memory.
    let width = l_on as usize * s.poses + len;
    let qr = s.poses.min(ATTN_ROWS).min(ATTN_SCORES / width.max(1));
    assert!(
        qr >= 1 && s.dh <= ATTN_MAX_DH,
        "attention shape beyond the kernel's bounds"
    );
    let params = vec![
        s.rows as u32,
        s.poses as u32,
        s.heads as u32,
        s.dh as u32,
        q.off,
        q.ld,
        o.off,
        o.ld,
        l_on,
        lk.k_off as u32,
        lk.v_off as u32,
        lk.ld as u32,
        causal,
        len as u32,
        sk.k_off as u32,
        sk.v_off as u32,
        sk.ld as u32,
        scene as u32,
        div as u32,
        (1.0 / (s.dh as f32).sqrt()).to_bits(),
        qr as u32,
        0,
        0,
        0,
    ];
    let groups = (s.rows / s.poses) * s.poses.div_ceil(qr) * s.heads;
    rec.dispatch(
        Kernel::Attention,
        params,
        &[q.buf, lk.buf, sk.buf, rowmap, o.buf],
        groups as u32,
    );
}

/// An element-wise kernel over `n` outputs: `y[y_off + i] = f(a[a_off + ..], b[b_off + ..])`.
#[allow(clippy::too_many_arguments)]
pub fn pointwise(
    rec: &mut Recorder,
    kernel: Kernel,
    n: usize,
    (a, a_off): (&Buffer, usize),
    (b, b_off): (&Buffer, usize),
    (y, y_off): (&Buffer, usize),
    ints: [u32; 2],
    f0: [f32; 4],
    f1: [f32; 4],
) {
    let mut params = vec![
        n as u32,
        a_off as u32,
        b_off as u32,
        y_off as u32,
        ints[0],
        ints[1],
        0,
        0,
    ];
    params.extend(f0.iter().chain(&f1).map(|v| v.to_bits()));
    rec.dispatch(kernel, params, &[a, b, y], (n as u32).div_ceil(256));
}

// Shorthands for the stages (anchor_init, scene, stage1, stage2, critic): the network's weights
// buffer, the set's row map and the model's width and eps, which every call there repeats.

/// `gemm` on `net`'s weights with no extra vector.
#[allow(clippy::too_many_arguments)]
pub fn linear(
    rec: &mut Recorder,
    net: &Net,
    set: &Set,
    lin: Lin,
    rows: usize,
    a: Mat<'_>,
    c: Mat<'_>,
    flags: u32,
) {
    gemm(
        rec,
        &net.w.buf,
        &set.rowmap,
        lin,
        rows,
        a,
        c,
        flags,
        Extra::None,
    );
}

/// `y = norm(x)` over `rows` rows of the model width (both buffers from offset 0).
pub fn norm(rec: &mut Recorder, net: &Net, ln: Ln, rows: usize, x: &Buffer, y: &Buffer) {
    let d = &net.dims;
    layer_norm(rec, &net.w.buf, ln, rows, d.d, d.eps, (x, 0), (y, 0));
}

/// `c = last(l1(relu(l0(a))))` through `hidden`: the two-layer MLPs (FFN, output head);
/// `last` is the second layer's epilogue.
#[allow(clippy::too_many_arguments)]
pub fn mlp2(
    rec: &mut Recorder,
    net: &Net,
    set: &Set,
    (l0, l1): (Lin, Lin),
    rows: usize,
    a: Mat<'_>,
    hidden: Mat<'_>,
    c: Mat<'_>,
    last: u32,
) {
    linear(rec, net, set, l0, rows, a, hidden, RELU);
    linear(rec, net, set, l1, rows, hidden, c, last);
}

/// A pose transform (`Kernel::NormPose` or `Kernel::Decode`) of `n` floats under the model's
/// pose offset and scale.
pub fn pose_map(
    rec: &mut Recorder,
    net: &Net,
    kernel: Kernel,
    n: usize,
    src: &Buffer,
    dst: &Buffer,
) {
    let d = &net.dims;
    pointwise(
        rec,
        kernel,
        n,
        (src, 0),
        (src, 0),
        (dst, 0),
        [0, 0],
        d.pose_offset,
        d.pose_scale,
    );
}

/// The scene keys and values a candidate attends to: per scene `len` rows of `[k; v]` (width
/// 2d) in `set.skv` from float `off`, shared by the scene's N P query rows.
pub fn scene_kv<'a>(net: &Net, set: &'a Set, off: usize, len: usize) -> SharedKv<'a> {
    let d = &net.dims;
    SharedKv {
        kv: Kv {
            buf: &set.skv,
            k_off: off,
            v_off: off + d.d,
            ld: 2 * d.d,
        },
        len,
        scene: len * 2 * d.d,
        div: d.n * d.p,
    }
}
