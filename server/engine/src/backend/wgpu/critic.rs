//! The critic (models/README.md §5):
//! `r = sigmoid(mlp.2(relu(mlp.0(max_p A_hat) + pref_embed(wbar))))`, the per-scene
//! `pref_embed(wbar)` computed on the host (`set.cpref`); the max-pool runs in `mlp.0`'s A
//! prologue.
//!
//! With the gather critic (format 4, §5b) the hidden layer also adds
//! `gather.out(v^g) + gather.traj(f)`: `kernels/gather.wgsl` reads the scene's raster (straight
//! from its image features) around each of the network's candidate poses (`T_pred` before
//! the loop's splice) into rows `[g ; norm(T_pred[n, p]) ; 0...]`; one product per pose
//! (`[gather.weight[p] | pose_embed]`, bias `pose_embed.bias + time_embed[p]`, ReLU) gives
//! `relu(e)`, `gather.mlp` with ReLU, then `critic_hidden` is built in three products:
//! `gather.traj`'s pose columns on `norm(T_pred[n])` plus the host's per-scene vector
//! (`pref_embed(wbar)` and `gather.traj`'s history and ego columns, in `set.cpref`), plus
//! `gather.out` of the max over poses (pool prologue), plus `mlp.0` of the max-pooled
//! `A_hat`, then the ReLU. The sums run in another order than the contract's
//! `(mlp.0 v + pref) + (out + traj)`: float32 roundings, far inside §9's tolerance.

use super::ops::{gather, gemm, gemm_pro, linear, Extra, Mat, Prologue, ACCUMULATE, RELU, SIGMOID};
use super::pipelines::OpRecorder;
use super::pool::Set;
use super::Net;

/// Rewards of `jobs` jobs of `n` candidates each into `rewards` (a buffer and the float of the first job) from `A_hat`
/// in `set.normed` and, for the gather critic, the candidates `T_pred` in `cand`.
pub fn record(
    rec: &mut OpRecorder,
    net: &Net,
    set: &Set,
    jobs: usize,
    n: usize,
    cand: (&wgpu::Buffer, usize),
    rewards: (&wgpu::Buffer, usize),
) {
    let (d, w) = (&net.dims, &net.w);
    let cands = jobs * n;
    let pool = Prologue {
        pool: Some(d.p),
        ..Default::default()
    };
    let (flags, extra) = match (&d.gather, &w.gather) {
        (Some(g), Some(gw)) => {
            let (p, dc, row) = (d.p, d.dc, d.gather_row());
            gather(
                rec,
                d,
                g,
                (jobs, n),
                cand,
                &set.image,
                &w.buf,
                gw.points,
                &set.rowmap,
                &set.gather_rows,
                &set.gather_norm,
            );
            for (pi, &lin) in gw.pose.iter().enumerate() {
                linear(
                    rec,
                    net,
                    set,
                    lin,
                    cands,
                    Mat::at(&set.gather_rows, pi * row, p * row),
                    Mat::at(&set.gather_e, pi * dc, p * dc),
                    RELU,
                );
            }
            linear(
                rec,
                net,
                set,
                gw.mlp,
                cands * p,
                Mat::at(&set.gather_e, 0, dc),
                Mat::at(&set.gather_m, 0, dc),
                RELU,
            );
            gemm(
                rec,
                &w.buf,
                &set.rowmap,
                gw.traj,
                cands,
                Mat::at(&set.gather_norm, 0, 3 * p),
                Mat::at(&set.critic_hidden, 0, dc),
                0,
                Extra::PerScene {
                    buf: &set.cpref,
                    off: 0,
                    div: n as u32,
                },
            );
            gemm_pro(
                rec,
                &w.buf,
                &set.rowmap,
                gw.out,
                cands,
                Mat::at(&set.gather_m, 0, dc),
                Mat::at(&set.critic_hidden, 0, dc),
                ACCUMULATE,
                Extra::None,
                pool,
            );
            (RELU | ACCUMULATE, Extra::None)
        }
        _ => (
            RELU,
            Extra::PerScene {
                buf: &set.cpref,
                off: 0,
                div: n as u32,
            },
        ),
    };
    gemm_pro(
        rec,
        &w.buf,
        &set.rowmap,
        w.critic0,
        cands,
        Mat::at(&set.normed, 0, d.d),
        Mat::at(&set.critic_hidden, 0, d.dc),
        flags,
        extra,
        pool,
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
