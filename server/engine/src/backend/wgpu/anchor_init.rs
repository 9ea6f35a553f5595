//! Anchor initialisation (models/README.md §4): `A0 = (mlp.2(relu(fold(
//! norm(a)) + ego half)) + time_embed[p]) + c_t`, the pose half of `mlp.0` folded with
//! `pose_embed` at load; `c_t` per scene and round is computed on the host (`set.ctab`).
//! One dispatch: `mlp.2`'s GEMM computes `relu(fold(norm(a)) + ego half)` as it loads its A
//! (the `EMBED3` prologue; the ego half per scene lies behind the `c_t` table in `set.ctab`).

use super::ops::{gemm_pro, Extra, Mat, Prologue};
use super::pipelines::OpRecorder;
use super::pool::Set;
use super::Net;

/// `A0` of `jobs` jobs of `n` candidates each into `set.a0` from the anchors at float `anchors.1` of `anchors.0`; the
/// round's `c_t` of scene `i` is at float `ct_off + i d` of `set.ctab`.
pub fn record(
    rec: &mut OpRecorder,
    net: &Net,
    set: &Set,
    jobs: usize,
    n: usize,
    ct_off: usize,
    anchors: (&wgpu::Buffer, usize),
) {
    let (d, w, wb) = (&net.dims, &net.w, &net.w.buf);
    let rows = jobs * n * d.p;
    let div = (n * d.p) as u32;
    gemm_pro(
        rec,
        wb,
        &set.rowmap,
        w.mlp2,
        rows,
        Mat::at(anchors.0, anchors.1, 3),
        Mat::at(&set.a0, 0, d.d),
        0,
        Extra::PositionalPerScene {
            pos: w.time_embed,
            rows: d.p as u32,
            buf: &set.ctab,
            off: ct_off as u32,
            div,
        },
        Prologue {
            norm_pose: Some((d.pose_offset_v4(), d.pose_scale_v4())),
            embed3: Some((w.anchor_fold, &set.ctab, set.sbias_off() as u32)),
            ..Default::default()
        },
    );
}
