//! Element-wise kernels written as plain loops the compiler vectorises, compiled three times:
//! for AVX-512, for AVX2+FMA (picked at run time) and for the baseline target. No variant
//! contracts multiply-adds, so all three give the same bits. The choice depends only on the
//! machine, so every scene on one machine takes the same path (batch invariance holds).
//! Reductions use fixed lane-wise accumulators, so their order is fixed too.

/// Defines `pub fn $name` that runs `$body` compiled for the widest vectors the CPU has.
macro_rules! multiversion {
    ($(#[$meta:meta])* pub fn $name:ident($($arg:ident : $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$meta])*
        pub fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn imp($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
                unsafe fn avx512($($arg: $ty),*) $(-> $ret)? { imp($($arg),*) }
                if std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512vl")
                {
                    // SAFETY: the features were just detected.
                    return unsafe { avx512($($arg),*) };
                }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) $(-> $ret)? { imp($($arg),*) }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    // SAFETY: the features were just detected.
                    return unsafe { avx2($($arg),*) };
                }
            }
            imp($($arg),*)
        }
    };
}

const LANES: usize = 16;

/// `e^x` to about 2 ulp for `x <= 88`; exactly 0 below -87 (masked scores are -inf).
/// Cephes' expf: `2^n e^r` with `r` in `[-ln2/2, ln2/2]`, branch-free so it vectorises.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer
    let xc = x.clamp(-87.0, 88.0);
    let t = xc * LOG2E + ROUND;
    let n = t - ROUND;
    let n_int = (t.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    let r = xc - n * LN2_HI - n * LN2_LO;
    let mut p = 1.987_569_1e-4_f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let y = p * r * r + r + 1.0;
    let scale = f32::from_bits(((n_int + 127) as u32) << 23);
    if x < -87.0 {
        0.0
    } else {
        y * scale
    }
}

#[inline(always)]
fn max_lanes(x: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let mut chunks = x.chunks_exact(LANES);
    for c in &mut chunks {
        for i in 0..LANES {
            acc[i] = if c[i] > acc[i] { c[i] } else { acc[i] };
        }
    }
    let mut m = f32::NEG_INFINITY;
    for &v in acc.iter().chain(chunks.remainder()) {
        m = if v > m { v } else { m };
    }
    m
}

#[inline(always)]
fn sum_lanes(x: &[f32]) -> f32 {
    let mut acc = [0.0f32; LANES];
    let mut chunks = x.chunks_exact(LANES);
    for c in &mut chunks {
        for i in 0..LANES {
            acc[i] += c[i];
        }
    }
    let mut s = 0.0;
    for &v in acc.iter().chain(chunks.remainder()) {
        s += v;
    }
    s
}

multiversion! {
    /// Row-wise softmax of `s [rows, width]` in place.
    pub fn softmax_rows(s: &mut [f32], width: usize) {
        for row in s.chunks_exact_mut(width) {
            let m = max_lanes(row);
            for v in row.iter_mut() {
                *v = exp(*v - m);
            }
            let inv = 1.0 / sum_lanes(row);
            for v in row.iter_mut() {
                *v *= inv;
            }
        }
    }
}

multiversion! {
    /// `LN(x)` row-wise over `d` columns: biased variance, `eps` inside the root.
    pub fn layer_norm(x: &[f32], d: usize, weight: &[f32], bias: &[f32], eps: f32, out: &mut [f32]) {
        let inv_d = 1.0 / d as f32;
        for (xr, yr) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
            let mean = sum_lanes(xr) * inv_d;
            for (y, &v) in yr.iter_mut().zip(xr) {
                *y = v - mean;
            }
            let mut acc = [0.0f32; LANES];
            let mut chunks = yr.chunks_exact(LANES);
            for c in &mut chunks {
                for i in 0..LANES {
                    acc[i] += c[i] * c[i];
                }
            }
            let mut var = 0.0;
            for &v in acc.iter() {
                var += v;
            }
            for &v in chunks.remainder() {
                var += v * v;
            }
            let rstd = 1.0 / (var * inv_d + eps).sqrt();
            for ((y, &w), &b) in yr.iter_mut().zip(weight).zip(bias) {
                *y = *y * rstd * w + b;
            }
        }
    }
}

multiversion! {
    /// `x = max(x, 0)` in place.
    pub fn relu(x: &mut [f32]) {
        for v in x.iter_mut() {
            *v = if *v > 0.0 { *v } else { 0.0 };
        }
    }
}

multiversion! {
    /// `y += a x`.
    pub fn axpy(y: &mut [f32], a: f32, x: &[f32]) {
        for (y, &x) in y.iter_mut().zip(x) {
            *y += a * x;
        }
    }
}

multiversion! {
    /// `x . y` with lane-wise partial sums.
    pub fn dot(x: &[f32], y: &[f32]) -> f32 {
        let mut acc = [0.0f32; LANES];
        let (xc, yc) = (x.chunks_exact(LANES), y.chunks_exact(LANES));
        let (xr, yr) = (xc.remainder(), yc.remainder());
        for (a, b) in xc.zip(yc) {
            for i in 0..LANES {
                acc[i] += a[i] * b[i];
            }
        }
        let mut s = 0.0;
        for &v in acc.iter() {
            s += v;
        }
        for (a, b) in xr.iter().zip(yr) {
            s += a * b;
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_accurate_and_zero_when_masked() {
        let mut worst = 0.0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let want = (x as f64).exp();
            worst = worst.max(((exp(x) as f64) - want).abs() / want);
            x += 0.0137;
        }
        assert!(worst < 4e-7, "relative error {worst}");
        assert_eq!(exp(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp(0.0), 1.0);
    }

    #[test]
    fn softmax_and_norm() {
        let mut s = vec![1.0, 2.0, f32::NEG_INFINITY, 3.0];
        softmax_rows(&mut s, 4);
        assert_eq!(s[2], 0.0);
        assert!((s.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        let x: Vec<f32> = (0..40).map(|i| i as f32 * 0.3 - 2.0).collect();
        let mut y = vec![0.0; 40];
        layer_norm(&x, 20, &[1.0; 20], &[0.0; 20], 1e-5, &mut y);
        let mean: f32 = y[..20].iter().sum::<f32>() / 20.0;
        assert!(mean.abs() < 1e-5);
    }
}
