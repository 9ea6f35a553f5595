//! The GEMM dispatch (`kernels/gemm_common.wgsl`, tiles in `gemm.wgsl` and `gemm128.wgsl`):
//! its operands, the epilogue flags, what the prologue does to A, and the tile choice.

use super::super::kernel_params::{GemmParams, KernelParams, SPLIT_K};
use super::super::pipelines::{Kernel, OpRecorder};
use super::super::weights::{Lin, Ln};
use wgpu::Buffer;

pub const RELU: u32 = 1;
pub const ACCUMULATE: u32 = 2;
pub const SIGMOID: u32 = 4;
// The other flags of `kernels/gemm_common.wgsl`, set from `Extra` and `Prologue`.
const RESID: u32 = 8;
const POSW: u32 = 64;
const LN: u32 = 128;
const WT: u32 = 256;
const DECODE: u32 = 2048;
const POOL: u32 = 4096;
const EMBED3: u32 = 8192;
const ZOUT: u32 = 16384;
const WRAW: u32 = 32768;
const A4: u32 = 65536;
const B4: u32 = 131072;

/// `(k per slice, slices)` of a split product over `k`: `SPLIT_K` or fewer slices, each a
/// multiple of both tiles' K step (16), so the tiles stay bit-identical. The count is fixed
/// per process, never per batch (batch invariance); `EVADRIVE_WGPU_SPLIT_K=1..4` sets it for
/// `bench-gpu.sh`'s A/B runs (1: unsplit, other bits).
pub fn split_k(k: u32) -> (u32, u32) {
    static WANT: std::sync::OnceLock<u32> = std::sync::OnceLock::new();
    let want = *WANT.get_or_init(|| {
        std::env::var("EVADRIVE_WGPU_SPLIT_K")
            .ok()
            .and_then(|v| v.parse().ok())
            .filter(|s| (1..=SPLIT_K).contains(s))
            .unwrap_or(SPLIT_K)
    });
    let per = k.div_ceil(want).next_multiple_of(16);
    (per, k.div_ceil(per))
}

/// The stage-I pose head's epilogue (`ZOUT` in `kernels/gemm_common.wgsl`): from the head's
/// outputs `Y1` (N = 3, one column tile) and its normalised input `A_AR`, stage II's
/// `Z = A_AR + pose_embed(c_a Y1 + c_s eps) + pose_const[p]` into `z`.
#[derive(Clone, Copy)]
pub struct ZOut<'a> {
    pub embed: Lin,
    /// The `[P, d]` table at this float of the weights buffer.
    pub pos: u32,
    pub poses: u32,
    /// The noise at float `eps_off` of `eps`, `[rows, 3]`.
    pub eps: &'a Buffer,
    pub eps_off: u32,
    pub c_a: f32,
    pub c_s: f32,
    pub z: Mat<'a>,
}
/// A group size no row index reaches: rows are contiguous.
const FLAT: u32 = u32::MAX;

/// A row-major operand: logical row `r` lives at row `(r / grp) gs + r % grp` from `off`.
/// A split-K product (`nz > 1` slices, `zs` floats apart) is the sum of its slices: as C, a
/// GEMM writes one slice per workgroup; as A, the prologue adds them.
#[derive(Clone, Copy)]
pub struct Mat<'a> {
    pub buf: &'a Buffer,
    pub off: u32,
    pub ld: u32,
    pub grp: u32,
    pub gs: u32,
    pub nz: u32,
    pub zs: u32,
}

