"""The true scores of served plans, for the evaluation (evadrive/evaluate/run.py) and its report: per-plan
PDMS and sub-scores (`scorer.score`), their means, the critic's ROC AUC, and paired bootstrap
intervals over scenes.
"""
from __future__ import annotations

import numpy as np

from evadrive.world import scorer

KEYS = ("PDMS",) + scorer.SUBSCORES


def nearest(candidates: np.ndarray, target: np.ndarray) -> int:
    """Index of the candidate [N, P, 3] closest to target [P, 3] by mean position error."""
    return int(np.argmin(np.linalg.norm(candidates[:, :, :2] - target[None, :, :2], axis=-1).mean(1)))


def _row(scores: list) -> dict:
    """Mean of each key over a list of score dicts (one float per key)."""
    return {k: float(np.mean([s[k] for s in scores])) for k in KEYS}


def _auc(pairs) -> float:
    """Pooled ROC AUC of scores vs binary labels over [(scores [N], labels [N]), ...]; NaN if one class."""
    x = np.concatenate([p[0] for p in pairs]).astype(np.float64)
    y = np.concatenate([p[1] for p in pairs])
    pos, neg = x[y], x[~y]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    order = np.argsort(np.concatenate([pos, neg]), kind="mergesort")
    ranks = np.empty(len(order))
    ranks[order] = np.arange(1, len(order) + 1)
    allv = np.concatenate([pos, neg])
    for v in np.unique(allv):          # average ranks over ties
        m = allv == v
        ranks[m] = ranks[m].mean()
    return float((ranks[:len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def _score1(sc, traj) -> dict:
    s = scorer.score(sc, np.asarray(traj, dtype=np.float64)[None], sc.progress_bound)
    return {k: float(s[k][0]) for k in KEYS}


def paired_ci(a: np.ndarray, b: np.ndarray, n_boot: int = 2000, seed: int = 0):
    """Mean of a - b over [scenes, seeds] and its 95% paired bootstrap interval, resampling
    scenes (the seeds of a scene stay together: they share its world)."""
    d = (np.asarray(a) - np.asarray(b)).mean(1)                     # per scene
    g = np.random.default_rng(seed)
    boots = d[g.integers(0, len(d), (n_boot, len(d)))].mean(1)
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return float(d.mean()), float(lo), float(hi)


def _scores(worlds, plans, settings, seeds):
    """{setting: {key: [scenes, seeds] array}} of the chosen plans' true scores."""
    out = {}
    for name, (pref, k) in settings.items():
        arr = {key: np.zeros((len(worlds), len(seeds))) for key in KEYS}
        for i, sc in enumerate(worlds):
            for j, s in enumerate(seeds):
                sco = _score1(sc, plans[(i, s, pref, k)].trajectory)
                for key in KEYS:
                    arr[key][i, j] = sco[key]
        out[name] = arr
    return out
