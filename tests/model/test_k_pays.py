"""The loop's measured claims, guarded in CI through the real server on the demo model, over a
fixed subset of held-out scenes and a fixed seed (models/eval/README.md, "CI guard"):
- the elitist loop at the default K beats the paper's literal loop on the same weights;
- the aggressive preset makes more progress than the conservative one, which collides less;
- K = 2 is not worse than K = 1 beyond a small tolerance (the paper loop lost 0.02-0.06 PDMS
  per extra round). K = 2 does not yet *beat* K = 1 measurably (models/eval/EVAL.md), so the
  issue's "K = 2 beats K = 1" guard cannot be set from a positive margin yet.
Thresholds are half of the margins measured on exactly this subset with the committed demo model
(v3, README §17; printed by `pytest -s`). The v3 model's smoother first round narrowed the
elitist loop's lead over the paper loop (+0.0096 here, +0.023 [+0.014, +0.032] on 1000 x 3 in
models/eval/EVAL.md, against +0.084 and +0.062 for v2)."""
import json
import shutil

import numpy as np

from harness import ROOT, Server

SCENES = 200          # test-split worlds 0..199
SEED = 11
# measured on this subset with the committed demo model: see the module docstring
ELITIST_MINUS_PAPER_PDMS = 0.5 * 0.0096
AGGRESSIVE_MINUS_CONSERVATIVE_EP = 0.5 * 0.1394
CONSERVATIVE_MINUS_AGGRESSIVE_NC = 0.5 * 0.0575
K2_MINUS_K1_TOLERANCE = -0.01


def run(model, jobs, items):
    from evadrive import evaluate as ev
    s = Server(model=model)
    try:
        plans, _, info = ev.plan_all(s.addr, items, jobs, workers=8)
    finally:
        assert s.stop() == 0, s.logs()
    return plans, info


def test_the_elitist_loop_and_the_presets_pay(tmp_path):
    from evadrive import evaluate as ev
    from evadrive.config import paper_loop

    items = ev.held_out(SCENES)
    worlds = [sc for sc, _ in items]
    jobs = [(i, SEED, "balanced", k) for i in range(SCENES) for k in (1, 2)]
    jobs += [(i, SEED, p, 2) for i in range(SCENES) for p in ("conservative", "aggressive")]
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
    d_k = score(plans, "balanced", 2, "PDMS") - score(plans, "balanced", 1, "PDMS")
    print(f"\nelitist - paper PDMS {d_paper.mean():+.4f}; aggressive - conservative EP {d_ep.mean():+.4f}; "
          f"conservative - aggressive NC {d_nc.mean():+.4f}; K=2 - K=1 PDMS {d_k.mean():+.4f} "
          f"({SCENES} scenes, seed {SEED})")
    assert d_paper.mean() > ELITIST_MINUS_PAPER_PDMS, d_paper.mean()
    assert d_ep.mean() > AGGRESSIVE_MINUS_CONSERVATIVE_EP, d_ep.mean()
    assert d_nc.mean() > CONSERVATIVE_MINUS_AGGRESSIVE_NC, d_nc.mean()
    assert d_k.mean() > K2_MINUS_K1_TOLERANCE, d_k.mean()
