//! The Pareto step on the device (`kernels/pareto.wgsl`, one workgroup per scene) and the
//! elitist splice (`kernels/splice.wgsl`).

use super::pipelines::{Kernel, Recorder};
use super::pool::Set;
use super::Net;
use crate::manifest::O;

/// u32 words per scene in `set.info`: K, M, `w [5]`, `wbar [5]`, padding.
pub const INFO: usize = 16;

/// Ranks, front, crowding, guidance, elites, next anchors and (last round) the final pick of
/// round `t` for the first `jobs` scenes; results land in `set.pout` (`stride` scenes per
/// round), the next anchors in `set.anchors`.
pub fn record(rec: &mut Recorder, net: &Net, set: &Set, jobs: usize, stride: usize, t: usize) {
    let d = &net.dims;
    let params = vec![
        d.n as u32,
        d.p as u32,
        t as u32,
        d.k_max as u32,
        jobs as u32,
        d.tau.to_bits(),
        f32::INFINITY.to_bits(),
        stride as u32,
        d.n_elite as u32,
        d.elitist as u32,
        d.tau_w.to_bits(),
        0,
    ];
    rec.dispatch(
        Kernel::Pareto,
        params,
        &[
            &set.rewards,
            &set.cand,
            &set.gumbel,
            &set.info,
            &set.anchors,
            &set.pout,
        ],
        jobs as u32,
    );
}

/// Round `t >= 1` of the elitist loop: slots `n < E'` of the first `jobs` scenes take round
/// `t-1`'s elite rows of `Y1`, `T_pred` and `r` from the history buffers (`stride` scenes per
/// round), before they are recorded as round `t`'s.
pub fn splice(rec: &mut Recorder, net: &Net, set: &Set, jobs: usize, stride: usize, t: usize) {
    let d = &net.dims;
    let span = d.p * 3;
    for (src, dst, width) in [
        (&set.hist_y1, &set.y1, span),
        (&set.hist_cand, &set.cand, span),
        (&set.hist_rewards, &set.rewards, O),
    ] {
        let params = vec![
            d.n as u32,
            width as u32,
            jobs as u32,
            ((t - 1) * stride * d.n * width) as u32,
            ((t - 1) * stride) as u32,
            0,
            0,
            0,
        ];
        let floats = (jobs * d.n * width) as u32;
        rec.dispatch(
            Kernel::Splice,
            params,
            &[src, &set.pout, dst],
            floats.div_ceil(256),
        );
    }
}

/// Words per scene and round in `set.pout`: ranks, crowding, guidance, final, E', elites.
pub fn out_len(n: usize) -> usize {
    4 * n + 2
}
