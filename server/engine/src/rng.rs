//! The counter-based generator of models/README.md §7: Philox4x32-10, keyed by
//! `(seed, round, purpose, index)`, so any draw is reproducible without generator state.

const M0: u32 = 0xD251_1F53;
const M1: u32 = 0xCD9E_8D57;
const W0: u32 = 0x9E37_79B9;
const W1: u32 = 0xBB67_AE85;

/// Purpose of a draw (the counter's third word).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum Purpose {
    Noise = 1,
    Gumbel = 2,
}

#[inline]
fn mulhilo(a: u32, b: u32) -> (u32, u32) {
    let p = a as u64 * b as u64;
    ((p >> 32) as u32, p as u32)
}

/// Philox4x32 with 10 rounds (Random123's `philox4x32`).
pub fn philox4x32_10(ctr: [u32; 4], key: [u32; 2]) -> [u32; 4] {
    let (mut c, mut k) = (ctr, key);
    for round in 0..10 {
        if round > 0 {
            k = [k[0].wrapping_add(W0), k[1].wrapping_add(W1)];
        }
        let (hi0, lo0) = mulhilo(M0, c[0]);
        let (hi1, lo1) = mulhilo(M1, c[2]);
        c = [hi1 ^ c[1] ^ k[0], lo1, hi0 ^ c[3] ^ k[1], lo0];
    }
    c
}

/// The four raw words of draw `(seed, round, purpose, index)`.
pub fn draw(seed: u64, round: u32, purpose: Purpose, index: u32) -> [u32; 4] {
    philox4x32_10(
        [index, round, purpose as u32, 0],
        [seed as u32, (seed >> 32) as u32],
    )
}

/// `((w >> 9) + 0.5) 2^-23`: in (0, 1), exact in float32 and float64.
pub fn uniform(w: u32) -> f64 {
    ((w >> 9) as f64 + 0.5) * (1.0 / 8_388_608.0)
}

/// Box-Muller `sqrt(-2 ln u0) cos(2 pi u1)` of two raw words, in float64.
pub fn box_muller(w0: u32, w1: u32) -> f64 {
    let (u0, u1) = (uniform(w0), uniform(w1));
    (-2.0 * u0.ln()).sqrt() * (2.0 * std::f64::consts::PI * u1).cos()
}

/// A standard normal: Box-Muller from the first two words, rounded once to float32.
pub fn normal(seed: u64, round: u32, index: u32) -> f32 {
    let w = draw(seed, round, Purpose::Noise, index);
    box_muller(w[0], w[1]) as f32
}

/// Diffusion noise `eps [N, P, 3]` of round `t`, index `(n P + p) 3 + c`.
pub fn diffusion_noise(seed: u64, round: u32, n: usize, p: usize) -> Vec<f32> {
    (0..n * p * 3)
        .map(|i| normal(seed, round, i as u32))
        .collect()
}

/// Gumbel noise `-ln(-ln u)` for draw `m` and candidate `n` of round `t` (index `m N + n`).
pub fn gumbel(seed: u64, round: u32, index: u32) -> f64 {
    gumbel_of(draw(seed, round, Purpose::Gumbel, index)[0])
}

/// `-ln(-ln u)`, `u = uniform(w)`.
pub fn gumbel_of(w: u32) -> f64 {
    -(-uniform(w).ln()).ln()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random123_known_answers() {
        assert_eq!(
            philox4x32_10([0; 4], [0; 2]),
            [0x6627e8d5, 0xe169c58d, 0xbc57ac4c, 0x9b00dbd8]
        );
        assert_eq!(
            philox4x32_10([u32::MAX; 4], [u32::MAX; 2]),
            [0x408f276d, 0x41c83b0e, 0xa20bc7c6, 0x6d5451fd]
        );
        assert_eq!(
            philox4x32_10(
                [0x243f6a88, 0x85a308d3, 0x13198a2e, 0x03707344],
                [0xa4093822, 0x299f31d0]
            ),
            [0xd16cfe09, 0x94fdcceb, 0x5001e420, 0x24126ea1]
        );
    }

    #[test]
    fn uniform_is_open_interval() {
        assert!(uniform(0) > 0.0 && uniform(u32::MAX) < 1.0);
        assert_eq!(uniform(0), 0.5 / 8_388_608.0);
        assert_eq!(uniform(u32::MAX) as f32 as f64, uniform(u32::MAX));
    }
}
