//! The normalised preference `wbar` and the `Linear(5 -> n)` embeddings that condition the
//! actor and the critic on it (models/README.md §4-§6), shared by every backend.

use crate::manifest::O;

/// `wbar_k = f32(f64(w_k) / S)`, `S` the float64 sum of `w` left to right (`S > 0` for a
/// validated request).
pub fn normalise(w: &[f32; O]) -> [f32; O] {
    let s = w.iter().fold(0.0f64, |s, &v| s + f64::from(v));
    w.map(|v| (f64::from(v) / s) as f32)
}

/// `wbar . r` in float64, summed left to right: the elitist guidance's `s_n` (with `wbar`) and
/// the final pick's score (with the raw `w`).
pub fn score(w: &[f64; O], r: &[f64; O]) -> f64 {
    let mut s = w[0] * r[0];
    for k in 1..O {
        s += w[k] * r[k];
    }
    s
}

/// A `Linear(5 -> n)` applied to one `wbar` per scene: float64, rounded once (it is a
/// per-scene constant, so its cost does not matter and this is the closest to the reference).
#[derive(Debug, Clone)]
pub struct PrefEmbed {
    /// `[n, 5]` row-major (PyTorch).
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
}

impl PrefEmbed {
    pub fn forward(&self, wbar: &[f32; O]) -> Vec<f32> {
        self.weight
            .chunks_exact(O)
            .zip(&self.bias)
            .map(|(row, &b)| {
                let dot = row
                    .iter()
                    .zip(wbar)
                    .fold(0.0f64, |s, (&w, &x)| s + f64::from(w) * f64::from(x));
                (f64::from(b) + dot) as f32
            })
            .collect()
    }
}

/// `c_t = pref_embed(wbar) + round_embed[t]` (float32, in that order) from the scene's
/// `pref_embed(wbar)` and `anchor_init.round_embed [max_iterations, d]`.
pub fn round_term(scene_pref: &[f32], round_embed: &[f32], t: usize) -> Vec<f32> {
    let d = scene_pref.len();
    let r = &round_embed[t * d..(t + 1) * d];
    scene_pref.iter().zip(r).map(|(p, r)| p + r).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wbar_sums_to_one() {
        let w = normalise(&[1.0, 0.0, 3.0, 0.0, 4.0]);
        assert_eq!(w, [0.125, 0.0, 0.375, 0.0, 0.5]);
    }
}
