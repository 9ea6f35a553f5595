//! The head's FLOP count, shared by engine-bench and gpu-bench.

use evadrive_engine::Manifest;

/// FLOPs (multiply-add = 2) the engine executes: `(once per request, per round)` per scene.
///
/// Per request: `2 L D_f d` (image_proj) + `n1 * 2 (M_h+L) d 2d` (stage-I `[k;v]` of history
/// and image) + `2 L d 2d` (MHCA_S `[k;v]`).
/// Per round, with `R = N P` query rows: anchor init `2R 3d + 2R d^2`; each stage-I layer
/// `2R d^2 (q) + 2R d 2d (anchor k,v) + 2 * 2R (P + M_h + L) d (scores, PV) + 2R d^2 (o) +
/// 4R d F (FFN)`; pose head `2R d 3`; stage II `2R 3d + 2R d^2 + 2 * 2R L d + 2R d^2` (embed,
/// MHCA_S); each decoder layer `2R d 3d + 2 * 2R P d + 2R d^2 + 4R d F`; head `2R d^2 + 2R d 3`;
/// critic `2N d d_c + 2N d_c 5`.
pub fn flops(m: &Manifest) -> (f64, f64) {
    let (d, f, n, p, mh, l, df, dc) = (
        m.d_model as f64,
        m.d_ffn as f64,
        m.n_candidates as f64,
        m.n_poses as f64,
        m.n_history as f64,
        m.n_image_tokens as f64,
        m.d_image as f64,
        m.d_critic as f64,
    );
    let (n1, n2) = (m.n_stage1_layers as f64, m.n_decoder_layers as f64);
    let r = n * p;
    let once = 2.0 * l * df * d + n1 * 2.0 * (mh + l) * d * 2.0 * d + 2.0 * l * d * 2.0 * d;
    let anchor = 2.0 * r * 3.0 * d + 2.0 * r * d * d;
    let s1 = 2.0 * r * d * d
        + 2.0 * r * d * 2.0 * d
        + 4.0 * r * (p + mh + l) * d
        + 2.0 * r * d * d
        + 4.0 * r * d * f;
    let s2 = 2.0 * r * 3.0 * d + 2.0 * r * d * d + 4.0 * r * l * d + 2.0 * r * d * d;
    let dec = 2.0 * r * d * 3.0 * d + 4.0 * r * p * d + 2.0 * r * d * d + 4.0 * r * d * f;
    let head = 2.0 * r * d * d + 2.0 * r * d * 3.0 + 2.0 * r * d * 3.0;
    let critic = 2.0 * n * d * dc + 2.0 * n * dc * 5.0;
    (once, anchor + n1 * s1 + s2 + n2 * dec + head + critic)
}
