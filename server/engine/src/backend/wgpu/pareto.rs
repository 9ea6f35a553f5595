//! The Pareto step on the device (`kernels/pareto.wgsl`, one workgroup per scene) and the
//! elitist splice (`kernels/splice.wgsl`).

use super::kernel_params::{KernelParams, ParetoParams, SpliceParams};
use super::pipelines::{Kernel, OpRecorder};
use super::pool::Set;
use super::Net;
use crate::manifest::O;

/// Ranks, front, crowding, guidance, elites, next anchors and (last round) the final pick of
/// round `t` for the first `jobs` scenes, from round `t`'s rows of the reward and candidate
/// histories (`stride` scenes per round); results land in `set.pout`, the next anchors in
/// round `t + 1`'s rows of `set.hist_anchors` (where that round's anchor init reads them).
pub fn record(rec: &mut OpRecorder, net: &Net, set: &Set, jobs: usize, stride: usize, t: usize) {
    let d = &net.dims;
    let params = ParetoParams {
        n: d.n as u32,
        poses: d.p as u32,
        round: t as u32,
        k_max: d.k_max as u32,
        jobs: jobs as u32,
        tau: d.tau as f32,
        inf_bits: f32::INFINITY.to_bits(),
        stride: stride as u32,
        n_elite: d.n_elite as u32,
        elitist: d.elitist() as u32,
        tau_w: d.tau_preference as f32,
        anchors_off: ((t + 1) * stride * d.n * d.p * 3) as u32,
        r_off: (t * stride * d.n * O) as u32,
        c_off: (t * stride * d.n * d.p * 3) as u32,
        _p0: 0,
        _p1: 0,
    };
    rec.dispatch(
        Kernel::Pareto,
        params.words(),
        &[
            &set.hist_rewards,
            &set.hist_cand,
            &set.gumbel,
            &set.info,
            &set.hist_anchors,
            &set.pout,
        ],
        jobs as u32,
    );
}

/// Round `t >= 1` of the elitist loop: each slot of the first `jobs` scenes steps from its
/// parent, round `t-1`'s row of `Y1`, `T_pred` and `r` it was refined from, by the manifest's
/// `elite_step` or `offspring_step`, in place in the history buffers (`stride` scenes per
/// round; round `t`'s rows are where the network wrote them); one dispatch for the three.
pub fn splice(rec: &mut OpRecorder, net: &Net, set: &Set, jobs: usize, stride: usize, t: usize) {
    let d = &net.dims;
    let span = d.p * 3;
    let params = SpliceParams {
        n: d.n as u32,
        span: span as u32,
        width_r: O as u32,
        jobs: jobs as u32,
        src_off: ((t - 1) * stride * d.n * span) as u32,
        src_off_r: ((t - 1) * stride * d.n * O) as u32,
        pout_row: ((t - 1) * stride) as u32,
        _p0: 0,
        dst_off: (t * stride * d.n * span) as u32,
        dst_off_r: (t * stride * d.n * O) as u32,
        elite_step: d.elite_step,
        offspring_step: d.offspring_step,
    };
    let floats = (jobs * d.n * (2 * span + O)) as u32;
    rec.dispatch(
        Kernel::Splice,
        params.words(),
        &[
            &set.hist_y1,
            &set.hist_cand,
            &set.hist_rewards,
            &set.pout,
            &set.info,
        ],
        floats.div_ceil(256),
    );
}
