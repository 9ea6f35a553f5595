//! The critic (models/README.md §5): `r = sigmoid(mlp.2(relu(mlp.0(max_p A_hat))))`.

use super::ops::{mlp2, pointwise, Mat, SIGMOID};
use super::pipelines::{Kernel, Recorder};
use super::pool::Set;
use super::Net;

/// Rewards of `jobs` jobs into `set.rewards` from `A_hat` in `set.u`.
pub fn record(rec: &mut Recorder, net: &Net, set: &Set, jobs: usize) {
    let (d, w) = (&net.dims, &net.w);
    let cands = jobs * d.n;
    pointwise(
        rec,
        Kernel::MaxPool,
        cands * d.d,
        (&set.u, 0),
        (&set.u, 0),
        (&set.pooled, 0),
        [d.p as u32, d.d as u32],
        [0.0; 4],
        [0.0; 4],
    );
    mlp2(
        rec,
        net,
        set,
        (w.critic0, w.critic2),
        cands,
        Mat::at(&set.pooled, 0, d.d),
        Mat::at(&set.ch, 0, d.dc),
        Mat::at(&set.rewards, 0, crate::manifest::O),
        SIGMOID,
    );
}
