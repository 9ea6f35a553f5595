//! Comparing two answers bit for bit, timing and request id aside (what `replay` checks).
use evadrive_proto::planner as pb;
use prost::Message;

/// The answer without what legitimately differs between two runs (timing, request id).
pub fn canonical(r: &pb::PlanResponse) -> pb::PlanResponse {
    let mut r = r.clone();
    r.timing = None;
    r.request_id.clear();
    r
}

/// `None` when the answers match bit for bit (timing and request id aside); else where they
/// first differ.
pub fn difference(recorded: &pb::PlanResponse, got: &pb::PlanResponse) -> Option<String> {
    let (a, b) = (canonical(recorded), canonical(got));
    if a.encode_to_vec() == b.encode_to_vec() {
        return None;
    }
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let poses = |t: &Option<pb::Trajectory>| {
        t.as_ref()
            .map(|t| {
                t.poses
                    .iter()
                    .flat_map(|p| [p.x.to_bits(), p.y.to_bits(), p.heading.to_bits()])
                    .collect::<Vec<_>>()
            })
            .unwrap_or_default()
    };
    Some(if a.final_index != b.final_index {
        format!("final_index {} vs {}", a.final_index, b.final_index)
    } else if poses(&a.trajectory) != poses(&b.trajectory) {
        "the final trajectory differs".to_string()
    } else if bits(&a.final_rewards) != bits(&b.final_rewards) {
        format!(
            "final_rewards {:?} vs {:?}",
            a.final_rewards, b.final_rewards
        )
    } else if a.rounds.len() != b.rounds.len() {
        format!("{} rounds vs {}", a.rounds.len(), b.rounds.len())
    } else if let Some((t, _)) = a
        .rounds
        .iter()
        .zip(&b.rounds)
        .enumerate()
        .find(|(_, (x, y))| x != y)
    {
        format!("round {t} differs (front, guidance or candidates)")
    } else {
        "iterations, guidance or preference differ".to_string()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn differences_ignore_timing_only() {
        let a = pb::PlanResponse {
            request_id: "a".into(),
            final_index: 3,
            final_rewards: vec![0.5, 0.25],
            timing: Some(pb::Timing {
                queue_ms: 1.0,
                compute_ms: 2.0,
                batch_size: 1,
            }),
            ..Default::default()
        };
        let mut b = a.clone();
        b.request_id = "b".into();
        b.timing = None;
        assert_eq!(difference(&a, &b), None);
        b.final_rewards[1] = f32::from_bits(0.25f32.to_bits() + 1);
        assert!(difference(&a, &b).unwrap().contains("final_rewards"));
        b.final_index = 4;
        assert!(difference(&a, &b).unwrap().contains("final_index 3 vs 4"));
    }
}
