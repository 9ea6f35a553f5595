//! The elitist loop's invariants (models/README.md §4-§6) on the CPU backend, over many synthetic
//! scenes of `tiny` (an elitist model): the splice copies round t-1's elite rows bit for bit,
//! the elites are the front's best `w . r` first, the next anchors put them in the first slots,
//! and the best `w . r` over the front never falls from one round to the next.

mod common;

use evadrive_engine::pareto::{self, Reward};
use evadrive_engine::{BackendKind, Engine, Loop, RoundResult};

fn rewards(r: &RoundResult) -> Vec<Reward> {
    r.rewards
        .chunks_exact(5)
        .map(|x| std::array::from_fn(|k| f64::from(x[k])))
        .collect()
}

fn best_score(r: &RoundResult, w: &[f64; 5]) -> f64 {
    let rw = rewards(r);
    let n = pareto::select_final(&r.front, &rw, w);
    evadrive_engine::preference::score(w, &rw[n])
}

#[test]
fn elitist_invariants_tiny() {
    let engine = Engine::load(common::model_dir("tiny"), BackendKind::Cpu).unwrap();
    let m = engine.manifest().clone();
    assert_eq!(m.loop_kind, Loop::Elitist, "tiny uses the elitist loop");
    let e = m.n_elite;
    let len = m.n_poses * 3;
    let reqs: Vec<_> = (0..24u64)
        .map(|s| {
            let g = 1 + (s as usize * 7) % m.n_candidates;
            common::synthetic_request(&m, 500 + s, m.max_iterations, g)
        })
        .collect();
    for (s, (req, res)) in reqs
        .iter()
        .zip(engine.plan_requests(&reqs).unwrap())
        .enumerate()
    {
        let w = req.preference.map(f64::from);
        let k = req.iterations;
        for (t, r) in res.rounds.iter().enumerate() {
            let ctx = format!("scene {s} round {t}");
            if t + 1 == k {
                assert!(r.elites.is_empty(), "{ctx}: no elites in the last round");
                continue;
            }
            assert_eq!(r.elites.len(), e.min(r.front.len()), "{ctx}: E'");
            assert_eq!(r.guidance.len(), req.guidance, "{ctx}: M");
            let rw = rewards(r);
            assert_eq!(
                r.elites[0],
                pareto::select_final(&r.front, &rw, &w),
                "{ctx}"
            );
            assert!(
                r.elites.iter().all(|n| r.front.contains(n)),
                "{ctx}: on the front"
            );
            let scores: Vec<f64> = r
                .elites
                .iter()
                .map(|&n| evadrive_engine::preference::score(&w, &rw[n]))
                .collect();
            assert!(scores.windows(2).all(|p| p[0] >= p[1]), "{ctx}: descending");

            // The next round: anchors, then the splice.
            let next = &res.rounds[t + 1];
            let ep = r.elites.len();
            for slot in 0..m.n_candidates {
                let c = if slot < ep {
                    r.elites[slot]
                } else {
                    r.guidance[(slot - ep) % r.guidance.len()]
                };
                assert_eq!(
                    next.anchors[slot * len..(slot + 1) * len],
                    r.candidates[c * len..(c + 1) * len],
                    "{ctx}: next anchors slot {slot}"
                );
            }
            for (slot, &c) in r.elites.iter().enumerate() {
                let (a, b) = (slot * len..(slot + 1) * len, c * len..(c + 1) * len);
                assert_eq!(next.candidates[a.clone()], r.candidates[b.clone()], "{ctx}");
                assert_eq!(next.stage1_poses[a], r.stage1_poses[b], "{ctx}");
                assert_eq!(
                    next.rewards[slot * 5..slot * 5 + 5],
                    r.rewards[c * 5..c * 5 + 5],
                    "{ctx}: spliced rewards"
                );
            }
            assert!(
                best_score(next, &w) >= best_score(r, &w),
                "{ctx}: the best w . r fell"
            );
        }
        let last = res.rounds.last().unwrap();
        let n = pareto::select_final(&last.front, &rewards(last), &w);
        assert_eq!(res.final_index, n, "scene {s}: final pick");
    }
}

/// The same model run as a paper loop (manifest edited in memory): no elites, slot n takes
/// g[n mod M], and the network still conditions on the round and the preference.
#[test]
fn paper_loop_on_tiny() {
    let mut model = evadrive_engine::Model::load(common::model_dir("tiny")).unwrap();
    model.manifest.loop_kind = Loop::Paper;
    model.manifest.n_elite = 0;
    let engine = Engine::from_model(&model, BackendKind::Cpu).unwrap();
    let m = engine.manifest().clone();
    let len = m.n_poses * 3;
    let req = common::synthetic_request(&m, 9, 3, 3);
    let res = engine
        .plan_requests(std::slice::from_ref(&req))
        .unwrap()
        .remove(0);
    for (t, r) in res.rounds.iter().enumerate() {
        assert!(r.elites.is_empty(), "round {t}");
        if let Some(next) = res.rounds.get(t + 1) {
            for slot in 0..m.n_candidates {
                let c = r.guidance[slot % r.guidance.len()];
                assert_eq!(
                    next.anchors[slot * len..(slot + 1) * len],
                    r.candidates[c * len..(c + 1) * len]
                );
            }
        }
    }
    // Round 0 is the same network on the same inputs as the elitist loop's round 0.
    let elitist = Engine::load(common::model_dir("tiny"), BackendKind::Cpu).unwrap();
    let e = elitist
        .plan_requests(std::slice::from_ref(&req))
        .unwrap()
        .remove(0);
    assert_eq!(e.rounds[0].rewards, res.rounds[0].rewards);
    assert_eq!(e.rounds[0].candidates, res.rounds[0].candidates);
    // Another preference changes the network's outputs (actor and critic are conditioned on it).
    let mut other = req.clone();
    other.preference = [1.0, 0.0, 0.0, 0.0, 4.0];
    let o = engine.plan_requests(&[other]).unwrap().remove(0);
    assert_ne!(o.rounds[0].candidates, res.rounds[0].candidates);
    assert_ne!(o.rounds[0].rewards, res.rounds[0].rewards);
}
