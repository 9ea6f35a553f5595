//! Stage I, autoregressive intent (models/README.md §4, MHCA_T): per layer
//! `X += MHA(norm1(X), [A0 (causal); H'; F'])`, `X += FFN(norm2(X))`; then `A_AR = norm(X)`
//! and `Y1 = pose_head(A_AR)`.
//!
//! Layer norms run inside the GEMM that reads them (the `LN` prologue); `X` starts as `A0`
//! without a copy (layer 0 reads `A0` and its first residual update writes `X`); every
//! layer's keys and values of `A0` and layer 0's queries come from one stacked product.

use super::ops::{
    attention, gemm_pro, gemm_tile, linear, scene_kv, split_k, AttnShape, Extra, Kv, Mat, Prologue,
    ZOut, ACCUMULATE, RELU,
};
use super::pipelines::OpRecorder;
use super::pool::Set;
use super::scene::stage1_kv_off;
use super::weights::{Layer, Lin, Ln};
use super::Net;

/// How a normalising GEMM writes its A out (by the first column tile's workgroups).
#[derive(Clone, Copy)]
pub enum WriteA<'a> {
    No,
    /// `norm(a)`.
    Normed(Mat<'a>),
    /// `a` itself: where the residual stream `a`, a split-K product's slices, becomes one
    /// tensor again for the layer's later residual updates.
    Raw(Mat<'a>),
}

/// `c = epilogue(norm(a) W + b)`, with `write`.
#[allow(clippy::too_many_arguments)]
pub fn normed(
    rec: &mut OpRecorder,
    net: &Net,
    set: &Set,
    (ln, lin): (Ln, Lin),
    rows: usize,
    a: Mat<'_>,
    c: Mat<'_>,
    flags: u32,
    write: WriteA<'_>,
) {
    let (write, write_raw) = match write {
        WriteA::No => (None, None),
        WriteA::Normed(m) => (Some(m), None),
        WriteA::Raw(m) => (None, Some(m)),
    };
    gemm_pro(
        rec,
        &net.w.buf,
        &set.rowmap,
        lin,
        rows,
        a,
        c,
        flags,
        Extra::None,
        Prologue {
            ln: Some((ln, net.dims.eps)),
            write,
            write_raw,
            ..Default::default()
        },
    );
}

/// A layer's residual updates after its attention (output in `set.attn_out`): `x = from + o W_o + b`
/// (`from` is `x` itself, or `A0` in stage I's first layer), then `x + FFN(norm2(x))`, returned
/// as the split-K slices of the FFN's second product in `set.ffn_part` (the first slice holds
/// `x` and the bias): the next GEMM adds them as it loads its A, and writes the sum back to
/// `x` where later layers need it (`WriteA::Raw`). The split keeps a small batch's product
/// over the FFN width (1024 in the paper configuration) spread over `kernel_params::SPLIT_K` times the
/// workgroups; it is used at every batch size, so the bits stay batch-invariant.
pub fn finish_layer<'a>(
    rec: &mut OpRecorder,
    net: &Net,
    set: &'a Set,
    layer: &Layer,
    rows: usize,
    x: &wgpu::Buffer,
    from: &wgpu::Buffer,
) -> Mat<'a> {
    let d = &net.dims;
    let (o, xm) = (Mat::at(&set.attn_out, 0, d.d), Mat::at(x, 0, d.d));
    if from == x {
        linear(rec, net, set, layer.attn.o, rows, o, xm, ACCUMULATE);
    } else {
        let resid = Extra::Resid { buf: from, off: 0 };
        let (wb, map) = (&net.w.buf, &set.rowmap);
        super::ops::gemm(rec, wb, map, layer.attn.o, rows, o, xm, 0, resid);
    }
    let hidden = Mat::at(&set.ffn_hidden, 0, d.ffn);
    normed(
        rec,
        net,
        set,
        (layer.norm2, layer.up),
        rows,
        xm,
        hidden,
        RELU,
        WriteA::No,
    );
    let (_, nz) = split_k(layer.down.n_in);
    let part = Mat::at(&set.ffn_part, 0, d.d).slices(nz, rows * d.d);
    let resid = Extra::Resid { buf: x, off: 0 };
    super::ops::gemm(
        rec,
        &net.w.buf,
        &set.rowmap,
        layer.down,
        rows,
        hidden,
        part,
        0,
        resid,
    );
    part
}

