"""The loop's measured claims, guarded in CI through the real server on the demo model, over
fixed subsets of held-out scenes and fixed seeds (models/eval/README.md, "CI guard"):
- the gather critic picks well and K = 2 beats K = 1 (issues 12, 34), on exactly the
  evaluation's 1000 test worlds x seeds 1, 2, 3: models/eval/EVAL.md measured PDMS 0.936 at
  K = 2 (issue 34's target 0.92; the pooled critic's demo-v4 0.854) and K = 2 - K = 1
  +0.0134 [+0.0076, +0.0200] there (stage 5's refinements; stage 4's demo-v5 +0.0036); the
  test asserts the target and half of that margin;
- the elitist loop at the default K beats the paper's literal loop on the same weights;
- the aggressive preset makes more progress than the conservative one, which collides less.
The last two thresholds are half of the margins measured on test worlds 0..199 with seed 11 and
the committed demo model (printed by `pytest -s`): +0.0739, +0.0281 and +0.0075 (demo-v5:
+0.0673, +0.0302 and +0.0075; the coarse demo-v4 with its steps: +0.0069, +0.1383 and +0.0700)."""
import json
import shutil

import numpy as np

from harness import ROOT, Server

SCENES = 200          # test-split worlds 0..199
SEED = 11
# measured on this subset with the committed demo model: see the module docstring
ELITIST_MINUS_PAPER_PDMS = 0.5 * 0.0739
AGGRESSIVE_MINUS_CONSERVATIVE_EP = 0.5 * 0.0281
CONSERVATIVE_MINUS_AGGRESSIVE_NC = 0.5 * 0.0075
# the evaluation's subset and its measured K = 2 - K = 1 (models/eval/results.json)
EVAL_SCENES, EVAL_SEEDS = 1000, (1, 2, 3)
K2_MINUS_K1_PDMS = 0.5 * 0.0134
PDMS_AT_K2 = 0.92            # issue 34's target for the critic's pick (measured 0.936)


def run(model, jobs, items):
    from evadrive.evaluate import run as ev
    s = Server(model=model)
    try:
        plans, _, info = ev.plan_all(s.addr, items, jobs, workers=8)
    finally:
        assert s.stop() == 0, s.logs()
    return plans, info


def test_the_elitist_loop_and_the_presets_pay(tmp_path):
    from evadrive.evaluate import run as ev
    from evadrive.contract.config import paper_loop

    items = ev.held_out(SCENES)
    worlds = [sc for sc, _ in items]
    jobs = [(i, SEED, p, 2) for i in range(SCENES) for p in ("balanced", "conservative", "aggressive")]
    plans, info = run(None, jobs, items)              # the embedded default model (demo)
    assert info.name == "demo" and info.loop == "elitist"
    paper = tmp_path / "demo-paper"
    shutil.copytree(ROOT / "models" / "demo", paper)
    m = json.loads((paper / "manifest.json").read_text())
    (paper / "manifest.json").write_text(json.dumps(paper_loop(m)))
    paper_plans, pinfo = run(paper, [(i, SEED, "balanced", 2) for i in range(SCENES)], items)
    assert pinfo.loop == "paper"

    def score(p, pref, k, key):
        return np.array([ev._score1(sc, p[(i, SEED, pref, k)].trajectory)[key] for i, sc in enumerate(worlds)])

    d_paper = score(plans, "balanced", 2, "PDMS") - score(paper_plans, "balanced", 2, "PDMS")
    d_ep = score(plans, "aggressive", 2, "EP") - score(plans, "conservative", 2, "EP")
    d_nc = score(plans, "conservative", 2, "NC") - score(plans, "aggressive", 2, "NC")
    print(f"\nelitist - paper PDMS {d_paper.mean():+.4f}; aggressive - conservative EP {d_ep.mean():+.4f}; "
          f"conservative - aggressive NC {d_nc.mean():+.4f} ({SCENES} scenes, seed {SEED})")
    assert d_paper.mean() > ELITIST_MINUS_PAPER_PDMS, d_paper.mean()
    assert d_ep.mean() > AGGRESSIVE_MINUS_CONSERVATIVE_EP, d_ep.mean()
    assert d_nc.mean() > CONSERVATIVE_MINUS_AGGRESSIVE_NC, d_nc.mean()


def test_k2_beats_k1_on_the_evaluation_subset():
    from evadrive.evaluate import run as ev
    items = ev.held_out(EVAL_SCENES)
    jobs = [(i, s, "balanced", k) for i in range(EVAL_SCENES) for s in EVAL_SEEDS for k in (1, 2)]
    plans, info = run(None, jobs, items)
    assert info.name == "demo"
    d = np.array([[ev._score1(sc, plans[(i, s, "balanced", 2)].trajectory)["PDMS"]
                   - ev._score1(sc, plans[(i, s, "balanced", 1)].trajectory)["PDMS"] for s in EVAL_SEEDS]
                  for i, (sc, _) in enumerate(items)])
    mean, lo, hi = ev.paired_ci(d, np.zeros_like(d))
    k2 = np.mean([ev._score1(sc, plans[(i, s, "balanced", 2)].trajectory)["PDMS"]
                  for i, (sc, _) in enumerate(items) for s in EVAL_SEEDS])
    print(f"\nK=2 PDMS {k2:.4f}; K=2 - K=1 PDMS {mean:+.4f} [{lo:+.4f}, {hi:+.4f}] "
          f"({EVAL_SCENES} scenes x seeds {EVAL_SEEDS})")
    assert k2 > PDMS_AT_K2, k2
    assert mean > K2_MINUS_K1_PDMS and lo > 0, (mean, lo, hi)
