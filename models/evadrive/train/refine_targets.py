"""What a refinement round should learn to do (issue 34, README §17 stage 5): a local search,
by the true scorer, around each front member the round refines.

The variants of a plan keep its path and change how it is driven along it (the speed profile
scaled, or smoothed towards constant acceleration from the ego's current speed), or move it
sideways by a lateral offset that grows with time; the target of a refined slot is the variant
with the best preference-weighted true score, when it beats the plan itself by `min_gain`,
else the plan itself (a round that cannot improve a plan should return it, not a worse one).
"""
from __future__ import annotations

import numpy as np

from evadrive.world import scorer
from evadrive.world.world import DT

SPEED = (0.85, 0.93, 1.07, 1.15)          # the speed profile scaled
SMOOTH = ((0.5, 1.0), (1.0, 0.93), (1.0, 1.0), (1.0, 1.07))   # (blend to constant accel., scale)
LATERAL = (-0.6, 0.6)                     # m at the last pose, on the smoothed and the raw plan


def _along(pts, s, s_new):
    """Poses at arc lengths s_new along the polyline pts [9, 3] (arc lengths s [9]), extended
    straight along the last heading past its end."""
    h = np.unwrap(pts[:, 2])
    past = np.maximum(s_new - s[-1], 0.0)
    return np.stack([np.interp(s_new, s, pts[:, 0]) + past * np.cos(h[-1]),
                     np.interp(s_new, s, pts[:, 1]) + past * np.sin(h[-1]), np.interp(s_new, s, h)], -1)


def variants(plan: np.ndarray, history: np.ndarray) -> np.ndarray:
    """[J, 8, 3] variants of plan [8, 3] (ego frame), the plan itself first."""
    P = len(plan)
    pts = np.concatenate([np.zeros((1, 3)), plan], 0)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts[:, :2], axis=0), axis=1))])
    if s[-1] < 1e-3:                          # standing still: nothing to re-time
        return plan[None]
    s = np.maximum.accumulate(s + 1e-9 * np.arange(len(s)))
    t = DT * np.arange(1, P + 1)
    v0 = np.linalg.norm(history[-1, :2] - history[-2, :2]) / DT
    q = t ** 2 / 2
    acc = float(((s[1:] - v0 * t) * q).sum() / (q * q).sum())
    smooth = v0 * t + acc * q
    out = [plan]
    for f in SPEED:
        out.append(_along(pts, s, f * s[1:]))
    for alpha, f in SMOOTH:
        out.append(_along(pts, s, f * ((1 - alpha) * s[1:] + alpha * smooth)))
    for base in (out[0], out[1 + len(SPEED) + 2]):           # the plan, and its smoothed version
        for d in LATERAL:
            ramp = d * (t / t[-1]) ** 2
            h = base[:, 2]
            v = base.copy()
            v[:, 0] -= ramp * np.sin(h)
            v[:, 1] += ramp * np.cos(h)
            sb = np.cumsum(np.linalg.norm(np.diff(np.concatenate([np.zeros((1, 2)), base[:, :2]]), axis=0), axis=1))
            v[:, 2] += np.arctan(np.gradient(ramp, np.maximum.accumulate(sb + 1e-6 * np.arange(P))))
            out.append(v)
    return np.stack(out)


def utility(s: dict, wbar: np.ndarray) -> np.ndarray:
    """PDMS's form with the preference's weights on its additive terms:
    NC DAC (w_EP EP + w_TTC TTC + w_C C) / (w_EP + w_TTC + w_C)."""
    w = np.asarray(wbar, np.float64)
    return s["NC"] * s["DAC"] * (w[2] * s["EP"] + w[3] * s["TTC"] + w[4] * s["C"]) / (w[2] + w[3] + w[4])


def targets(scene, plans: np.ndarray, wbar: np.ndarray, min_gain: float = 0.01):
    """Per plan [M, 8, 3]: (target [M, 8, 3], gain [M] in utility, 0 where the plan is kept)."""
    vs = [variants(p, scene.history) for p in plans]
    flat = np.concatenate(vs)
    u = utility(scorer.score(scene, flat), wbar)
    out, gain, lo = plans.copy(), np.zeros(len(plans)), 0
    for m, v in enumerate(vs):
        um = u[lo:lo + len(v)]
        j = int(np.argmax(um))
        if um[j] > um[0] + min_gain:
            out[m], gain[m] = v[j], um[j] - um[0]
        lo += len(v)
    return out, gain
