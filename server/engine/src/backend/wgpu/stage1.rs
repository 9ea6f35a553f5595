//! Stage I, autoregressive intent (models/README.md §4, MHCA_T): per layer
//! `X += MHA(norm1(X), [A0 (causal); H'; F'])`, `X += FFN(norm2(X))`; then `A_AR = norm(X)`
//! and `Y1 = pose_head(A_AR)`.

use super::ops::{attention, linear, mlp2, norm, scene_kv, AttnShape, Kv, Mat, ACCUMULATE};
use super::pipelines::Recorder;
use super::pool::Set;
use super::scene::stage1_kv_off;
use super::weights::{Layer, Lin};
use super::Net;

/// `x += o W_o + b` (the attention's output projection into the residual stream).
pub fn project_add(
    rec: &mut Recorder,
    net: &Net,
    set: &Set,
    lin: Lin,
    rows: usize,
    x: &wgpu::Buffer,
) {
    let d = net.dims.d;
    linear(
        rec,
        net,
        set,
        lin,
        rows,
        Mat::at(&set.o, 0, d),
        Mat::at(x, 0, d),
        ACCUMULATE,
    );
}

/// A layer's residual updates after its attention (output in `set.o`): `x += o W_o + b`, then
/// `x += FFN(norm2(x))`.
pub fn finish_layer(
    rec: &mut Recorder,
    net: &Net,
    set: &Set,
    layer: &Layer,
    rows: usize,
    x: &wgpu::Buffer,
) {
    let d = &net.dims;
    project_add(rec, net, set, layer.attn.o, rows, x);
    norm(rec, net, layer.norm2, rows, x, &set.u);
    mlp2(
        rec,
        net,
        set,
        (layer.up, layer.down),
        rows,
        Mat::at(&set.u, 0, d.d),
        Mat::at(&set.h, 0, d.f),
        Mat::at(x, 0, d.d),
        ACCUMULATE,
    );
}

/// Stage I of `jobs` jobs: `set.x` holds `A0` on entry; `A_AR` ends in `set.aar`, `Y1` in `set.y1`.
pub fn record(rec: &mut Recorder, net: &Net, set: &Set, jobs: usize) {
    let (d, w) = (&net.dims, &net.w);
    let rows = jobs * d.n * d.p;
    let shape = AttnShape {
        rows,
        poses: d.p,
        heads: d.heads,
        dh: d.dh,
    };
    for (i, layer) in w.stage1.iter().enumerate() {
        norm(rec, net, layer.norm1, rows, &set.x, &set.u);
        linear(
            rec,
            net,
            set,
            layer.attn.q,
            rows,
            Mat::at(&set.u, 0, d.d),
            Mat::at(&set.q, 0, d.d),
            0,
        );
        // The anchor part of the memory is A0 itself (not normalised).
        linear(
            rec,
            net,
            set,
            layer.attn.kv,
            rows,
            Mat::at(&set.a0, 0, d.d),
            Mat::at(&set.kva, 0, 2 * d.d),
            0,
        );
        let off = stage1_kv_off(net, set, i);
        attention(
            rec,
            &set.rowmap,
            &shape,
            Mat::at(&set.q, 0, d.d),
            Some((
                Kv {
                    buf: &set.kva,
                    k_off: 0,
                    v_off: d.d,
                    ld: 2 * d.d,
                },
                true,
            )),
            Some(scene_kv(net, set, off, d.mh + d.l)),
            Mat::at(&set.o, 0, d.d),
        );
        finish_layer(rec, net, set, layer, rows, &set.x);
    }
    norm(rec, net, w.s1_norm, rows, &set.x, &set.aar);
    linear(
        rec,
        net,
        set,
        w.pose_head,
        rows,
        Mat::at(&set.aar, 0, d.d),
        Mat::at(&set.y1, 0, 3),
        0,
    );
}
