"""The expert: a PDM-Closed-like planner over a world.Scene (numpy only).

Public API:
- `proposals(scene) -> [K, 8, 3]`: the candidate plans (route centreline at lateral offsets
  `OFFSETS`, longitudinal IDM at target-speed fractions `SPEED_FRACTIONS` of the speed limit).
- `solve(scene) -> (plan [8, 3], progress_bound)`: the proposal with the best PDMS (ties: more
  progress), and EP's normaliser: the largest progress of the proposals with NC = DAC = 1
  (any proposal's if none is safe), as NAVSIM normalises by PDM-Closed.
- `plan(scene) -> [8, 3]`: the expert plan (scene.expert, computed by labelled.generate).
- `constant_velocity(scene) -> [8, 3]`: the constant-velocity baseline.

Each proposal follows the route lane: the lateral offset from the route centreline blends from
the ego's current offset to the target with a smoothstep over a distance of 3 s of driving
(at least 15 m), so a lane change is a smooth S; the longitudinal motion is IDM (10 Hz,
jerk-limited so the comfort thresholds hold) behind the nearest object in the corridor, with
the target speed reduced ahead of curves (lateral acceleration <= 3 m/s^2).
"""
from __future__ import annotations

import numpy as np

from evadrive.world import scorer
from evadrive.world.world import DT, EGO_LENGTH, EGO_WIDTH, Scene, polyline_at, project

OFFSETS = (-1.0, 0.0, 1.0)
SPEED_FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)
IDM = {"a_max": 1.5, "b": 2.0, "delta": 4, "s0": 2.5, "T": 1.2}
A_MIN, A_MAX, JERK = -4.0, 2.0, 3.5     # m/s^2, m/s^2, m/s^3 (inside the comfort bounds)
A_LAT = 3.0                             # curve speed: v^2 |kappa| <= A_LAT
SIM_DT = 0.1
STEPS = int(round(4.0 / SIM_DT))


def _curve_speed(scene: Scene) -> np.ndarray:
    """Curve-limited speed at each route vertex, with a braking look-ahead (2 m/s^2)."""
    d = np.diff(scene.route, axis=0)
    hd = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    kappa = np.abs(np.gradient(hd, scene.route_cum[:-1]))
    kappa = np.convolve(kappa, np.ones(5) / 5, mode="same")
    vc = np.minimum(np.sqrt(A_LAT / np.maximum(kappa, 1e-6)), scene.speed_limit)
    vc = np.append(vc, vc[-1])
    gap = np.maximum(scene.route_cum[None, :] - scene.route_cum[:, None], 0)   # s' - s
    reach = np.where(scene.route_cum[None, :] >= scene.route_cum[:, None],
                     np.sqrt(vc[None, :] ** 2 + 2 * 2.0 * gap), np.inf)
    return reach.min(1)