impl<'a> Mat<'a> {
    pub fn at(buf: &'a Buffer, off: usize, ld: usize) -> Mat<'a> {
        Mat {
            buf,
            off: off as u32,
            ld: ld as u32,
            grp: FLAT,
            gs: 0,
            nz: 1,
            zs: 0,
        }
    }
    /// `nz` split-K slices, `zs` floats apart.
    pub fn slices(self, nz: u32, zs: usize) -> Mat<'a> {
        Mat {
            nz,
            zs: zs as u32,
            ..self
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
    /// `buf[off + r n + j]` added after the sum (a residual from another buffer than `c`,
    /// which `ACCUMULATE` would read).
    Resid {
        buf: &'a Buffer,
        off: u32,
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

/// What the GEMM does to A as it loads it (`kernels/gemm_common.wgsl`), besides reading it.
#[derive(Clone, Copy, Default)]
pub struct Prologue<'a> {
    /// Layer norm of each A row (width `k`), with eps.
    pub ln: Option<(Ln, f32)>,
    /// Layer norm only for the output columns before this (0: all), a multiple of the tile
    /// width: one product of normalised and raw A (stacked weights).
    pub ln_cols: u32,
    /// The normalised A also written here (by the first column tile's workgroups).
    pub write: Option<Mat<'a>>,
    /// The raw A (a split-K product's sum) written here, as `write` (not with it).
    pub write_raw: Option<Mat<'a>>,
    /// Each A row the max over `pool` consecutive rows of `a` (the critic's max-pool).
    pub pool: Option<usize>,
    /// Pose offset and scale for `embed3`'s normalisation of A's 3 columns.
    pub norm_pose: Option<([f32; 4], [f32; 4])>,
    /// `A = relu(norm_pose(a) fold + b + buf[off + rowmap[r / x_div] k + kk])` (anchor init's
    /// first layer from the 3 pose columns, the per-scene vectors in the epilogue's extra
    /// buffer), with `norm_pose`'s offset and scale.
    pub embed3: Option<(Lin, &'a Buffer, u32)>,
    /// After the stores, stage II's `Z` from the outputs (see `ZOut`).
    pub zout: Option<ZOut<'a>>,
    /// The epilogue's decode of `[x, y, heading]` columns under (offset, scale).
    pub decode: Option<([f32; 4], [f32; 4])>,
}

/// The GEMM tile for a shape (its width; all three give the same bits): 8 (`gemm_small.wgsl`,
/// 128 x 8) for outputs at most 8 wide, 128 x 128 (`gemm128.wgsl`) where there are enough tiles
/// to fill a GPU, else 64 x 64 (`gemm.wgsl`). The threshold is a guess not yet measured on a
/// GPU: `EVADRIVE_WGPU_GEMM=8|64|128` forces one (for `bench-gpu.sh` A/B runs).
pub fn gemm_tile(rows: usize, n: usize) -> u32 {
    static FORCED: std::sync::OnceLock<Option<u32>> = std::sync::OnceLock::new();
    let set = FORCE_TILE.load(std::sync::atomic::Ordering::Relaxed);
    if set != 0 {
        return set;
    }
    let forced = *FORCED.get_or_init(|| {
        std::env::var("EVADRIVE_WGPU_GEMM")
            .ok()
            .and_then(|v| v.parse().ok())
            .filter(|t| matches!(t, 8 | 64 | 128))
    });
    forced.unwrap_or(if n <= 8 {
        8
    } else if rows >= 8192 && n >= 128 {
        128
    } else {
        64
    })
}

static FORCE_TILE: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);

static SCALAR_LOADS: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Every GEMM recorded from now on (in this process) with scalar A and B loads (`true`) or
/// with vec4 loads where aligned (`false`, the default): the end-to-end check that the loads
/// change no bit (`tests/wgpu_tiles.rs`). `EVADRIVE_WGPU_SCALAR_LOADS=1` sets it for a whole
/// run (`bench-gpu.sh`'s A/B).
pub fn force_scalar_loads(on: bool) {
    SCALAR_LOADS.store(on, std::sync::atomic::Ordering::Relaxed);
}

fn scalar_loads() -> bool {
    static ENV: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    SCALAR_LOADS.load(std::sync::atomic::Ordering::Relaxed)
        || *ENV.get_or_init(|| std::env::var("EVADRIVE_WGPU_SCALAR_LOADS").as_deref() == Ok("1"))
}

/// Every GEMM recorded from now on (in this process) with the 8-, 64- or 128-wide tile kernel,
/// or (`None`) as `gemm_tile` chooses: the end-to-end check that the tiles give the same bits
/// (`tests/wgpu_tiles.rs`). Recordings already cached keep their tiles.
pub fn force_gemm_tile(tile: Option<u32>) {
    let t = tile.unwrap_or(0);
    assert!(matches!(t, 0 | 8 | 64 | 128), "tile 8, 64 or 128");
    FORCE_TILE.store(t, std::sync::atomic::Ordering::Relaxed);
}

/// `c = epilogue(a W^T + b)` over `rows` rows.
#[allow(clippy::too_many_arguments)]
pub fn gemm(
    rec: &mut OpRecorder,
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
    gemm_full(
        rec,
        weights,
        rowmap,
        lin,
        rows,
        a,
        c,
        flags,
        extra,
        Prologue::default(),
        tile,
    );
}

/// `gemm` with a prologue (what A goes through as it is loaded) and decode epilogue.
#[allow(clippy::too_many_arguments)]
pub fn gemm_pro(
    rec: &mut OpRecorder,
    weights: &Buffer,
    rowmap: &Buffer,
    lin: Lin,
    rows: usize,
    a: Mat<'_>,
    c: Mat<'_>,
    flags: u32,
    extra: Extra<'_>,
    pro: Prologue<'_>,
) {
    let tile = gemm_tile(rows, lin.n_out as usize);
    gemm_full(
        rec, weights, rowmap, lin, rows, a, c, flags, extra, pro, tile,
    );
}

fn extra_is_none(e: &Extra<'_>) -> bool {
    matches!(e, Extra::None)
}

/// The prologue and the epilogue share the GEMM's one extra binding.
fn same_extra(xb: Option<&Buffer>, buf: &Buffer) {
    assert!(
        xb.is_none_or(|b| b == buf),
        "a GEMM prologue and epilogue need different extra buffers"
    );
}

/// Every GEMM dispatch: `c = epilogue(prologue(a) W^T + b)`.
#[allow(clippy::too_many_arguments)]
pub fn gemm_full(
    rec: &mut OpRecorder,
    weights: &Buffer,
    rowmap: &Buffer,
    lin: Lin,
    rows: usize,
    a: Mat<'_>,
    c: Mat<'_>,
    flags: u32,
    extra: Extra<'_>,
    pro: Prologue<'_>,
    tile: u32,
) {
    // (kernel, tile rows); the tile's width is `tile`.
    let (kernel, bm) = match tile {
        8 => (Kernel::GemmSmall, 128),
        128 => (Kernel::Gemm128, 128),
        _ => (Kernel::Gemm, 64),
    };
    let tiles_n = lin.n_out.div_ceil(tile);
    let tiles_m = (rows as u32).div_ceil(bm);
    let mut flags = flags;
    // (extra buffer, x_off, x_div, x_mod, pos_off, pos_mod)
    let (mut xb, mut x_off, mut x_div, mut x_mod, mut pos_off, mut pos_mod) = (None, 0, 1, 1, 0, 1);
    match extra {
        Extra::None => {}
        Extra::Cyclic {
            buf,
            off,
            div,
            modulo,
        } => {
            flags |= 1 << 4;
            (xb, x_off, x_div, x_mod) = (Some(buf), off, div, modulo);
        }
        Extra::PerScene { buf, off, div } => {
            flags |= 2 << 4;
            (xb, x_off, x_div) = (Some(buf), off, div);
        }
        Extra::Resid { buf, off } => {
            flags |= RESID;
            (xb, x_off) = (Some(buf), off);
        }
        Extra::PositionalPerScene {
            pos,
            rows,
            buf,
            off,
            div,
        } => {
            flags |= POSW | (2 << 4);
            (xb, x_off, x_div, pos_off, pos_mod) = (Some(buf), off, div, pos, rows);
        }
    }
    let (mut ln_g, mut ln_b, mut eps, mut pool) = (0, 0, 0.0f32, 1u32);
    let (mut wt_off, mut wt_ld, mut e_off) = (0, 0, 0);
    let (mut e3_w, mut e3_b, mut e3_x) = (0, 0, 0);
    let (mut f0, mut f1) = ([0.0f32; 4], [1.0f32; 4]);
    let mut wt_buf = c.buf;
    if let Some((ln, e)) = pro.ln {
        flags |= LN;
        (ln_g, ln_b, eps) = (ln.g, ln.b, e);
    }
    if pro.ln_cols != 0 {
        assert!(
            pro.ln.is_some() && pro.ln_cols % tile == 0,
            "a layer-norm column split off the tile grid"
        );
    }
    if let Some(m) = pro.write {
        assert!(
            pro.ln.is_some() && m.grp == FLAT,
            "write-through of a flat LN'd A"
        );
        flags |= WT;
        (wt_buf, wt_off, wt_ld) = (m.buf, m.off, m.ld);
    }
    if let Some(m) = pro.write_raw {
        assert!(
            pro.write.is_none() && pro.zout.is_none() && m.grp == FLAT && m.nz == 1,
            "write-out of a flat raw A"
        );
        flags |= WRAW;
        (wt_buf, wt_off, wt_ld) = (m.buf, m.off, m.ld);
    }
    // Split-K: C in slices (the plain epilogue or a residual only: the slices are added
    // later, by the reader); A the sum of its slices.
    let (mut k_split, mut groups) = (0, tiles_m * tiles_n);
    if c.nz > 1 {
        let (per, nz) = split_k(lin.n_in);
        assert!(
            nz == c.nz
                && flags & !RESID == 0
                && c.grp == FLAT
                && pro.ln.is_none()
                && pro.pool.is_none()
                && pro.embed3.is_none()
                && pro.zout.is_none()
                && pro.decode.is_none()
                && pro.write.is_none()
                && pro.write_raw.is_none(),
            "a split-K product: split_k's slices, a plain or residual epilogue, no prologue"
        );
        (k_split, groups) = (per, groups * nz);
    }
    if let Some(q) = pro.pool {
        flags |= POOL;
        pool = q as u32;
    }
    if let Some((o, sc)) = pro.norm_pose.or(pro.decode) {
        (f0, f1) = (o, sc);
    }
    if pro.decode.is_some() {
        flags |= DECODE;
    }
    if let Some((fold, buf, off)) = pro.embed3 {
        assert!(pro.norm_pose.is_some() && fold.n_out == lin.n_in && fold.n_in == 3);
        same_extra(xb, buf);
        xb = Some(buf);
        flags |= EMBED3;
        (e3_w, e3_b, e3_x) = (fold.w, fold.b, off);
    }
    if let Some(zo) = pro.zout {
        assert!(
            pro.ln.is_some()
                && pro.write.is_none()
                && lin.n_out == 3
                && zo.embed.n_in == 3
                && zo.embed.n_out == lin.n_in
                && zo.z.grp == FLAT
                && extra_is_none(&extra),
            "the pose head's Z epilogue"
        );
        same_extra(xb, zo.eps);
        xb = Some(zo.eps);
        flags |= ZOUT;
        (e3_w, e3_b, e_off) = (zo.embed.w, zo.embed.b, zo.eps_off);
        (pos_off, pos_mod) = (zo.pos, zo.poses);
        (f0[0], f0[1]) = (zo.c_a, zo.c_s);
        (wt_buf, wt_off, wt_ld) = (zo.z.buf, zo.z.off, zo.z.ld);
    }
    // The kernels bind A and W as vec4 arrays, so a buffer's floats past its last whole vec4
    // would be out of reach (the pool, the weights and the kernel lab pad every buffer).
    assert!(
        a.buf.size() % 16 == 0 && weights.size() % 16 == 0,
        "a GEMM's A and weights buffers are whole vec4s"
    );
    // Whole-vec4 loads where every float a thread loads together is 16-byte aligned.
    let a4 = |x: u32| x % 4 == 0 && !scalar_loads();
    if pro.pool.is_none()
        && pro.embed3.is_none()
        && a4(a.off)
        && a4(a.ld)
        && a4(lin.n_in)
        && a4(a.zs)
    {
        flags |= A4;
    }
    if a4(lin.w) && a4(lin.n_out) {
        flags |= B4;
    }
    let xb = xb.unwrap_or(weights);
    let params = GemmParams {
        rows: rows as u32,
        k: lin.n_in,
        n: lin.n_out,
        flags,
        a_off: a.off,
        a_ld: a.ld,
        a_grp: a.grp,
        a_gs: a.gs,
        c_off: c.off,
        c_ld: c.ld,
        c_grp: c.grp,
        c_gs: c.gs,
        w_off: lin.w,
        b_off: lin.b,
        x_off,
        x_div,
        x_mod,
        tiles_n,
        pos_off,
        pos_mod,
        ln_g,
        ln_b,
        eps,
        pool,
        wt_off,
        wt_ld,
        e_off,
        e3_w,
        e3_b,
        e3_x,
        ln_cols: pro.ln_cols,
        k_split,
        c_zs: c.zs,
        a_nz: a.nz,
        a_zs: a.zs,
        _p1: 0,
        f0,
        f1,
    };
    rec.dispatch(
        kernel,
        params.words(),
        &[a.buf, weights, xb, rowmap, c.buf, wt_buf],
        groups,
    );
}
