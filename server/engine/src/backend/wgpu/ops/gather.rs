//! The gather critic's reads (`kernels/gather.wgsl`, models/README.md §5b).

use super::super::kernel_params::{GatherParams, KernelParams};
use super::super::pipelines::{Kernel, OpRecorder};
use super::super::Dims;
use crate::manifest::Gather;
use wgpu::Buffer;

/// The reads and normalised poses of `jobs` jobs' candidate rows (`n` candidates a job), `T_pred` (metric) at float
/// `t_off` of `traj`, each job's scene by `rowmap` into its image features in `image`: into
/// `rows` (`[R, Dims::gather_row]`) and `norms` (`[R, 3]`), from their start.
#[allow(clippy::too_many_arguments)]
pub fn gather(
    rec: &mut OpRecorder,
    d: &Dims,
    g: &Gather,
    (jobs, cands): (usize, usize),
    (traj, t_off): (&Buffer, usize),
    image: &Buffer,
    weights: &Buffer,
    points: u32,
    rowmap: &Buffer,
    rows: &Buffer,
    norms: &Buffer,
) {
    let n = jobs * cands * d.p * g.q();
    let params = GatherParams {
        n: n as u32,
        q: g.q() as u32,
        c: g.channels as u32,
        h: g.rows as u32,
        w: g.cols as u32,
        ph: g.patch[0] as u32,
        pw: g.patch[1] as u32,
        f0: g.feature_offset as u32,
        df: d.df as u32,
        ld: d.gather_row() as u32,
        t_off: t_off as u32,
        map_div: (cands * d.p) as u32,
        pts_off: points,
        img_len: (d.l * d.df) as u32,
        _p0: 0,
        _p1: 0,
        grid: [g.origin[0] as f32, g.origin[1] as f32, g.cell as f32, 0.0],
        off: d.pose_offset_v4(),
        scale: d.pose_scale_v4(),
    };
    rec.dispatch(
        Kernel::Gather,
        params.words(),
        &[traj, image, weights, rowmap, rows, norms],
        (n as u32).div_ceil(256),
    );
}
