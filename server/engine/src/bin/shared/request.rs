//! The synthetic scene requests both benches plan, shared by engine-bench and gpu-bench.

use evadrive_engine::{Manifest, SceneRequest};

/// Scene `s` of a bench batch at `k` rounds: xorshift inputs in [-1, 1) seeded by `s`.
pub fn request(m: &Manifest, s: usize, k: usize) -> SceneRequest {
    let mut x = (s as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    let mut next = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
    };
    let mut ego = vec![0.0; m.d_ego];
    ego[1] = 1.0;
    ego[4] = 5.0 + next();
    SceneRequest {
        ego_status: ego,
        history: (0..m.n_history * 3).map(|_| next()).collect(),
        image_features: (0..m.n_image_tokens * m.d_image).map(|_| next()).collect(),
        preference: [0.2; 5],
        iterations: k,
        guidance: m.default_guidance,
        seed: 1000 + s as u64,
    }
}
