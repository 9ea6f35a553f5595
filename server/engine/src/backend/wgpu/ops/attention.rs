//! The attention dispatch (`kernels/attention.wgsl`): local and shared keys and values in one
//! softmax; `by_block` where there are shared keys (`EVADRIVE_WGPU_ATTENTION=candidate` keeps
//! `main` everywhere, for A/B runs on a GPU).

use super::super::kernel_params::{AttentionParams, KernelParams};
use super::super::pipelines::{Kernel, OpRecorder};
use super::gemm::Mat;
use wgpu::Buffer;

/// Keys and values: `buf` with row stride `ld`, keys at `k_off`, values at `v_off`.
#[derive(Clone, Copy)]
pub struct Kv<'a> {
    pub buf: &'a Buffer,
    pub k_off: usize,
    pub v_off: usize,
    pub ld: usize,
}

/// Shared keys: `len` rows per scene, `scene` floats apart, scene from `rowmap[row / div]`.
#[derive(Clone, Copy)]
pub struct SharedKv<'a> {
    pub kv: Kv<'a>,
    pub len: usize,
    pub scene: usize,
    pub div: usize,
}

/// Bounds of `kernels/attention.wgsl` (`QR`, `SCORES`, `QS / QR`).
pub const ATTN_ROWS: usize = 8;
/// `by_block`'s bound on the head width (`BDH`) and on the local keys (`s`).
const BLOCK_MAX_DH: usize = 64;
const BLOCK_MAX_POSES: usize = 64;
pub const ATTN_SCORES: usize = 2816;
pub const ATTN_MAX_DH: usize = 128;

static FORCE_CANDIDATE: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
/// `EVADRIVE_WGPU_ATTENTION=candidate`, read once (as `gemm_tile` reads its variable).
static ENV_CANDIDATE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();

/// Every attention call on `main` (one workgroup per candidate), as `EVADRIVE_WGPU_ATTENTION=
/// candidate`: process-wide, for tests; recordings are cached, so set it before the backend
/// is built.
pub fn force_candidate_attention(on: bool) {
    FORCE_CANDIDATE.store(on, std::sync::atomic::Ordering::Relaxed);
}

pub struct AttnShape {
    pub rows: usize,
    pub poses: usize,
    pub heads: usize,
    pub dh: usize,
}

/// `o = concat_j softmax(Q_j K_j^T / sqrt(d_h)) V_j` with local (own `P` rows, optionally
/// causal) and shared keys in one softmax; `rows` is a multiple of `poses`.
#[allow(clippy::too_many_arguments)]
pub fn attention(
    rec: &mut OpRecorder,
    rowmap: &Buffer,
    s: &AttnShape,
    q: Mat<'_>,
    local: Option<(Kv<'_>, bool)>,
    shared: Option<SharedKv<'_>>,
    o: Mat<'_>,
) {
    let (l_on, lk, causal) = match local {
        Some((kv, c)) => (1, kv, c as u32),
        None => (
            0,
            Kv {
                buf: q.buf,
                k_off: 0,
                v_off: 0,
                ld: 0,
            },
            0,
        ),
    };
    let (sk, len, scene, div) = match shared {
        Some(s) => (s.kv, s.len, s.scene, s.div),
        None => (lk, 0, 0, 1),
    };
    // With shared keys, `by_block` (64 rows of one scene a workgroup, the scene's keys loaded
    // once per block); else `main`, whose query rows per workgroup must fit their scores.
    let by_block = shared.is_some()
        && s.dh <= BLOCK_MAX_DH
        && s.poses <= BLOCK_MAX_POSES
        && s.rows % div == 0
        && !FORCE_CANDIDATE.load(std::sync::atomic::Ordering::Relaxed)
        && !*ENV_CANDIDATE
            .get_or_init(|| std::env::var("EVADRIVE_WGPU_ATTENTION").as_deref() == Ok("candidate"));
    let width = l_on as usize * s.poses + len;
    let qr = s.poses.min(ATTN_ROWS).min(ATTN_SCORES / width.max(1));
    assert!(
        qr >= 1 && s.dh <= ATTN_MAX_DH,
        "attention shape beyond the kernel's bounds"
    );
    let params = AttentionParams {
        rows: s.rows as u32,
        poses: s.poses as u32,
        heads: s.heads as u32,
        dh: s.dh as u32,
        q_off: q.off,
        q_ld: q.ld,
        o_off: o.off,
        o_ld: o.ld,
        l_on,
        l_k_off: lk.k_off as u32,
        l_v_off: lk.v_off as u32,
        l_ld: lk.ld as u32,
        causal,
        s_len: len as u32,
        s_k_off: sk.k_off as u32,
        s_v_off: sk.v_off as u32,
        s_ld: sk.ld as u32,
        s_scene: scene as u32,
        map_div: div as u32,
        scale: 1.0 / (s.dh as f32).sqrt(),
        qr: qr as u32,
        _p0: 0,
        _p1: 0,
        _p2: 0,
    };
    let (kernel, groups) = if by_block {
        (
            Kernel::AttentionBlock,
            (s.rows / div) * div.div_ceil(64) * s.heads,
        )
    } else {
        (
            Kernel::Attention,
            (s.rows / s.poses) * s.poses.div_ceil(qr) * s.heads,
        )
    };
    rec.dispatch(
        kernel,
        params.words(),
        &[q.buf, lk.buf, sk.buf, rowmap, o.buf],
        groups as u32,
    );
}
