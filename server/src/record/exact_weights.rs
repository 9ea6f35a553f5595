//! Weights that replay bit for bit. A rebuilt request (a KServe scene recorded as its native
//! equivalent) carries the preference the server normalised; sent again as weights it is
//! normalised again, so the recorded weights must be ones that normalise back to it exactly.
use evadrive_proto::planner as pb;

/// Weights `w` with `validate::preference(w) == t` bit for bit: `t` itself when it is a fixed
/// point of the normalisation (the usual case). Otherwise a sum `S` is searched (near a few
/// scales, a few ulps apart) with weights `w_i` near `t_i * S` such that `w_i / S` rounds to
/// `t_i` and the f32 sum of the `w_i` is `S`. `None` when none was found (not seen in testing).
pub fn weights_normalising_to(t: [f32; 5]) -> Option<[f32; 5]> {
    let same = |w: [f32; 5]| {
        crate::validate::preference("", w)
            .map(|n| n.map(f32::to_bits) == t.map(f32::to_bits))
            .unwrap_or(false)
    };
    if same(t) {
        return Some(t);
    }
    let nudge = |x: f32, d: i32| f32::from_bits((x.to_bits() as i64 + d as i64) as u32);
    for scale in [1.0f32, 1.5, 3.0, 5.0, 7.0, 11.0, 13.0, 0.75, 0.625] {
        for j in -64..=64 {
            let sum = nudge(scale, j);
            // Each weight's values whose quotient by `sum` rounds back to t_i.
            let options: Vec<Vec<f32>> = t
                .iter()
                .map(|&ti| {
                    if ti == 0.0 {
                        return vec![0.0];
                    }
                    let c = ti * sum;
                    (-2..=2)
                        .map(|d| nudge(c, d))
                        .filter(|&w| (w / sum).to_bits() == ti.to_bits())
                        .collect()
                })
                .collect();
            if options.iter().any(|o| o.is_empty()) {
                continue;
            }
            let total: usize = options.iter().map(|o| o.len()).product();
            for mut code in 0..total {
                let mut w = [0.0f32; 5];
                for (x, o) in w.iter_mut().zip(&options) {
                    *x = o[code % o.len()];
                    code /= o.len();
                }
                if same(w) {
                    return Some(w);
                }
            }
        }
    }
    None
}

/// A rebuilt request whose weights normalise to `t` bit for bit, so a replay plans the same.
pub(super) fn exact_weights(mut req: pb::PlanRequest, t: [f32; 5]) -> pb::PlanRequest {
    if let Some(pb::Preference {
        kind: Some(pb::preference::Kind::Weights(w)),
    }) = &mut req.preference
    {
        match weights_normalising_to(t) {
            Some(x) => [w.nc, w.dac, w.ep, w.ttc, w.c] = x,
            None => tracing::warn!(
                request_id = %req.request_id,
                "recording: no weights normalise to this preference exactly; a replay may differ"
            ),
        }
    }
    req
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_replay_to_the_same_preference() {
        let mut state = 0x9e3779b97f4a7c15u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 40) as f32 / (1u64 << 24) as f32
        };
        let mut missed = 0;
        for _ in 0..20000 {
            let raw = [next(), next(), next(), next(), next() + 1e-3];
            let t = crate::validate::preference("", raw).unwrap();
            match weights_normalising_to(t) {
                Some(w) => {
                    let back = crate::validate::preference("", w).unwrap();
                    assert_eq!(back.map(f32::to_bits), t.map(f32::to_bits), "{raw:?}");
                }
                None => missed += 1,
            }
        }
        // A few in ten thousand have none within the search (the writer logs a warning).
        assert!(
            missed < 40,
            "{missed} of 20000 preferences have no exact weights"
        );
    }
}
