use super::{add_block, to_bf16, PackedB, AVX_MR};
use std::arch::x86_64::*;

/// `MR` rows by two panels (32 columns) of `dst += A B` over the whole padded inner dimension.
#[inline(always)]
unsafe fn block<const MR: usize>(
    a: *const u16,
    kp: usize,
    b0: *const u16,
    b1: *const u16,
    acc: &mut [[__m512; 2]; MR],
) {
    for q in 0..kp / 2 {
        let v0 = _mm512_loadu_si512(b0.add(q * 32) as *const __m512i);
        let v1 = _mm512_loadu_si512(b1.add(q * 32) as *const __m512i);
        let (v0, v1) = (
            std::mem::transmute::<__m512i, __m512bh>(v0),
            std::mem::transmute::<__m512i, __m512bh>(v1),
        );
        for (r, row) in acc.iter_mut().enumerate() {
            let pair = (a.add(r * kp + 2 * q) as *const i32).read_unaligned();
            let av = std::mem::transmute::<__m512i, __m512bh>(_mm512_set1_epi32(pair));
            row[0] = _mm512_dpbf16_ps(row[0], av, v0);
            row[1] = _mm512_dpbf16_ps(row[1], av, v1);
        }
    }
}

#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn rows<const MR: usize>(
    dst: &mut [f32],
    ds: usize,
    a: &[u16],
    i0: usize,
    b: &PackedB,
    p: usize,
) {
    let (kp, ps) = (b.kp, b.panel_stride());
    let mut acc = [[_mm512_setzero_ps(); 2]; MR];
    let bp = b.data.as_ptr().add(p * ps);
    block::<MR>(a.as_ptr().add(i0 * kp), kp, bp, bp.add(ps), &mut acc);
    let mut out = [0f32; 16 * AVX_MR];
    for half in 0..2 {
        for (r, row) in acc.iter().enumerate() {
            _mm512_storeu_ps(out.as_mut_ptr().add(r * 16), row[half]);
        }
        add_block(dst, ds, i0, MR, (p + half) * 16, b.n, &out);
    }
}

/// # Safety
/// AVX512F and AVX512-BF16 must be present; `a` is `[m, kp]` bfloat16.
pub unsafe fn gemm(dst: &mut [f32], ds: usize, a: &[u16], m: usize, b: &PackedB) {
    assert!(a.len() >= m * b.kp);
    for p in (0..b.np / 16).step_by(2) {
        if p * 16 >= b.n {
            break;
        }
        let mut i0 = 0;
        while i0 + AVX_MR <= m {
            rows::<AVX_MR>(dst, ds, a, i0, b, p);
            i0 += AVX_MR;
        }
        match m - i0 {
            0 => {}
            1 => rows::<1>(dst, ds, a, i0, b, p),
            2 => rows::<2>(dst, ds, a, i0, b, p),
            3 => rows::<3>(dst, ds, a, i0, b, p),
            4 => rows::<4>(dst, ds, a, i0, b, p),
            5 => rows::<5>(dst, ds, a, i0, b, p),
            6 => rows::<6>(dst, ds, a, i0, b, p),
            _ => rows::<7>(dst, ds, a, i0, b, p),
        }
    }
}

/// `x [m, k]` (row stride `rs`) in bfloat16, row stride `kp`, zero-padded to `mp` rows: the
/// activations of every hardware kernel's product, 16 at a time by `vcvtneps2bf16` (round to
/// nearest even as [`to_bf16`]; the instruction flushes denormals to zero), the row's last
/// `k % 16` by [`to_bf16`]. A column always takes the same path, so rows stay independent.
///
/// # Safety
/// AVX512F and AVX512-BF16 must be present.
#[target_feature(enable = "avx512f,avx512bf16")]
pub unsafe fn pack_a(x: &[f32], m: usize, k: usize, rs: usize, mp: usize, kp: usize) -> Vec<u16> {
    assert!(m == 0 || (m - 1) * rs + k <= x.len());
    let mut a = vec![0u16; mp * kp];
    let body = k / 16 * 16;
    for i in 0..m {
        let (src, dst) = (&x[i * rs..i * rs + k], &mut a[i * kp..i * kp + k]);
        for c in (0..body).step_by(16) {
            let h = _mm512_cvtneps_pbh(_mm512_loadu_ps(src.as_ptr().add(c)));
            _mm256_storeu_si256(
                dst.as_mut_ptr().add(c) as *mut __m256i,
                std::mem::transmute::<__m256bh, __m256i>(h),
            );
        }
        for (d, &s) in dst[body..].iter_mut().zip(&src[body..]) {
            *d = to_bf16(s);
        }
    }
    a
}
