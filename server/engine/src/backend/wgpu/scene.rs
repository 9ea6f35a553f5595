//! Scene tokens, once per request (models/README.md §4): `H'`, `F'`, every stage-I layer's
//! and MHCA_S's keys and values, and the ego half of `anchor_init.mlp.0` (behind the `c_t`
//! table in `set.ctab`); all stay on the device.

use super::ops::{gemm, linear, pose_map, Extra, Mat};
use super::pipelines::{Kernel, OpRecorder};
use super::pool::Set;
use super::Net;

/// Offsets in `Set::skv`: stage-I layer `i`'s `[k; v]` of the memory, and MHCA_S's of the image.
pub fn stage1_kv_off(net: &Net, set: &Set, i: usize) -> usize {
    let d = &net.dims;
    i * set.cap * (d.mh + d.l) * 2 * d.d
}

pub fn cross_kv_off(net: &Net, set: &Set) -> usize {
    stage1_kv_off(net, set, net.dims.n1)
}

/// Records the encoding of the first `scenes` scenes whose inputs are in `set`.
pub fn encode(rec: &mut OpRecorder, net: &Net, set: &Set, scenes: usize) {
    let (d, w, wb) = (&net.dims, &net.w, &net.w.buf);
    let mem = d.mh + d.l;
    pose_map(
        rec,
        net,
        Kernel::NormPose,
        scenes * d.mh * 3,
        &set.hist,
        &set.histn,
    );
    // H' rows then F' rows of each scene, one memory block of M_h + L rows per scene.
    gemm(
        rec,
        wb,
        &set.rowmap,
        w.history_embed,
        scenes * d.mh,
        Mat::at(&set.histn, 0, 3),
        Mat::at(&set.mem, 0, d.d).grouped(d.mh, mem),
        0,
        Extra::positional(wb, w.history_pos, d.mh),
    );
    gemm(
        rec,
        wb,
        &set.rowmap,
        w.image_proj,
        scenes * d.l,
        Mat::at(&set.image, 0, d.df),
        Mat::at(&set.mem, d.mh * d.d, d.d).grouped(d.l, mem),
        0,
        Extra::positional(wb, w.image_pos, d.l),
    );
    for (i, layer) in w.stage1.iter().enumerate() {
        linear(
            rec,
            net,
            set,
            layer.attn.kv,
            scenes * mem,
            Mat::at(&set.mem, 0, d.d),
            Mat::at(&set.skv, stage1_kv_off(net, set, i), 2 * d.d),
            0,
        );
    }
    linear(
        rec,
        net,
        set,
        w.cross.kv,
        scenes * d.l,
        Mat::at(&set.mem, d.mh * d.d, d.d).grouped(d.l, mem),
        Mat::at(&set.skv, cross_kv_off(net, set), 2 * d.d),
        0,
    );
    linear(
        rec,
        net,
        set,
        w.ego_embed,
        scenes,
        Mat::at(&set.ego, 0, d.e),
        Mat::at(&set.egoe, 0, d.d),
        0,
    );
    linear(
        rec,
        net,
        set,
        w.ego_half,
        scenes,
        Mat::at(&set.egoe, 0, d.d),
        Mat::at(&set.ctab, set.sbias_off(), d.d),
        0,
    );
}
