"""The critic's AUC per round two ways: pooled over scenes (EVAL.md's table) and within a scene.

The loop only ever compares candidates of one scene (the pick and the Pareto front are per
scene), so what it needs from the critic is the within-scene ranking. The pooled AUC also asks
the critic to know each scene's absolute pass level: for EP that is the expert's best safe
progress (`scorer`), which no candidate's features give exactly. In later rounds the candidates
converge, many scenes' candidates all pass or all fail, and the pooled AUC then measures that
calibration across scenes, not the ranking the loop uses.

The served planner (the Python reference, float32) runs the loop at K = 4, balanced preset, on
held-out worlds; each round's candidates are labelled by the scorer (pass = sub-score 1).

    python -m evadrive.evaluate.critic_rank --model models/demo --n 1000 --seeds 1,2,3 \\
        --out models/eval/critic_rank.json
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from evadrive.contract import export
from evadrive.contract.config import PRESETS
from evadrive.contract.planner import Request, plan
from evadrive.evaluate.run import held_out
from evadrive.evaluate.serving import ROOT
from evadrive.evaluate.scores import _auc
from evadrive.world import scorer

K = 4


def within_scene_auc(pairs) -> tuple[float, int]:
    """Mean ROC AUC over the (scores [N], labels [N]) pairs with both classes, and their count."""
    mixed = [p for p in pairs if p[1].any() and not p[1].all()]
    if not mixed:
        return float("nan"), 0
    return float(np.mean([_auc([p]) for p in mixed])), len(mixed)


def table(actor, critic, worlds, seeds) -> dict:
    """{round: {objective: {pooled, within, mixed scenes, pass rate}}} of the loop at K = 4."""
    cfg = actor.cfg
    w = np.array(PRESETS["balanced"], np.float32)
    pairs = {t: {o: [] for o in scorer.SUBSCORES} for t in range(K)}
    for s in seeds:
        reqs = [Request(f["ego_status"], f["history"], f["image_features"], w, K, cfg.default_guidance,
                        s * 100_000 + i) for i, (_, f) in enumerate(worlds)]
        for (sc, _), res in zip(worlds, plan(actor, critic, reqs, dtype=torch.float32)):
            for t, r in enumerate(res.rounds):
                true = scorer.score(sc, r.candidates.astype(np.float64), sc.progress_bound)
                for o, name in enumerate(scorer.SUBSCORES):
                    pairs[t][name].append((r.rewards[:, o], true[name] >= 1.0 - 1e-9))
    out = {}
    for t in range(K):
        out[t + 1] = {}
        for name, ps in pairs[t].items():
            within, mixed = within_scene_auc(ps)
            out[t + 1][name] = {"pooled": _auc(ps), "within": within, "mixed_scenes": mixed,
                                "pass_rate": float(np.mean(np.concatenate([p[1] for p in ps])))}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=ROOT / "models" / "demo")
    ap.add_argument("--split", default="test")
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    actor, critic, _ = export.load(a.model)
    seeds = [int(s) for s in a.seeds.split(",")]
    tab = table(actor, critic, held_out(a.n, a.split), seeds)
    print("| round | " + " | ".join(f"{o} pooled / within" for o in scorer.SUBSCORES) + " |")
    print("|---" * (1 + len(scorer.SUBSCORES)) + "|")
    for t, row in tab.items():
        print(f"| {t} | " + " | ".join(f"{row[o]['pooled']:.3f} / {row[o]['within']:.3f}"
                                        for o in scorer.SUBSCORES) + " |")
    if a.out is not None:
        a.out.write_text(json.dumps({"model": export.model_version(a.model), "split": a.split, "worlds": a.n,
                                     "seeds": seeds, "K": K, "preset": "balanced", "table": tab},
                                    indent=1) + "\n")


if __name__ == "__main__":
    main()
