//! The Pareto step on the device (`kernels/pareto.wgsl`): one workgroup per scene.

use super::pipelines::{Kernel, Recorder};
use super::pool::Set;
use super::Net;

/// Ranks, front, crowding, guidance, next anchors and (last round) the final pick of round `t`
/// for the first `jobs` scenes; results land in `set.pout` (`stride` scenes per round), the next
/// anchors in `set.anchors`.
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

/// Floats (u32 words) per scene and round in `set.pout`: ranks, crowding, guidance, final.
pub fn out_len(n: usize) -> usize {
    3 * n + 1
}