def proposals(scene: Scene) -> np.ndarray:
    route, cum = scene.route, scene.route_cum
    _, d0 = project(route, cum, np.zeros((1, 2)))
    d0 = float(d0[0])
    offs = np.repeat(np.array(OFFSETS), len(SPEED_FRACTIONS))
    fracs = np.tile(np.array(SPEED_FRACTIONS), len(OFFSETS))
    K = len(offs)
    v_cap = _curve_speed(scene)
    lc_len = float(np.clip(3.0 * max(scene.ego_speed, 5.0), 15.0, 50.0))

    t = SIM_DT * np.arange(STEPS + 1)
    A = len(scene.agents)
    if A:
        obj = scene.agents_at(t)                                        # [A, T, 3]
        s_a, d_a = project(route, cum, obj[..., :2])
        v_a = np.gradient(s_a, SIM_DT, axis=1)
        half = (scene.agent_size[:, 0] + EGO_LENGTH)[:, None] / 2
        width = (scene.agent_size[:, 1] + EGO_WIDTH)[:, None] / 2 + 0.3

    def lateral(ds):
        u = np.clip(ds / lc_len, 0, 1)
        return offs + (d0 - offs) * (1 - u * u * (3 - 2 * u))

    s = np.zeros(K)
    v = np.full(K, scene.ego_speed)
    a = np.full(K, float(scene.ego_accel[0]))
    out_s = []
    for k in range(1, STEPS + 1):
        v0 = np.maximum(fracs * np.interp(s, cum, v_cap), 0.5)
        free = 1 - (v / v0) ** IDM["delta"]
        inter = np.zeros(K)
        if A:
            d_e = lateral(s)
            ti = k - 1
            look = min(ti + 10, STEPS)          # also vehicles that will be in the corridor in 1 s
            in_lane = ((np.abs(d_a[:, ti, None] - d_e[None]) < width) |
                       (np.abs(d_a[:, look, None] - d_e[None]) < width))     # [A, K]
            gap = s_a[:, ti, None] - s[None] - half
            ahead = in_lane & (s_a[:, ti, None] > s[None]) & (gap > -half)
            if ahead.any():
                gap = np.where(ahead, np.maximum(gap, 0.1), np.inf)
                j = gap.argmin(0)
                g = gap[j, np.arange(K)]
                dv = v - v_a[j, ti]
                s_star = IDM["s0"] + np.maximum(v * IDM["T"] + v * dv / (2 * np.sqrt(IDM["a_max"] * IDM["b"])), 0)
                inter = np.where(np.isfinite(g), (s_star / g) ** 2, 0.0)
        target = np.clip(IDM["a_max"] * (free - inter), A_MIN, A_MAX)
        a = np.clip(target, a - JERK * SIM_DT, a + JERK * SIM_DT)
        v_new = np.maximum(v + a * SIM_DT, 0.0)
        a = np.where(v_new == 0, (v_new - v) / SIM_DT, a)
        s = s + 0.5 * (v + v_new) * SIM_DT
        v = v_new
        out_s.append(s.copy())
    out_s = np.array(out_s).T[:, 4::5]                                # [K, 8] at 0.5 s steps
    d = np.stack([lateral(out_s[:, i]) for i in range(8)], 1)
    eps = 0.5
    dd = (np.stack([lateral(out_s[:, i] + eps) for i in range(8)], 1) - d) / eps   # d(offset)/ds
    pts, hd = polyline_at(route, cum, out_s)
    nrm = np.stack([-np.sin(hd), np.cos(hd)], -1)
    xy = pts + d[..., None] * nrm
    return np.concatenate([xy, (hd + np.arctan(dd))[..., None]], -1)


def solve(scene: Scene):
    props = proposals(scene)
    raw = scorer.score(scene, props, progress_bound=1.0)        # bound unused here: raw progress
    safe = (raw["NC"] == 1) & (raw["DAC"] == 1)
    bound = float((raw["progress"][safe] if safe.any() else raw["progress"]).max())
    sc = scorer.score(scene, props, progress_bound=bound)
    best = np.lexsort((-sc["progress"], -sc["PDMS"]))[0]
    return props[best].astype(np.float64), bound


def caution(wbar, floor: float = 0.0) -> np.ndarray:
    """How much a preference trades progress for time margin (README §16): floor + 2.5 max(0,
    wbar_NC + wbar_TTC - 2 wbar_EP); with floor 0 (the demo world), 0 for balanced and aggressive,
    1 for conservative. A positive floor (highway-env, README §16a) makes every preference keep
    some margin, as a closed loop that drives on past the 4 s horizon needs. [...]."""
    wbar = np.asarray(wbar, dtype=np.float64)
    return floor + 2.5 * np.maximum(0.0, wbar[..., 0] + wbar[..., 3] - 2 * wbar[..., 2])


def preferred(pdms, progress, margin, wbar, floor: float = 0.0) -> np.ndarray:
    """The preference-conditioned expert: per row of wbar [B, 5], the proposal (of [B, K] scores)
    maximising PDMS + caution(wbar, floor) * margin, more progress first on a tie -> indices [B]."""
    u = pdms + caution(wbar, floor)[:, None] * margin
    u = np.round(u, 9) + 1e-12 * progress          # exact ties go to more progress
    return u.argmax(1)


def plan(scene: Scene) -> np.ndarray:
    return scene.expert if scene.expert is not None else solve(scene)[0]


def constant_velocity(scene: Scene) -> np.ndarray:
    """The simplest baseline: keep the current speed and heading, poses at 0.5 .. 4 s."""
    t = DT * np.arange(1, 9)
    return np.stack([scene.ego_speed * t, 0 * t, 0 * t], -1)


__all__ = ["proposals", "solve", "plan", "constant_velocity", "caution", "preferred", "DT"]
