//! Stage II, one-step diffusion refinement (models/README.md §4): `x_t = c_a Y1 + c_s eps`,
//! `Z = pose_embed(x_t) + tvec + pose_pos[p] + A_AR`, MHCA_S over the image tokens, the
//! decoder's self-attention layers, `A_hat = norm(Z)` and the output MLP to `T_pred`.

use super::ops::{
    attention, gemm, linear, mlp2, norm, pointwise, pose_map, scene_kv, AttnShape, Extra, Kv, Mat,
    ACCUMULATE,
};
use super::pipelines::{Kernel, Recorder};
use super::pool::Set;
use super::scene::cross_kv_off;
use super::stage1::{finish_layer, project_add};
use super::Net;

/// Stage II of `jobs` jobs with the noise at float `eps_off` of `set.eps`: `A_hat` ends in
/// `set.u`, `T_pred` in `set.cand`.
pub fn record(rec: &mut Recorder, net: &Net, set: &Set, jobs: usize, eps_off: usize) {
    let (d, w, wb) = (&net.dims, &net.w, &net.w.buf);
    let rows = jobs * d.n * d.p;
    let shape = AttnShape {
        rows,
        poses: d.p,
        heads: d.heads,
        dh: d.dh,
    };
    pointwise(
        rec,
        Kernel::NoiseMix,
        rows * 3,
        (&set.y1, 0),
        (&set.eps, eps_off),
        (&set.xt, 0),
        [0, 0],
        [d.c_a, d.c_s, 0.0, 0.0],
        [0.0; 4],
    );
    rec.copy(&set.aar, 0, &set.z, 0, (rows * d.d * 4) as u64);
    gemm(
        rec,
        wb,
        &set.rowmap,
        w.pose_embed,
        rows,
        Mat::at(&set.xt, 0, 3),
        Mat::at(&set.z, 0, d.d),
        ACCUMULATE,
        Extra::positional(wb, w.pose_const, d.p),
    );

    // MHCA_S: every candidate reads its scene's image keys.
    norm(rec, net, w.cross_norm, rows, &set.z, &set.u);
    linear(
        rec,
        net,
        set,
        w.cross.q,
        rows,
        Mat::at(&set.u, 0, d.d),
        Mat::at(&set.q, 0, d.d),
        0,
    );
    let off = cross_kv_off(net, set);
    attention(
        rec,
        &set.rowmap,
        &shape,
        Mat::at(&set.q, 0, d.d),
        None,
        Some(scene_kv(net, set, off, d.l)),
        Mat::at(&set.o, 0, d.d),
    );
    project_add(rec, net, set, w.cross.o, rows, &set.z);

    for layer in &w.decoder {
        norm(rec, net, layer.norm1, rows, &set.z, &set.u);
        linear(
            rec,
            net,
            set,
            layer.attn.qkv,
            rows,
            Mat::at(&set.u, 0, d.d),
            Mat::at(&set.q, 0, 3 * d.d),
            0,
        );
        attention(
            rec,
            &set.rowmap,
            &shape,
            Mat::at(&set.q, 0, 3 * d.d),
            Some((
                Kv {
                    buf: &set.q,
                    k_off: d.d,
                    v_off: 2 * d.d,
                    ld: 3 * d.d,
                },
                false,
            )),
            None,
            Mat::at(&set.o, 0, d.d),
        );
        finish_layer(rec, net, set, layer, rows, &set.z);
    }
    norm(rec, net, w.s2_norm, rows, &set.z, &set.u);
    mlp2(
        rec,
        net,
        set,
        (w.head0, w.head2),
        rows,
        Mat::at(&set.u, 0, d.d),
        Mat::at(&set.o, 0, d.d),
        Mat::at(&set.oo, 0, 3),
        0,
    );
    pose_map(rec, net, Kernel::Decode, rows * 3, &set.oo, &set.cand);
}
