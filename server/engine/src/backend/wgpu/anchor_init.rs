//! Anchor initialisation (models/README.md §4): `A0 = (mlp.2(relu(fold(
//! norm(a)) + ego half)) + time_embed[p]) + c_t`, the pose half of `mlp.0` folded with
//! `pose_embed` at load; `c_t` per scene and round is computed on the host (`set.ctab`).

use super::ops::{gemm, pose_map, Extra, Mat, RELU};
use super::pipelines::{Kernel, Recorder};
use super::pool::Set;
use super::Net;

/// `A0` of `jobs` jobs into `set.a0` (and a copy in `set.x`, stage I's running state); the
/// round's `c_t` of scene `i` is at float `ct_off + i d` of `set.ctab`.
pub fn record(rec: &mut Recorder, net: &Net, set: &Set, jobs: usize, ct_off: usize) {
    let (d, w, wb) = (&net.dims, &net.w, &net.w.buf);
    let rows = jobs * d.n * d.p;
    pose_map(
        rec,
        net,
        Kernel::NormPose,
        rows * 3,
        &set.anchors,
        &set.anchn,
    );
    gemm(
        rec,
        wb,
        &set.rowmap,
        w.anchor_fold,
        rows,
        Mat::at(&set.anchn, 0, 3),
        Mat::at(&set.o, 0, d.d),
        RELU,
        Extra::PerScene {
            buf: &set.sbias,
            off: 0,
            div: (d.n * d.p) as u32,
        },
    );
    gemm(
        rec,
        wb,
        &set.rowmap,
        w.mlp2,
        rows,
        Mat::at(&set.o, 0, d.d),
        Mat::at(&set.a0, 0, d.d),
        0,
        Extra::PositionalPerScene {
            pos: w.time_embed,
            rows: d.p as u32,
            buf: &set.ctab,
            off: ct_off as u32,
            div: (d.n * d.p) as u32,
        },
    );
    let bytes = (rows * d.d * 4) as u64;
    rec.copy(&set.a0, 0, &set.x, 0, bytes);
}
