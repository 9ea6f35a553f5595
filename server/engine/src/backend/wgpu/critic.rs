//! The critic (models/README.md §5):
//! `r = sigmoid(mlp.2(relu(mlp.0(max_p A_hat) + pref_embed(wbar))))`, the per-scene
//! `pref_embed(wbar)` computed on the host (`set.cpref`); the max-pool runs in `mlp.0`'s A
//! prologue.

use super::ops::{gemm_pro, linear, Extra, Mat, Prologue, RELU, SIGMOID};
use super::pipelines::OpRecorder;
use super::pool::Set;
use super::Net;

/// Rewards of `jobs` jobs into `rewards` (a buffer and the float of the first job) from `A_hat`
/// in `set.normed`.
pub fn record(
    rec: &mut OpRecorder,
    net: &Net,
    set: &Set,
    jobs: usize,
    rewards: (&wgpu::Buffer, usize),
) {
    let (d, w) = (&net.dims, &net.w);
    let cands = jobs * d.n;
    gemm_pro(
        rec,
        &w.buf,
        &set.rowmap,
        w.critic0,
        cands,
        Mat::at(&set.normed, 0, d.d),
        Mat::at(&set.critic_hidden, 0, d.dc),
        RELU,
        Extra::PerScene {
            buf: &set.cpref,
            off: 0,
            div: d.n as u32,
        },
        Prologue {
            pool: Some(d.p),
            ..Default::default()
        },
    );
    linear(
        rec,
        net,
        set,
        w.critic2,
        cands,
        Mat::at(&set.critic_hidden, 0, d.dc),
        Mat::at(rewards.0, rewards.1, crate::manifest::O),
        SIGMOID,
    );
}
