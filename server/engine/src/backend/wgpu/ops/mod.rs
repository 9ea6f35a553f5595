//! One recorded dispatch per network operation: the parameter layouts of the WGSL kernels.
//! `gemm.rs` (every matrix product), `attention.rs`, `elementwise.rs` (layer norm, point-wise);
//! here, the shorthands the stages use.

mod attention;
mod elementwise;
mod gather;
mod gemm;

pub use attention::{
    attention, force_candidate_attention, AttnShape, Kv, SharedKv, ATTN_MAX_DH, ATTN_ROWS,
    ATTN_SCORES,
};
pub use elementwise::{layer_norm, pointwise};
pub use gather::gather;
pub use gemm::{
    force_gemm_tile, force_scalar_loads, gemm, gemm_full, gemm_pro, gemm_tile, split_k, Extra, Mat,
    Prologue, ZOut, ACCUMULATE, RELU, SIGMOID,
};

use super::pipelines::{Kernel, OpRecorder};
use super::pool::Set;
use super::weights::{Lin, Ln};
use super::Net;
use wgpu::Buffer;

// Shorthands for the stages (anchor_init, scene, stage1, stage2, critic): the network's weights
// buffer, the set's row map and the model's width and eps, which every call there repeats.

/// `gemm` on `net`'s weights with no extra vector.
#[allow(clippy::too_many_arguments)]
pub fn linear(
    rec: &mut OpRecorder,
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
pub fn norm(rec: &mut OpRecorder, net: &Net, ln: Ln, rows: usize, x: &Buffer, y: &Buffer) {
    let d = &net.dims;
    layer_norm(rec, &net.w.buf, ln, rows, d.d, d.eps, (x, 0), (y, 0));
}

/// `c = last(l1(relu(l0(a))))` through `hidden`: the two-layer MLPs (FFN, output head);
/// `last` is the second layer's epilogue.
#[allow(clippy::too_many_arguments)]
pub fn mlp2(
    rec: &mut OpRecorder,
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
    rec: &mut OpRecorder,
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
        d.pose_offset_v4(),
        d.pose_scale_v4(),
    );
}

/// The scene keys and values a candidate attends to: per scene `len` rows of `[k; v]` (width
/// 2d) in `set.skv` from float `off`, shared by the scene's `n P` query rows (`n` candidates).
pub fn scene_kv<'a>(net: &Net, set: &'a Set, off: usize, len: usize, n: usize) -> SharedKv<'a> {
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
        div: n * d.p,
    }
}
