//! The uniform parameter block of every WGSL kernel (`struct Params` in `kernels/*.wgsl`),
//! defined once here: field for field as the WGSL declares it, so a dispatch names what it sets
//! instead of counting positions. The test below holds each struct's size to its WGSL twin's.

use bytemuck::{Pod, Zeroable};

/// A kernel's `Params`, uploaded as its bytes (the recorder takes 32-bit words).
pub trait KernelParams: Pod {
    fn words(&self) -> Vec<u32> {
        bytemuck::cast_slice(std::slice::from_ref(self)).to_vec()
    }
}

/// Split-K (`GemmParams::k_split`): the most slices a product is cut into; the split
/// product's buffer (`pool::Set::ffn_part`) is sized for it, `ops::split_k` picks the count.
pub const SPLIT_K: u32 = 4;

/// `kernels/gemm_common.wgsl` (`gemm.wgsl`, `gemm128.wgsl`): the flags are `ops::gemm`'s.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub struct GemmParams {
    pub rows: u32,
    pub k: u32,
    pub n: u32,
    pub flags: u32,
    pub a_off: u32,
    pub a_ld: u32,
    pub a_grp: u32,
    pub a_gs: u32,
    pub c_off: u32,
    pub c_ld: u32,
    pub c_grp: u32,
    pub c_gs: u32,
    pub w_off: u32,
    pub b_off: u32,
    pub x_off: u32,
    pub x_div: u32,
    pub x_mod: u32,
    pub tiles_n: u32,
    pub pos_off: u32,
    pub pos_mod: u32,
    /// LN: gamma and beta (weights buffer), eps; POOL: rows pooled; WT: where LN(A) goes.
    pub ln_g: u32,
    pub ln_b: u32,
    pub eps: f32,
    pub pool: u32,
    pub wt_off: u32,
    pub wt_ld: u32,
    /// ZOUT: the noise at `extra[e_off + r 3 + c]`; EMBED3 (ZOUT): `W^T [3, k]` and bias, and
    /// (EMBED3) the per-scene vectors in extra.
    pub e_off: u32,
    pub e3_w: u32,
    pub e3_b: u32,
    pub e3_x: u32,
    /// LN only in the column tiles before `ln_cols` (0: all).
    pub ln_cols: u32,
    /// Split-K: `k`'s per slice (0: unsplit) and the floats between the slices of C; the
    /// slices of A to add and the floats between them.
    pub k_split: u32,
    pub c_zs: u32,
    pub a_nz: u32,
    pub a_zs: u32,
    pub _p1: u32,
    /// DECODE / EMBED3: pose offset and scale; ZOUT: `(c_a, c_s)`.
    pub f0: [f32; 4],
    pub f1: [f32; 4],
}

/// `kernels/attention.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub struct AttentionParams {
    pub rows: u32,
    pub poses: u32,
    pub heads: u32,
    pub dh: u32,
    pub q_off: u32,
    pub q_ld: u32,
    pub o_off: u32,
    pub o_ld: u32,
    pub l_on: u32,
    pub l_k_off: u32,
    pub l_v_off: u32,
    pub l_ld: u32,
    pub causal: u32,
    pub s_len: u32,
    pub s_k_off: u32,
    pub s_v_off: u32,
    pub s_ld: u32,
    pub s_scene: u32,
    pub map_div: u32,
    pub scale: f32,
    pub qr: u32,
    pub _p0: u32,
    pub _p1: u32,
    pub _p2: u32,
}

/// `kernels/layernorm.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub struct LayerNormParams {
    pub rows: u32,
    pub d: u32,
    pub x_off: u32,
    pub y_off: u32,
    pub g_off: u32,
    pub b_off: u32,
    pub eps: f32,
    pub _p0: u32,
}

/// `kernels/pointwise.wgsl` (every entry point: pose maps, max-pool, ...).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub struct PointwiseParams {
    pub n: u32,
    pub a_off: u32,
    pub b_off: u32,
    pub y_off: u32,
    pub i0: u32,
    pub i1: u32,
    pub _p0: u32,
    pub _p1: u32,
    pub f0: [f32; 4],
    pub f1: [f32; 4],
}

/// `kernels/pareto.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub struct ParetoParams {
    pub n: u32,
    pub poses: u32,
    pub round: u32,
    pub k_max: u32,
    /// Scenes this round.
    pub jobs: u32,
    pub tau: f32,
    /// `+inf` from the host (a WGSL constant cannot be infinite).
    pub inf_bits: u32,
    /// Scenes per round in `pout` (the chunk's).
    pub stride: u32,
    /// `E` (0 in the paper loop).
    pub n_elite: u32,
    /// 1 for the elitist loop.
    pub elitist: u32,
    /// `tau_preference`.
    pub tau_w: f32,
    /// Where the next anchors go in `anchors` (round `t + 1`'s first float).
    pub anchors_off: u32,
    /// The round's first float of the rewards and the candidates (their history rows).
    pub r_off: u32,
    pub c_off: u32,
    pub _p0: u32,
    pub _p1: u32,
}

/// `kernels/splice.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub struct SpliceParams {
    pub n: u32,
    pub span: u32,
    pub width_r: u32,
    pub jobs: u32,
    /// Round `t-1`'s first float in the pose histories (`src_off_r`: the rewards').
    pub src_off: u32,
    pub src_off_r: u32,
    /// `(t-1) * stride`, the first Pareto output row of round `t-1`.
    pub pout_row: u32,
    pub _p0: u32,
    /// Round `t`'s first float in the pose histories (`dst_off_r`: the rewards').
    pub dst_off: u32,
    pub dst_off_r: u32,
    /// The manifest's steps of the elite slots and of the guidance-refined slots.
    pub elite_step: f32,
    pub offspring_step: f32,
}