/// Stage I of `jobs` jobs of `n` candidates each from `A0` in `set.a0`; the last layer's `X` exists only as its
/// split-K slices in `set.ffn_part`, which the pose head adds (`set.stage1_x` keeps the value
/// before the last FFN); `Y1` goes to `y1` (a buffer and the float of the first job), and
/// stage II's `Z` (from `A_AR`, `Y1` and the noise at float `eps_off` of `set.eps`) in `set.stage2_z`.
pub fn record(
    rec: &mut OpRecorder,
    net: &Net,
    set: &Set,
    jobs: usize,
    n: usize,
    eps_off: usize,
    y1: (&wgpu::Buffer, usize),
) {
    let (d, w) = (&net.dims, &net.w);
    let rows = jobs * n * d.p;
    let shape = AttnShape {
        rows,
        poses: d.p,
        heads: d.heads,
        dh: d.dh,
    };
    // The anchor part of the memory is A0 itself (not normalised), the same for every layer:
    // one product gives every layer's keys and values of A0 into `set.kva` from column `d`,
    // and layer 0's queries (of norm1(A0), the layer norm stopping at column d) before them,
    // where d is a multiple of the tile width; else the queries take a product of their own.
    let kv_ld = (1 + 2 * d.n1) * d.d;
    let qkva = Mat::at(&set.kva, 0, kv_ld);
    let tile = gemm_tile(rows, w.stage1_qkv.n_out as usize) as usize;
    let stacked = !w.stage1.is_empty() && d.d % tile == 0;
    if stacked {
        gemm_pro(
            rec,
            &w.buf,
            &set.rowmap,
            w.stage1_qkv,
            rows,
            Mat::at(&set.a0, 0, d.d),
            qkva,
            0,
            Extra::None,
            Prologue {
                ln: Some((w.stage1[0].norm1, d.eps)),
                ln_cols: d.d as u32,
                ..Default::default()
            },
        );
    } else {
        let a0 = Mat::at(&set.a0, 0, d.d);
        linear(
            rec,
            net,
            set,
            w.stage1_kv,
            rows,
            a0,
            Mat::at(&set.kva, d.d, kv_ld),
            0,
        );
    }
    // X as its next reader loads it: A0, then each layer's split-K slices.
    let mut x = Mat::at(&set.a0, 0, d.d);
    for (i, layer) in w.stage1.iter().enumerate() {
        let input = if i == 0 { &set.a0 } else { &set.stage1_x };
        let q = if i == 0 {
            qkva
        } else {
            Mat::at(&set.qkv, 0, d.d)
        };
        if i > 0 || !stacked {
            // Layer i > 0 also writes X back whole (the layer's residual updates add to it).
            let write = if i > 0 {
                WriteA::Raw(Mat::at(&set.stage1_x, 0, d.d))
            } else {
                WriteA::No
            };
            normed(
                rec,
                net,
                set,
                (layer.norm1, layer.attn.q),
                rows,
                x,
                q,
                0,
                write,
            );
        }
        let off = stage1_kv_off(net, set, i);
        attention(
            rec,
            &set.rowmap,
            &shape,
            q,
            Some((
                Kv {
                    buf: &set.kva,
                    k_off: (1 + 2 * i) * d.d,
                    v_off: (2 + 2 * i) * d.d,
                    ld: kv_ld,
                },
                true,
            )),
            Some(scene_kv(net, set, off, d.mh + d.l, n)),
            Mat::at(&set.attn_out, 0, d.d),
        );
        x = finish_layer(rec, net, set, layer, rows, &set.stage1_x, input);
    }
    // Y1 = pose_head(norm(X)); its epilogue starts stage II: Z = A_AR + pose_embed(x_t) + ...
    gemm_pro(
        rec,
        &w.buf,
        &set.rowmap,
        w.pose_head,
        rows,
        x,
        Mat::at(y1.0, y1.1, 3),
        0,
        Extra::None,
        Prologue {
            ln: Some((w.s1_norm, d.eps)),
            zout: Some(ZOut {
                embed: w.pose_embed,
                pos: w.pose_const,
                poses: d.p as u32,
                eps: &set.eps,
                eps_off: eps_off as u32,
                c_a: d.c_a,
                c_s: d.c_s,
                z: Mat::at(&set.stage2_z, 0, d.d),
            }),
            ..Default::default()
        },
    );
}
