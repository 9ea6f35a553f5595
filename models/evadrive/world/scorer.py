"""A PDM-style scorer (NAVSIM v1's PDMS) for candidate trajectories in a world.Scene (numpy only).

Public API:
- `score(scene, trajectories, progress_bound=None) -> dict` of float64 arrays [N] keyed
  `NC, DAC, EP, TTC, C, PDMS` (plus `progress`, the raw route progress in m), for
  trajectories [N, 8, 3] or [8, 3] (ego frame, 0.5 s steps, README §1).
- `SUBSCORES = ("NC", "DAC", "EP", "TTC", "C")`, the critic's objective order (README §5).

Definitions (NAVSIM v1, evaluated on the 8 poses; the ego is a 4.9 x 2.0 m box centred on the pose):
- NC: 0 on an at-fault collision with a vehicle at any pose, 0.5 on a collision with a static
  obstacle, else 1. A collision is not the ego's fault when the ego is (nearly) stopped
  (< 0.5 m/s) or the other vehicle hits it from behind (its centre was behind the ego's centre,
  along the ego's heading, at the previous pose).
- DAC: 0 if any box corner at any pose leaves the drivable area (`scene.on_road`: the road band of
  world.Scene, or a highway-env scene's lanes, highway.adapter.SimScene).
- EP: progress along the route centreline at the last pose, over `progress_bound` (the expert's
  best safe progress, evadrive/world/expert.py), clipped to [0, 1]; 1 when the bound is under 5 m.
- TTC: 0 if, at some pose where the ego moves (>= 0.5 m/s), its box projected ahead at constant
  velocity and heading by 0.25..1.0 s (0.25 s steps) meets an object (at that future time) that
  is in front of the ego and not already in contact, else 1.
- C: 1 if every comfort quantity stays within the paper's thresholds, else 0: longitudinal
  acceleration in [-4.05, 2.40] m/s^2, |lateral acceleration| <= 4.89 m/s^2, |jerk| <= 8.37
  m/s^3, |longitudinal jerk| <= 4.13 m/s^3, |yaw rate| <= 0.95 rad/s, |yaw acceleration| <= 1.93
  rad/s^2. Derivatives are Savitzky-Golay estimates (window 5 poses = 2 s; order 2, order 3 for
  jerk) over the 4 history poses followed by the 8 planned ones, at the planned poses' times
  (the window shifts inwards at the ends), as NAVSIM filters its 10 Hz states before the same test.
- PDMS = NC * DAC * (5 EP + 5 TTC + 2 C) / 12.
"""
from __future__ import annotations

import math

import numpy as np

from evadrive.world.world import DT, EGO_LENGTH, EGO_WIDTH, Scene, box_corners, boxes_overlap, project

SUBSCORES = ("NC", "DAC", "EP", "TTC", "C")
COMFORT = {"lon_acc_max": 2.40, "lon_dec_max": 4.05, "lat_acc": 4.89, "jerk": 8.37,
           "lon_jerk": 4.13, "yaw_rate": 0.95, "yaw_acc": 1.93}
STOPPED = 0.5                  # m/s
TTC_HORIZON = (0.25, 0.5, 0.75, 1.0)
EP_MIN_BOUND = 5.0             # m
MARGIN_HORIZON = (1.5, 2.0, 2.5, 3.0)  # s, margin() only


