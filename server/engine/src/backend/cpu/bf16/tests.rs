use super::*;

#[test]
fn rounding() {
    assert_eq!(to_bf16(1.0), 0x3f80);
    // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties to even (1).
    assert_eq!(to_bf16(1.0 + 1.0 / 256.0), 0x3f80);
    assert_eq!(to_bf16(1.0 + 3.0 / 256.0), 0x3f82);
    assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
    assert_eq!(from_bf16(to_bf16(f32::INFINITY)), f32::INFINITY);
    assert_eq!(from_bf16(to_bf16(-2.5)), -2.5);
}

#[test]
fn fallback_order() {
    assert_eq!(Isa::F32.or_fallback(), Isa::F32);
    assert_eq!(Isa::Emulated.or_fallback(), Isa::Emulated);
    let amx = Isa::Amx.or_fallback();
    assert!(amx.available());
    let avx = Isa::Avx512Bf16.or_fallback();
    assert!(avx == Isa::Avx512Bf16 || avx == Isa::F32);
    assert_eq!(avx == Isa::Avx512Bf16, caps().avx512bf16);
}

fn kernels() -> Vec<Isa> {
    let mut v = vec![Isa::Emulated];
    for isa in [Isa::Amx, Isa::Avx512Bf16] {
        if isa.available() {
            v.push(isa);
        } else {
            eprintln!(
                "*** SKIPPED the {} kernel: {} ***",
                isa.label(),
                if isa == Isa::Amx {
                    caps().amx_note
                } else {
                    "the CPU has no AVX512-BF16"
                }
            );
        }
    }
    v
}

fn values(n: usize, salt: u64) -> Vec<f32> {
    let mut s = salt.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
        })
        .collect()
}

/// The head's layer shapes (paper: 128 query rows per block, d = 256, F = 1024, fused
/// `[k; v]` and `[q; k; v]`, the critic's 16 rows) and odd ones, against float64.
///
/// Tolerances, with `S = sum_k |a_k b_k|` over float32 inputs and `u = 2^-24`:
/// against float64 on the bfloat16-rounded inputs, `(k_pad + 2) u (S + |c0|)` (float32
/// accumulation only); against float64 on the float32 inputs, `2^-8 (1 + 2^-8) S` more (one
/// bfloat16 rounding of each factor, relative error at most `2^-9` each).
#[test]
fn gemm_against_f64() {
    let shapes = [
        (128, 256, 256),
        (128, 256, 512),
        (128, 256, 768),
        (128, 256, 1024),
        (128, 1024, 256),
        (16, 256, 256),
        (1, 17, 5),
        (7, 33, 31),
        (33, 257, 47),
        (45, 100, 70),
        (3, 64, 16),
    ];
    for isa in kernels() {
        for (si, &(m, k, n)) in shapes.iter().enumerate() {
            let x = values(m * k, 1 + si as u64);
            let w = values(n * k, 100 + si as u64);
            let c0 = values(m * n, 200 + si as u64);
            let b = PackedB::from_weight(&w, k, n, isa).unwrap();
            let mut c = c0.clone();
            gemm(&mut c, n, &x, m, k, &b);
            let kp = round_up(k, KPAD) as f64;
            let u = 2f64.powi(-24);
            let mut worst = 0.0f64;
            for i in 0..m {
                for j in 0..n {
                    let (mut exact_r, mut exact, mut s) = (0.0f64, 0.0f64, 0.0f64);
                    for kk in 0..k {
                        let (a, bw) = (x[i * k + kk], w[j * k + kk]);
                        let (ar, br) = (from_bf16(to_bf16(a)), from_bf16(to_bf16(bw)));
                        exact_r += ar as f64 * br as f64;
                        exact += a as f64 * bw as f64;
                        s += (a as f64 * bw as f64).abs();
                    }
                    let got = c[i * n + j] as f64;
                    let c0v = c0[i * n + j] as f64;
                    let acc_tol = (kp + 2.0) * u * (s + c0v.abs());
                    let err_r = (got - (c0v + exact_r)).abs();
                    assert!(
                        err_r <= acc_tol,
                        "{} {m}x{k}x{n} ({i},{j}): {err_r:e} > {acc_tol:e} (rounded inputs)",
                        isa.label()
                    );
                    let tol = acc_tol + 2f64.powi(-8) * (1.0 + 2f64.powi(-8)) * s;
                    let err = (got - (c0v + exact)).abs();
                    assert!(
                        err <= tol,
                        "{} {m}x{k}x{n} ({i},{j}): {err:e} > {tol:e}",
                        isa.label()
                    );
                    worst = worst.max(err / s.max(1e-30));
                }
            }
            eprintln!(
                "{} {m}x{k}x{n}: worst |err| / sum|ab| {worst:.2e}",
                isa.label()
            );
        }
    }
}

