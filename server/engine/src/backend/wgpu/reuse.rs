//! The device loop's elitist rounds that skip the elite copies (models/README.md §6: with
//! `elite_step` 0 the splice overwrites slots `n < E'_{t-1}` with exact copies of round
//! `t-1`'s elites, so the network's rows there are never read). `E'` of each scene is known
//! only on the device (the Pareto step writes it), and it is `n_elite` but for a scene whose
//! front is smaller, so a round runs in two passes over compact rows:
//! - dense: slots `[n_elite, N)` of every running scene, always;
//! - spill: slots `[0, n_elite)`, its dispatches indirect behind a gate (`kernels/gate.wgsl`)
//!   that opens only where some running scene has `E'_{t-1} < n_elite`. Slots `n < E'` it
//!   computes are overwritten by the splice anyway.
//!
//! Each pass gathers its slots' anchors and noise into compact rows (`kernels/rows.wgsl`), runs
//! the network on them into the set's scratch outputs and scatters those to the slots' rows of
//! the histories. A candidate's rows do not depend on which others run with it, so the
//! answers are those of the one full pass, bit for bit.

use super::kernel_params::{GateParams, KernelParams, RowsParams};
use super::pipelines::{Kernel, OpRecorder};
use super::pool::Set;
use super::{record_round, Dims, Net, RoundOut};
use crate::loop_params::LoopParams;
use crate::manifest::O;
use crate::types::SceneResult;
use std::ops::Range;

/// The slots round `t` may leave to the splice's elite copies (0: it runs the full pass).
pub fn elite_slots(d: &Dims, params: &LoopParams, t: usize) -> usize {
    let copies = d.elitist() && d.elite_step == 0.0 && params.reuse_elites;
    if t > 0 && copies {
        d.n_elite.min(d.n)
    } else {
        0
    }
}

/// The network of round `t` for the first `jobs` scenes (`stride` per round in the
/// histories), into round `t`'s rows of the histories: one full pass, or where the round
/// reuses elites, the dense pass and then the gated spill.
pub fn record(
    rec: &mut OpRecorder,
    net: &Net,
    set: &Set,
    params: &LoopParams,
    (jobs, stride, t): (usize, usize, usize),
) {
    let d = &net.dims;
    let ne = elite_slots(d, params, t);
    if ne == 0 {
        let span = d.n * d.p * 3;
        let out = RoundOut::history(set, d, t, stride);
        let anchors = (&set.hist_anchors, t * stride * span);
        let (eps, ct) = (t * stride * span, t * stride * d.d);
        record_round(rec, net, set, (jobs, d.n), eps, ct, anchors, out);
        return;
    }
    if ne < d.n {
        pass(rec, net, set, (jobs, stride, t), ne..d.n);
    }
    let gate = GateParams {
        pout_row: ((t - 1) * stride) as u32,
        jobs: jobs as u32,
        n: d.n as u32,
        n_elite: ne as u32,
        ..Default::default()
    };
    rec.open_gate(gate, &set.pout);
    pass(rec, net, set, (jobs, stride, t), 0..ne);
    rec.close_gate();
}

/// The network on `slots` of each job, through compact rows.
fn pass(
    rec: &mut OpRecorder,
    net: &Net,
    set: &Set,
    (jobs, stride, t): (usize, usize, usize),
    slots: Range<usize>,
) {
    let d = &net.dims;
    let (n, pose, count) = (d.n, d.p * 3, slots.len());
    let span = n * pose;
    // Round t's first float in the pose histories and the noise; the compact noise goes to
    // round t-1's rows of `set.eps`, which nothing reads again.
    let (hist, eps) = (t * stride * span, (t - 1) * stride * span);
    let rows = |src: (usize, usize, usize), dst: (usize, usize, usize), width: usize| RowsParams {
        jobs: jobs as u32,
        count: count as u32,
        width: width as u32,
        src_off: src.0 as u32,
        src_n: src.1 as u32,
        src_first: src.2 as u32,
        dst_off: dst.0 as u32,
        dst_n: dst.1 as u32,
        dst_first: dst.2 as u32,
        ..Default::default()
    };
    let groups = |width: usize| ((jobs * count * width) as u32).div_ceil(256);
    let (strided, compact) = ((hist, n, slots.start), (0, count, 0));
    let p = rows(strided, compact, pose).words();
    rec.dispatch(
        Kernel::Rows,
        p,
        &[&set.hist_anchors, &set.anchors],
        groups(pose),
    );
    let p = rows(strided, (eps, count, 0), pose).words();
    rec.dispatch(Kernel::RowsWithin, p, &[&set.eps], groups(pose));
    record_round(
        rec,
        net,
        set,
        (jobs, count),
        eps,
        t * stride * d.d,
        (&set.anchors, 0),
        RoundOut::scratch(set),
    );
    let back = rows(compact, strided, pose).words();
    rec.dispatch(
        Kernel::Rows,
        back.clone(),
        &[&set.y1, &set.hist_y1],
        groups(pose),
    );
    rec.dispatch(
        Kernel::Rows,
        back,
        &[&set.cand, &set.hist_cand],
        groups(pose),
    );
    let r = rows(compact, (t * stride * n * O, n, slots.start), O).words();
    rec.dispatch(
        Kernel::Rows,
        r,
        &[&set.rewards, &set.hist_rewards],
        groups(O),
    );
}

/// Candidates the network ran for in a chunk whose scenes (in the chunk's order, K
/// descending) got `results`: the spill of round `t` ran where its gate opened, which the
/// read-back `E'` of round `t-1` tells.
pub fn candidates_run(d: &Dims, params: &LoopParams, results: &[SceneResult]) -> u64 {
    let rounds = results.first().map_or(0, |r| r.rounds.len());
    let mut total = 0;
    for t in 0..rounds {
        let running: Vec<&SceneResult> = results.iter().filter(|r| r.rounds.len() > t).collect();
        let ne = elite_slots(d, params, t);
        let spill = ne > 0 && running.iter().any(|r| r.rounds[t - 1].elites.len() < ne);
        let per = if ne == 0 || spill { d.n } else { d.n - ne };
        total += (running.len() * per) as u64;
    }
    total
}
