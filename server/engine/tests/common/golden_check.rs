//! Parity with the float64 golden vectors (models/README.md §9, §12): per round,
//! continuous tensors within `1e-4` relative-to-max, crowding within `1e-3` (infinities exact),
//! and identical ranks, front, guidance, elites and final index, up to the first near-tie round.
//! Tie flag 16 (the elites' order or membership could flip) leaves that round's ranks, front,
//! crowding and guidance comparable (they do not depend on the elites), not its elites.

use super::Golden;
use evadrive_engine::SceneResult;

/// `max|x - ref| / max(max|ref|, 1)`.
pub fn rel_err(x: &[f32], reference: &[f64]) -> f64 {
    assert_eq!(x.len(), reference.len());
    let scale = reference.iter().fold(1.0f64, |m, v| m.max(v.abs()));
    x.iter()
        .zip(reference)
        .map(|(&a, &b)| (a as f64 - b).abs())
        .fold(0.0, f64::max)
        / scale
}

fn as_usize(v: &[i64]) -> Vec<usize> {
    v.iter().map(|&x| x as usize).collect()
}

/// Tie flag 16: the elites could flip (the round's other choices stand).
pub const TIE_ELITE: i64 = 16;

/// Checks `results` of golden cases `cases` (planned in that order) against `golden`; returns
/// (rounds compared, rounds, answers compared), a case's first flagged round counted as
/// compared (its continuous tensors are), the rounds after it not.
pub fn check(
    config: &str,
    golden: &Golden,
    cases: &[usize],
    results: &[SceneResult],
) -> (usize, usize, usize) {
    let requests: Vec<_> = cases.iter().map(|&c| golden.request(c)).collect();
    let elitist = match golden.metadata.get("loop").map(String::as_str) {
        Some("elitist") => true,
        Some("paper") => false,
        other => panic!("{config}: golden metadata loop {other:?}"),
    };

    let (mut rounds_total, mut rounds_compared, mut finals_compared) = (0, 0, 0);
    let mut worst = [0.0f64; 5];
    for (i, res) in results.iter().enumerate() {
        let c = cases[i];
        let k = requests[i].iterations;
        assert_eq!(res.rounds.len(), k, "case {c}: rounds");
        rounds_total += k;
        let mut tied = false;
        for (t, r) in res.rounds.iter().enumerate() {
            let g = |x: &str| format!("case.{c}.round.{t}.{x}");
            let ctx = format!("{config} case {c} round {t}");
            // Continuous outputs of the round are compared even when its choices are a near-tie.
            let errs = [
                rel_err(&r.anchors, &golden.f64s(&g("anchors"))),
                rel_err(&r.noise, &golden.f64s(&g("noise"))),
                rel_err(&r.stage1_poses, &golden.f64s(&g("stage1_poses"))),
                rel_err(&r.candidates, &golden.f64s(&g("candidates"))),
                rel_err(&r.rewards, &golden.f64s(&g("rewards"))),
            ];
            let names = ["anchors", "noise", "stage1_poses", "candidates", "rewards"];
            for (i, e) in errs.iter().enumerate() {
                worst[i] = worst[i].max(*e);
                let tol = if names[i] == "noise" { 1e-6 } else { 1e-4 };
                assert!(*e <= tol, "{ctx}: {} relative error {e:e}", names[i]);
            }
            // From here on the round counts as compared (README §14, as `golden.tie_summary`):
            // a flagged round's continuous tensors were, its later choices may not be.
            rounds_compared += 1;
            let tie = golden.i64s(&g("tie"))[0];
            if tie & !TIE_ELITE != 0 {
                tied = true;
                break;
            }
            let ranks: Vec<u32> = golden.i64s(&g("ranks")).iter().map(|&x| x as u32).collect();
            assert_eq!(r.ranks, ranks, "{ctx}: ranks");
            assert_eq!(r.front, as_usize(&golden.i64s(&g("front"))), "{ctx}: front");
            let crowd = golden.f64s(&g("crowding"));
            assert_eq!(r.crowding.len(), crowd.len(), "{ctx}: crowding length");
            for (i, (&a, &b)) in r.crowding.iter().zip(&crowd).enumerate() {
                let ok = if b.is_infinite() {
                    a == b
                } else {
                    (a - b).abs() <= 1e-3
                };
                assert!(ok, "{ctx}: crowding[{i}] {a} vs {b}");
            }
            if t + 1 < k {
                assert_eq!(
                    r.guidance,
                    as_usize(&golden.i64s(&g("guidance"))),
                    "{ctx}: guidance"
                );
            } else {
                assert!(r.guidance.is_empty());
            }
            let has_elites = golden.has(&g("elites"));
            assert_eq!(
                has_elites,
                elitist && t + 1 < k,
                "{ctx}: golden elites present"
            );
            if tie & TIE_ELITE != 0 {
                // Later rounds start from elites that may legitimately differ.
                tied = true;
                break;
            }
            if has_elites {
                assert_eq!(
                    r.elites,
                    as_usize(&golden.i64s(&g("elites"))),
                    "{ctx}: elites"
                );
            } else {
                assert!(r.elites.is_empty(), "{ctx}: elites {:?}", r.elites);
            }
        }
        if !tied {
            let want = golden.i64s(&format!("case.{c}.final_index"))[0] as usize;
            assert_eq!(res.final_index, want, "{config} case {c}: final index");
            let e = rel_err(
                &res.trajectory,
                &golden.f64s(&format!("case.{c}.trajectory")),
            );
            assert!(
                e <= 1e-4,
                "{config} case {c}: trajectory relative error {e:e}"
            );
            finals_compared += 1;
        }
    }
    eprintln!(
        "{config}: {rounds_compared}/{rounds_total} rounds and {finals_compared}/{} answers \
         compared; worst relative errors anchors {:.1e} noise {:.1e} stage1 {:.1e} candidates \
         {:.1e} rewards {:.1e}",
        cases.len(),
        worst[0],
        worst[1],
        worst[2],
        worst[3],
        worst[4]
    );
    (rounds_compared, rounds_total, finals_compared)
}