/// A row's result does not depend on the other rows or its position (the batch), and
/// repeats bit for bit.
#[test]
fn gemm_rows_independent_and_deterministic() {
    let (m, k, n) = (70, 256, 96);
    let x = values(m * k, 5);
    let w = values(n * k, 6);
    for isa in kernels() {
        let b = PackedB::from_weight(&w, k, n, isa).unwrap();
        let mut all = vec![0.0f32; m * n];
        gemm(&mut all, n, &x, m, k, &b);
        let mut again = vec![0.0f32; m * n];
        gemm(&mut again, n, &x, m, k, &b);
        assert_eq!(all, again, "{}: not deterministic", isa.label());
        for i in [0, 1, 31, 32, 33, 69] {
            let mut one = vec![0.0f32; n];
            gemm(&mut one, n, &x[i * k..(i + 1) * k], 1, k, &b);
            assert_eq!(one, all[i * n..(i + 1) * n], "{} row {i}", isa.label());
        }
        // Rows read through a stride (a column block of a wider buffer).
        let mut wide = vec![0.0f32; m * (k + 9)];
        for i in 0..m {
            wide[i * (k + 9)..i * (k + 9) + k].copy_from_slice(&x[i * k..(i + 1) * k]);
        }
        let mut strided = vec![0.0f32; m * n];
        gemm(&mut strided, n, &wide, m, k + 9, &b);
        assert_eq!(strided, all, "{}: strided rows", isa.label());
    }
}

/// The hardware kernels against the emulation: the same arithmetic is intended (pairs,
/// odd product first); bit equality is reported, closeness asserted.
#[test]
fn hardware_vs_emulated() {
    let (m, k, n) = (64, 256, 64);
    let x = values(m * k, 8);
    let w = values(n * k, 9);
    let emu = PackedB::from_weight(&w, k, n, Isa::Emulated).unwrap();
    let mut want = vec![0.0f32; m * n];
    gemm(&mut want, n, &x, m, k, &emu);
    for isa in kernels().into_iter().filter(|&i| i != Isa::Emulated) {
        let b = PackedB::from_weight(&w, k, n, isa).unwrap();
        let mut got = vec![0.0f32; m * n];
        gemm(&mut got, n, &x, m, k, &b);
        let same = got.iter().zip(&want).filter(|(a, b)| a == b).count();
        eprintln!(
            "{}: {same}/{} outputs bit-identical to the emulation",
            isa.label(),
            m * n
        );
        // Bits may differ (AMX's internal order is not specified) but not values: both sum the
        // same bf16 products in float32, |x|, |w| <= 1, so each is within (k + 2) u k of exact
        // (u = EPSILON / 2), and they are within twice that of each other.
        let bound = (k as f32 + 2.0) * f32::EPSILON * k as f32;
        let worst = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(
            worst <= bound,
            "{}: worst difference {worst} > {bound}",
            isa.label()
        );
    }
}

/// The vectorised activation rounding (`vcvtneps2bf16`) is the scalar one, bit for bit, on
/// normal numbers, ties, infinities and NaN, for every k (vector body and scalar tail).
#[cfg(target_arch = "x86_64")]
#[test]
fn vector_rounding_is_the_scalar_rounding() {
    if !caps().avx512bf16 {
        eprintln!("*** SKIPPED: the CPU has no AVX512-BF16 ***");
        return;
    }
    let mut x: Vec<f32> = (0..40 * 67u32)
        .map(|i| f32::from_bits(0x3f80_0000 ^ i.wrapping_mul(2_654_435_761) >> 9) - 1.5)
        .collect();
    x[3] = 1.0 + 1.0 / 256.0; // a tie (to even: 1)
    x[5] = 1.0 + 3.0 / 256.0; // a tie (to even: up)
    x[7] = f32::INFINITY;
    x[11] = f32::NEG_INFINITY;
    x[13] = f32::NAN;
    x[17] = -0.0;
    for k in [1, 15, 16, 17, 40, 67] {
        let (m, kp) = (40, round_up(k, KPAD));
        // SAFETY: AVX512F and AVX512-BF16 are present (checked above).
        let hw = unsafe { avx512::pack_a(&x, m, k, 67, m + 3, kp) };
        assert_eq!(hw, pack_a(&x, m, k, 67, m + 3, kp), "k = {k}");
    }
}