def _sg_filters(window: int = 5):
    """Savitzky-Golay derivative weights [position in sequence][centre][k] for 12 samples.

    For each evaluation index i the window is the 5 samples around i, shifted to stay inside
    the sequence; weights[k] estimate the k-th derivative at i (order 2 for k <= 2, 3 for k = 3).
    """
    n = 4 + 8
    out = np.zeros((4, 8, n))       # derivative k, planned pose j (sequence index 4 + j), samples
    for j in range(8):
        i = 4 + j
        lo = min(max(i - window // 2, 0), n - window)
        idx = np.arange(lo, lo + window)
        for order, ks in ((2, (1, 2)), (3, (3,))):
            V = np.vander((idx - i) * DT, order + 1, increasing=True)   # polynomial about t_i
            pinv = np.linalg.pinv(V)
            for k in ks:
                out[k, j, idx] = math.factorial(k) * pinv[k]
    return out


_SG = _sg_filters()


def _kinematics(scene: Scene, traj: np.ndarray):
    """Velocity, acceleration, jerk [N, 8, 2] and yaw rate/acceleration [N, 8] at the planned poses."""
    N = traj.shape[0]
    seq = np.concatenate([np.broadcast_to(scene.history, (N, 4, 3)), traj], axis=1)   # [N, 12, 3]
    heading = np.unwrap(seq[..., 2], axis=1)
    xy = seq[..., :2]
    vel = np.einsum("js,nsc->njc", _SG[1], xy)
    acc = np.einsum("js,nsc->njc", _SG[2], xy)
    jerk = np.einsum("js,nsc->njc", _SG[3], xy)
    yaw_rate = np.einsum("js,ns->nj", _SG[1], heading)
    yaw_acc = np.einsum("js,ns->nj", _SG[2], heading)
    return vel, acc, jerk, yaw_rate, yaw_acc


def comfort(scene: Scene, traj: np.ndarray) -> np.ndarray:
    vel, acc, jerk, yaw_rate, yaw_acc = _kinematics(scene, traj)
    h = traj[..., 2]
    fwd = np.stack([np.cos(h), np.sin(h)], -1)
    left = np.stack([-np.sin(h), np.cos(h)], -1)
    lon, lat = (acc * fwd).sum(-1), (acc * left).sum(-1)
    lon_jerk = (jerk * fwd).sum(-1)
    ok = ((lon <= COMFORT["lon_acc_max"]) & (lon >= -COMFORT["lon_dec_max"])
          & (np.abs(lat) <= COMFORT["lat_acc"]) & (np.linalg.norm(jerk, axis=-1) <= COMFORT["jerk"])
          & (np.abs(lon_jerk) <= COMFORT["lon_jerk"]) & (np.abs(yaw_rate) <= COMFORT["yaw_rate"])
          & (np.abs(yaw_acc) <= COMFORT["yaw_acc"]))
    return ok.all(-1).astype(np.float64)


def _speeds(scene: Scene, traj: np.ndarray) -> np.ndarray:
    """Velocity vectors [N, 8, 2] at the planned poses (finite differences, first from the origin)."""
    prev = np.concatenate([np.zeros_like(traj[:, :1, :2]), traj[:, :-1, :2]], axis=1)
    return (traj[..., :2] - prev) / DT


def _in_front(ego_xyh: np.ndarray, obj_xy: np.ndarray) -> np.ndarray:
    """Whether object centres [..., 2] lie ahead of the ego centre along its heading."""
    h = ego_xyh[..., 2]
    return ((obj_xy[..., 0] - ego_xyh[..., 0]) * np.cos(h) + (obj_xy[..., 1] - ego_xyh[..., 1]) * np.sin(h)) > 0


def collisions(scene: Scene, traj: np.ndarray, headway: bool = False):
    """(NC [N], TTC [N]); `headway`: TTC also fails where the projection meets an object ahead
    where it is now (a time headway under 1 s; `score`)."""
    N = traj.shape[0]
    A = len(scene.agents)
    if A == 0:
        return np.ones(N), np.ones(N)
    t = DT * np.arange(1, 9)
    ego = box_corners(traj, EGO_LENGTH, EGO_WIDTH)                          # [N, 8, 4, 2]
    obj = scene.agents_at(t)                                                 # [A, 8, 3]
    obj_box = box_corners(obj, scene.agent_size[:, 0, None], scene.agent_size[:, 1, None])
    hit = boxes_overlap(ego[:, :, None], np.moveaxis(obj_box, 0, 1)[None])   # [N, 8, A]
    vel = _speeds(scene, traj)
    speed = np.linalg.norm(vel, axis=-1)                                     # [N, 8]
    moving = speed >= STOPPED
    front = _in_front(traj[:, :, None], np.moveaxis(obj, 0, 1)[None, ..., :2])   # [N, 8, A]
    # who ran into whom: where the object was, relative to the ego, one step before
    prev = np.concatenate([np.zeros_like(traj[:, :1]), traj[:, :-1]], axis=1)
    was_front = _in_front(prev[:, :, None], np.moveaxis(scene.agents_at(t - DT), 0, 1)[None, ..., :2])
    static = scene.agent_static[None, None]
    at_fault = hit & ~static & moving[..., None] & was_front
    nc = np.where(at_fault.any((1, 2)), 0.0, np.where((hit & static).any((1, 2)), 0.5, 1.0))

    # TTC: constant-velocity projection of the ego box, objects at the same future time
    ttc_bad = np.zeros(N, dtype=bool)
    for dt in TTC_HORIZON:
        # the objects where they will be (NAVSIM) and, for `headway`, where they are now
        for dt_object in (dt, 0.0) if headway else (dt,):
            ttc_bad |= (_projected_hits(scene, traj, vel, t, dt, dt_object) & ~hit & front
                        & moving[..., None]).any((1, 2))
    return nc, np.where(ttc_bad, 0.0, 1.0)


def _projected_hits(scene: Scene, traj, vel, t, dt, dt_object=None) -> np.ndarray:
    """[N, 8, A]: the ego box moved on at constant velocity for dt meets agent a at time
    t + dt_object (default t + dt)."""
    proj = traj.copy()
    proj[..., :2] += vel * dt
    pbox = box_corners(proj, EGO_LENGTH, EGO_WIDTH)
    at = t + (dt if dt_object is None else dt_object)
    fbox = box_corners(scene.agents_at(at), scene.agent_size[:, 0, None], scene.agent_size[:, 1, None])
    return boxes_overlap(pbox[:, :, None], np.moveaxis(fbox, 0, 1)[None])


def margin(scene: Scene, traj: np.ndarray, horizons=MARGIN_HORIZON) -> np.ndarray:
    """Time margin in [0, 1] [N]: the fraction of `horizons` (s) at which the constant-velocity
    projection of TTC stays clear of every object ahead. Not a PDMS term: the demo world's
    preference-conditioned expert (expert.preferred) trades it against progress."""
    traj = np.asarray(traj, dtype=np.float64)
    N = traj.shape[0]
    if len(scene.agents) == 0:
        return np.ones(N)
    t = DT * np.arange(1, 9)
    vel = _speeds(scene, traj)
    moving = np.linalg.norm(vel, axis=-1) >= STOPPED
    obj = scene.agents_at(t)
    front = _in_front(traj[:, :, None], np.moveaxis(obj, 0, 1)[None, ..., :2])
    clear = np.zeros(N)
    for dt in horizons:
        clear += ~(_projected_hits(scene, traj, vel, t, dt) & front & moving[..., None]).any((1, 2))
    return clear / len(horizons)


def drivable(scene: Scene, traj: np.ndarray) -> np.ndarray:
    corners = box_corners(traj, EGO_LENGTH, EGO_WIDTH)                       # [N, 8, 4, 2]
    return scene.on_road(corners).all((1, 2)).astype(np.float64)


def progress(scene: Scene, traj: np.ndarray) -> np.ndarray:
    """Route progress (m) of the last pose; the ego starts at route arc length 0."""
    s, _ = project(scene.route, scene.route_cum, traj[:, -1, :2])
    return s


def score(scene: Scene, trajectories: np.ndarray, progress_bound: float | None = None,
          headway: bool = False) -> dict:
    """`headway` (a training label of the highway model, README §16a; not NAVSIM's): TTC also
    fails where the ego, projected on by 0.25..1 s, reaches an object ahead where it is now."""
    traj = np.asarray(trajectories, dtype=np.float64)
    single = traj.ndim == 2
    if single:
        traj = traj[None]
    if traj.shape[1:] != (8, 3):
        raise ValueError(f"trajectories must be [N, 8, 3], got {list(traj.shape)}")
    bound = scene.progress_bound if progress_bound is None else progress_bound
    nc, ttc = collisions(scene, traj, headway)
    dac = drivable(scene, traj)
    prog = progress(scene, traj)
    ep = np.clip(prog / bound, 0.0, 1.0) if bound > EP_MIN_BOUND else np.ones(len(traj))
    c = comfort(scene, traj)
    out = {"NC": nc, "DAC": dac, "EP": ep, "TTC": ttc, "C": c,
           "PDMS": nc * dac * (5 * ep + 5 * ttc + 2 * c) / 12, "progress": prog}
    if single:
        out = {k: v[0] for k, v in out.items()}
    return out
