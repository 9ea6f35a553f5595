//! Stage II, one-step diffusion refinement (models/README.md §4): `x_t = c_a Y1 + c_s eps`,
//! `Z = pose_embed(x_t) + tvec + pose_pos[p] + A_AR`, MHCA_S over the image tokens, the
//! decoder's self-attention layers, `A_hat = norm(Z)` and the output MLP to `T_pred`.
//!
//! `Z` (noising step, pose embedding, `A_AR` residual) is written by stage I's pose-head GEMM
//! (its `ZOUT` epilogue); each layer norm runs in the following GEMM's A prologue, the
//! decode in the last GEMM's epilogue.

use super::ops::{
    attention, gemm_pro, linear, scene_kv, AttnShape, Extra, Kv, Mat, Prologue, ACCUMULATE, RELU,
};
use super::pipelines::OpRecorder;
use super::pool::Set;
use super::scene::cross_kv_off;
use super::stage1::{finish_layer, normed, WriteA};
use super::Net;

/// Stage II of `jobs` jobs from `Z` in `set.stage2_z` (stage I's pose head wrote it): `A_hat` ends in
/// `set.normed`, `T_pred` in `cand` (a buffer and the float of the first job). After a decoder
/// layer `Z` is its FFN's split-K slices, which the next GEMM adds (`set.stage2_z` keeps the
/// value before the last FFN).
pub fn record(
    rec: &mut OpRecorder,
    net: &Net,
    set: &Set,
    jobs: usize,
    n: usize,
    cand: (&wgpu::Buffer, usize),
) {
    let (d, w, wb) = (&net.dims, &net.w, &net.w.buf);
    let rows = jobs * n * d.p;
    let shape = AttnShape {
        rows,
        poses: d.p,
        heads: d.heads,
        dh: d.dh,
    };
    // MHCA_S: every candidate reads its scene's image keys.
    normed(
        rec,
        net,
        set,
        (w.cross_norm, w.cross.q),
        rows,
        Mat::at(&set.stage2_z, 0, d.d),
        Mat::at(&set.qkv, 0, d.d),
        0,
        WriteA::No,
    );
    let off = cross_kv_off(net, set);
    attention(
        rec,
        &set.rowmap,
        &shape,
        Mat::at(&set.qkv, 0, d.d),
        None,
        Some(scene_kv(net, set, off, d.l, n)),
        Mat::at(&set.attn_out, 0, d.d),
    );
    let (o, zm) = (
        Mat::at(&set.attn_out, 0, d.d),
        Mat::at(&set.stage2_z, 0, d.d),
    );
    linear(rec, net, set, w.cross.o, rows, o, zm, ACCUMULATE);

    // Z as its next reader loads it: whole after MHCA_S, then each layer's split-K slices,
    // which the next layer's first GEMM writes back whole.
    let mut z = zm;
    for (i, layer) in w.decoder.iter().enumerate() {
        let write = if i > 0 { WriteA::Raw(zm) } else { WriteA::No };
        normed(
            rec,
            net,
            set,
            (layer.norm1, layer.attn.qkv),
            rows,
            z,
            Mat::at(&set.qkv, 0, 3 * d.d),
            0,
            write,
        );
        attention(
            rec,
            &set.rowmap,
            &shape,
            Mat::at(&set.qkv, 0, 3 * d.d),
            Some((
                Kv {
                    buf: &set.qkv,
                    k_off: d.d,
                    v_off: 2 * d.d,
                    ld: 3 * d.d,
                },
                false,
            )),
            None,
            Mat::at(&set.attn_out, 0, d.d),
        );
        z = finish_layer(rec, net, set, layer, rows, &set.stage2_z, &set.stage2_z);
    }
    // A_hat = norm(Z) into set.normed on the way (the critic pools it).
    normed(
        rec,
        net,
        set,
        (w.s2_norm, w.head0),
        rows,
        z,
        Mat::at(&set.attn_out, 0, d.d),
        RELU,
        WriteA::Normed(Mat::at(&set.normed, 0, d.d)),
    );
    gemm_pro(
        rec,
        wb,
        &set.rowmap,
        w.head2,
        rows,
        Mat::at(&set.attn_out, 0, d.d),
        Mat::at(cand.0, cand.1, 3),
        0,
        Extra::None,
        Prologue {
            decode: Some((d.pose_offset_v4(), d.pose_scale_v4())),
            ..Default::default()
        },
    );
}