/// `kernels/rows.wgsl`: `count` slots of `width` floats per job, from slot `src_first` of
/// `src_n` per job at float `src_off` to slot `dst_first` of `dst_n` at `dst_off`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub struct RowsParams {
    pub jobs: u32,
    pub count: u32,
    pub width: u32,
    pub _p0: u32,
    pub src_off: u32,
    pub src_n: u32,
    pub src_first: u32,
    pub _p1: u32,
    pub dst_off: u32,
    pub dst_n: u32,
    pub dst_first: u32,
    pub _p2: u32,
}

/// `kernels/gate.wgsl`: gated dispatches `[first, first + count)`; open iff one of the `jobs`
/// scenes' Pareto outputs from row `pout_row` on (`n` candidates) has `E' < n_elite`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub struct GateParams {
    pub first: u32,
    pub count: u32,
    pub pout_row: u32,
    pub jobs: u32,
    pub n: u32,
    pub n_elite: u32,
    pub _p0: u32,
    pub _p1: u32,
}

/// `kernels/gather.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub struct GatherParams {
    /// Invocations: rows x points.
    pub n: u32,
    pub q: u32,
    pub c: u32,
    pub h: u32,
    pub w: u32,
    pub ph: u32,
    pub pw: u32,
    pub f0: u32,
    pub df: u32,
    /// Floats per output row (`Shape::gather_row`).
    pub ld: u32,
    /// The first float of `T_pred` in its buffer.
    pub t_off: u32,
    /// Rows per job (`N P`): `rowmap[r / map_div]` is a row's scene.
    pub map_div: u32,
    /// The points `[Q, 2]` at this float of the weights buffer.
    pub pts_off: u32,
    /// Floats of one scene's image features (`L D_f`).
    pub img_len: u32,
    pub _p0: u32,
    pub _p1: u32,
    /// `(x0, y0, cell, 0)`.
    pub grid: [f32; 4],
    pub off: [f32; 4],
    pub scale: [f32; 4],
}

impl KernelParams for GemmParams {}
impl KernelParams for GatherParams {}
impl KernelParams for AttentionParams {}
impl KernelParams for LayerNormParams {}
impl KernelParams for PointwiseParams {}
impl KernelParams for ParetoParams {}
impl KernelParams for SpliceParams {}
impl KernelParams for RowsParams {}
impl KernelParams for GateParams {}

#[cfg(test)]
mod tests {
    use super::*;

    /// Size and field count of the `struct Params` in a WGSL source under the uniform layout
    /// rules (scalars 4 bytes, `vec4<f32>` 16 bytes aligned to 16; size rounded to 16).
    fn wgsl_params(src: &str) -> (usize, usize) {
        let start = src.find("struct Params {").expect("a struct Params");
        let body = &src[start + "struct Params {".len()..];
        let body = &body[..body.find('}').expect("the struct's end")];
        let (mut size, mut fields) = (0usize, 0usize);
        for line in body.lines() {
            let line = line.split("//").next().unwrap_or("");
            for field in line.split(',') {
                let Some((_, ty)) = field.split_once(':') else {
                    continue;
                };
                let (bytes, align) = match ty.trim() {
                    "u32" | "f32" | "i32" => (4, 4),
                    "vec4<f32>" | "vec4<u32>" => (16, 16),
                    other => panic!("a Params field of type {other}"),
                };
                size = size.next_multiple_of(align) + bytes;
                fields += 1;
            }
        }
        (size.next_multiple_of(16), fields)
    }

    fn check<T: KernelParams>(file: &str, src: &str, fields: usize) {
        let (size, n) = wgsl_params(src);
        assert_eq!(size, std::mem::size_of::<T>(), "{file}: size of Params");
        assert_eq!(n, fields, "{file}: fields of Params");
    }

    #[test]
    fn every_params_struct_matches_its_wgsl_twin() {
        let k = |f: &str| match f {
            "gemm_common" => include_str!("kernels/gemm_common.wgsl"),
            "attention" => include_str!("kernels/attention.wgsl"),
            "layernorm" => include_str!("kernels/layernorm.wgsl"),
            "pointwise" => include_str!("kernels/pointwise.wgsl"),
            "pareto" => include_str!("kernels/pareto.wgsl"),
            "splice" => include_str!("kernels/splice.wgsl"),
            "gather" => include_str!("kernels/gather.wgsl"),
            "rows" => include_str!("kernels/rows.wgsl"),
            "gate" => include_str!("kernels/gate.wgsl"),
            _ => unreachable!(),
        };
        // Rust fields (an array of 4 floats is one WGSL vec4).
        check::<GemmParams>("gemm_common", k("gemm_common"), 38);
        check::<AttentionParams>("attention", k("attention"), 24);
        check::<LayerNormParams>("layernorm", k("layernorm"), 8);
        check::<PointwiseParams>("pointwise", k("pointwise"), 10);
        check::<ParetoParams>("pareto", k("pareto"), 16);
        check::<SpliceParams>("splice", k("splice"), 12);
        check::<GatherParams>("gather", k("gather"), 19);
        check::<RowsParams>("rows", k("rows"), 12);
        check::<GateParams>("gate", k("gate"), 8);
    }
}
