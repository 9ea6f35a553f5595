"""A seeded synthetic driving world (numpy only): the scenes the demo model trains and is scored on.

Public API (used by evadrive/world/labelled.py, which labels each scene with the expert's plan):
- `build(split, index) -> Scene`: scene `index` of split `"train"`, `"val"` or `"test"`; the
  numpy seed is `SPLITS[split] + index`, so a scene is rebuilt exactly from (split, index).
  Its `expert` and `progress_bound` are left unset: `labelled.generate(split, index)` is the
  scene with them (the expert, evadrive/world/expert.py, plans over this module's geometry, so this module
  does not import it).
- `Scene`: everything the scorer, the feature encoder and the pictures need, in the ego frame at
  t = 0 (x forward, y left, heading counter-clockwise, metres, radians, as README §1).
- Geometry helpers shared with scorer/features: `project(polyline, cum, pts)`, `box_corners`,
  `polyline_at(polyline, cum, s)`.

World model: a road is a reference line (the centreline of the rightmost lane) with a curvature
profile (gentle bends, or a left/right turn of radius 25-60 m starting 10-40 m ahead). Lanes are
offsets of it, `lane_width` apart; the leftmost lane may carry oncoming traffic. The drivable area
is the road (all lanes plus a 0.5 m shoulder). The route is one same-direction lane (the ego's or
a neighbour, e.g. around an obstacle); the driving command is left/right when the route turns by
more than 0.5 rad within 50 m, else forward. Vehicles move at constant speed along their lane
(cut-in vehicles also at a constant lateral speed towards the ego lane); static obstacles stand
still. Agent poses are tabulated on `TIME_GRID` (0..5 s, 0.25 s steps).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List

import numpy as np

SPLITS = {"train": 0, "val": 1_000_000, "test": 2_000_000}
DT = 0.5                      # README §1: poses at 0.5 s
N_POSES = 8
N_HISTORY = 4
TIME_GRID = np.arange(21) * 0.25     # agents' tabulated times, s
EGO_LENGTH, EGO_WIDTH = 4.9, 2.0     # the pose is the box centre
LANE_WIDTH = 3.5
SHOULDER = 0.5
S_RANGE = (-60.0, 160.0)             # reference line extent, m (ego at s = 0)
COMMANDS = ("left", "forward", "right", "unknown")   # README §1's one-hot order


@dataclass
class Scene:
    split: str
    index: int
    ref: np.ndarray               # [S, 2] reference line (rightmost lane centre), ego frame
    ref_cum: np.ndarray           # [S] arc length of ref (s = 0 at the ego's station)
    lane_offsets: np.ndarray      # [n_lanes] lateral offset d of each lane centre from ref
    lane_dirs: np.ndarray         # [n_lanes] +1 with the ego, -1 oncoming
    lanes: np.ndarray             # [n_lanes, S, 2] lane centrelines
    road_d: tuple                 # (d_min, d_max) of the drivable area in ref's (s, d) frame
    drivable: np.ndarray          # [Q, 2] drivable polygon (left edge then right edge reversed)
    route: np.ndarray             # [R, 2] route centreline (ahead of the ego)
    route_cum: np.ndarray         # [R] arc length along the route
    route_lane: int
    ego_lane: int
    command: int                  # index into COMMANDS
    speed_limit: float
    ego_speed: float              # m/s along the heading
    ego_accel: np.ndarray         # [2] (longitudinal, lateral) m/s^2
    history: np.ndarray           # [4, 3] poses at t = -1.5, -1, -0.5, 0 (last = origin)
    agents: np.ndarray            # [A, len(TIME_GRID), 3] poses of every object over time
    agent_size: np.ndarray        # [A, 2] (length, width)
    agent_static: np.ndarray      # [A] bool: static obstacle (NC 0.5 on contact)
    agent_kind: List[str] = field(default_factory=list)
    expert: np.ndarray = None     # [8, 3] the expert plan (evadrive/world/expert.py)
    progress_bound: float = 0.0   # EP normaliser: best safe expert-proposal progress, m

    @property
    def ego_status(self) -> np.ndarray:
        """README §1 ego status: command one-hot, (vx, vy), (ax, ay) in the ego frame."""
        e = np.zeros(8, dtype=np.float32)
        e[self.command] = 1.0
        e[4:6] = (self.ego_speed, 0.0)
        e[6:8] = self.ego_accel
        return e

    def on_road(self, pts: np.ndarray) -> np.ndarray:
        """Whether points [..., 2] lie on the drivable area (the road band of ref's (s, d) frame)."""
        s, d = project(self.ref, self.ref_cum, pts)
        return (d >= self.road_d[0]) & (d <= self.road_d[1]) & (s >= self.ref_cum[0]) & (s <= self.ref_cum[-1])

    def agents_at(self, t) -> np.ndarray:
        """Object poses [A, ..., 3] at times t (s, any shape), linear in TIME_GRID."""
        t = np.asarray(t, dtype=np.float64)
        u = np.clip(t / 0.25, 0, len(TIME_GRID) - 1)
        i0 = np.minimum(np.floor(u).astype(int), len(TIME_GRID) - 2)
        f = (u - i0)[None, ..., None]
        a0, a1 = self.agents[:, i0], self.agents[:, i0 + 1]
        dh = np.angle(np.exp(1j * (a1[..., 2] - a0[..., 2])))
        out = a0 + f * (a1 - a0)
        out[..., 2] = a0[..., 2] + f[..., 0] * dh
        return out


# --- geometry -----------------------------------------------------------------------------

def project(line: np.ndarray, cum: np.ndarray, pts: np.ndarray):
    """Nearest-point projection of pts [..., 2] onto a polyline [S, 2] with arc length cum [S].

    Returns (s, d): arc length of the foot point (extrapolated past the ends) and signed
    lateral offset (left of the direction of travel positive). The foot point is searched on
    the two segments next to the nearest vertex (the world's polylines are smooth, 1 m apart).
    """
    from scipy.spatial import cKDTree
    p = pts.reshape(-1, 2)
    k = cKDTree(line).query(p)[1]
    last = len(line) - 2
    best = None
    for seg in (np.clip(k - 1, 0, last), np.clip(k, 0, last)):
        a, ab = line[seg], line[seg + 1] - line[seg]
        L = np.linalg.norm(ab, axis=-1)
        ap = p - a
        u = (ap * ab).sum(-1) / L ** 2
        # only the end segments extrapolate (points beyond the line keep a meaningful s)
        uc = np.where((seg == 0) & (u < 0), u, np.where((seg == last) & (u > 1), u, np.clip(u, 0, 1)))
        dist = np.linalg.norm(ap - uc[:, None] * ab, axis=-1)
        s = cum[seg] + uc * L
        d = (ab[:, 0] * ap[:, 1] - ab[:, 1] * ap[:, 0]) / L
        if best is None:
            best = (dist, s, d)
        else:
            take = dist < best[0]
            best = (np.where(take, dist, best[0]), np.where(take, s, best[1]), np.where(take, d, best[2]))
    shape = pts.shape[:-1]
    return best[1].reshape(shape), best[2].reshape(shape)


def polyline_at(line: np.ndarray, cum: np.ndarray, s):
    """Point [..., 2] and heading [...] at arc length s (linear; clamped to the ends)."""
    s = np.clip(np.asarray(s, dtype=np.float64), cum[0], cum[-1])
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(cum) - 2)
    f = (s - cum[k]) / (cum[k + 1] - cum[k])
    d = line[k + 1] - line[k]
    return line[k] + f[..., None] * d, np.arctan2(d[..., 1], d[..., 0])


def box_corners(xyh: np.ndarray, length, width) -> np.ndarray:
    """Corners [..., 4, 2] of boxes centred at xyh [..., 3] (length along the heading)."""
    c, s = np.cos(xyh[..., 2]), np.sin(xyh[..., 2])
    hl, hw = np.asarray(length) / 2, np.asarray(width) / 2
    fx, fy = c * hl, s * hl            # half-length along the heading
    lx, ly = -s * hw, c * hw           # half-width to the left
    x, y = xyh[..., 0], xyh[..., 1]
    return np.stack([np.stack([x + fx + lx, y + fy + ly], -1), np.stack([x + fx - lx, y + fy - ly], -1),
                     np.stack([x - fx - lx, y - fy - ly], -1), np.stack([x - fx + lx, y - fy + ly], -1)], -2)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether rectangles a [..., 4, 2] and b [..., 4, 2] (broadcast) overlap -> bool [...].

    Only pairs whose circumscribed circles meet get the separating-axis test: on a road most
    pairs are far apart, and testing them all was 85% of a critic training step (the scorer's
    NC and TTC checks, [N, 8, A] pairs each). The answer is the test's on every pair (tested)."""
    a, b = np.asarray(a), np.asarray(b)
    ca, cb = a.mean(-2), b.mean(-2)                                   # centres, before broadcasting
    ra = np.sqrt(((a - ca[..., None, :]) ** 2).sum(-1)).max(-1)       # circumradii
    rb = np.sqrt(((b - cb[..., None, :]) ** 2).sum(-1)).max(-1)
    near = ((ca - cb) ** 2).sum(-1) <= (ra + rb) ** 2 * (1 + 1e-9) + 1e-12
    out = np.zeros(near.shape, dtype=bool)
    if near.any():
        shape = near.shape + (4, 2)
        out[near] = separating_axes_overlap(np.broadcast_to(a, shape)[near], np.broadcast_to(b, shape)[near])
    return out


def separating_axes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test for rectangles a [..., 4, 2], b [..., 4, 2] (broadcast) -> bool [...]."""
    a, b = np.broadcast_arrays(a, b)
    axes = np.concatenate([a[..., 1:3, :] - a[..., 0:2, :], b[..., 1:3, :] - b[..., 0:2, :]], -2)  # [..., 4, 2]
    pa = np.einsum("...kc,...jc->...kj", axes, a)      # [..., axis, corner]
    pb = np.einsum("...kc,...jc->...kj", axes, b)
    sep = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
    return ~sep.any(-1)


def _offset(line, heading, d):
    n = np.stack([-np.sin(heading), np.cos(heading)], -1)
    return line + np.asarray(d)[..., None, None] * n if np.ndim(d) else line + d * n


# --- the generator ------------------------------------------------------------------------

def _curvature(g, s):
    """Curvature profile along s and the turn direction (+1 left, -1 right, 0 none)."""
    kind = g.choice(["gentle", "turn"], p=[0.6, 0.4])
    if kind == "gentle":
        k0, k1 = g.uniform(-1 / 250, 1 / 250), g.uniform(-1 / 20000, 1 / 20000)
        return k0 + k1 * np.clip(s, 0, None), 0, np.inf
    sign = g.choice([-1, 1])
    radius = g.uniform(25, 60)
    start = g.uniform(10, 40)
    end = start + 0.5 * np.pi * radius * g.uniform(0.6, 1.0)
    # 8 m clothoid entry and exit, so the heading of the road is smooth
    ramp = np.clip((s - start) / 8, 0, 1) * np.clip((end - s) / 8, 0, 1)
    return sign * ramp / radius, sign, radius


def build(split: str, index: int) -> Scene:
    """Scene `index` of `split` (seed SPLITS[split] + index), without its expert plan."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {list(SPLITS)}")
    g = np.random.default_rng(SPLITS[split] + int(index))
    s = np.arange(S_RANGE[0], S_RANGE[1] + 0.5, 1.0)
    kappa, turn, radius = _curvature(g, s)
    # heading and position of the reference line, ref(0) = origin heading 0 (world frame)
    psi = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]))])
    psi -= np.interp(0.0, s, psi)
    xy = np.stack([np.concatenate([[0.0], np.cumsum(np.cos(0.5 * (psi[1:] + psi[:-1])))]),
                   np.concatenate([[0.0], np.cumsum(np.sin(0.5 * (psi[1:] + psi[:-1])))])], -1)
    xy -= np.array([np.interp(0.0, s, xy[:, 0]), np.interp(0.0, s, xy[:, 1])])

    n_same = int(g.choice([1, 2, 3], p=[0.2, 0.5, 0.3]))
    n_onc = int(g.random() < 0.4)
    n_lanes = n_same + n_onc
    offsets = LANE_WIDTH * np.arange(n_lanes)
    dirs = np.array([1] * n_same + [-1] * n_onc)
    ego_lane = int(g.integers(n_same))
    speed_limit = float(g.choice([8.3, 11.1, 13.9, 16.7, 20.0]))
    if turn:
        speed_limit = min(speed_limit, float(np.sqrt(3.0 * radius)))

    # the ego: on its lane at s = 0, small lateral offset; moved so it is the origin
    d_ego = offsets[ego_lane] + g.normal(0, 0.25)
    # psi(0) = 0, so the ego frame is the world frame shifted by the ego's position
    ref = xy - _offset(xy, psi, d_ego)[int(np.searchsorted(s, 0.0))]
    lanes = np.stack([_offset(ref, psi, d) for d in offsets])
    d_min, d_max = -LANE_WIDTH / 2 - SHOULDER, offsets[-1] + LANE_WIDTH / 2 + SHOULDER
    drivable = np.concatenate([_offset(ref, psi, d_max), _offset(ref, psi, d_min)[::-1]])

    speed = float(np.clip(g.uniform(0, 1.15) * speed_limit, 0, 20))
    accel = float(g.uniform(-1.5, 1.5)) if speed > 2 else float(g.uniform(0, 1.5))
    k0 = float(np.interp(0.0, s, kappa))
    hist_t = -DT * np.arange(N_HISTORY - 1, -1, -1)
    s_past = np.array([-np.trapezoid(np.maximum(speed + accel * np.linspace(t, 0, 20), 0), dx=-t / 19)
                       if t < 0 else 0.0 for t in hist_t])
    hp, hh = polyline_at(_offset(ref, psi, d_ego), s, s_past)
    history = np.concatenate([hp, hh[:, None]], -1)
    history[-1] = 0.0

    agents, sizes, static, kinds = [], [], [], []

    def add_mover(kind, lane, s0, v, d_rate=0.0, d_target=None, size=(4.6, 1.9)):
        t = TIME_GRID
        sd = dirs[lane]
        st = s0 + sd * v * t
        d0 = offsets[lane]
        dt_ = d0 + d_rate * t
        if d_target is not None:
            dt_ = np.clip(dt_, min(d0, d_target), max(d0, d_target))
        pos, hd = polyline_at(ref, s, st)
        nrm = np.stack([-np.sin(hd), np.cos(hd)], -1)
        pos = pos + dt_[:, None] * nrm
        heading = hd + (np.pi if sd < 0 else 0.0) + np.arctan2(np.gradient(dt_, t), max(v, 0.1)) * sd
        agents.append(np.concatenate([pos, heading[:, None]], -1))
        sizes.append(size)
        static.append(v == 0.0 and kind == "static")
        kinds.append(kind)

    same = [j for j in range(n_same)]
    # objects ahead start beyond a comfortable stopping distance, so every scene has a safe plan
    d_stop = speed ** 2 / (2 * 3.0) + 0.6 * speed + 6.0
    # the vehicle ahead, slower than the limit
    if g.random() < 0.65:
        add_mover("lead", ego_lane, d_stop + g.uniform(4, 45), g.uniform(0.0, 0.9) * speed_limit)
    # traffic on the other same-direction lanes
    for j in same:
        if j != ego_lane and g.random() < 0.6:
            add_mover("neighbour", j, g.uniform(-25, 50), g.uniform(0.5, 1.0) * speed_limit)
    # a vehicle cutting in from a neighbouring lane
    nb = [j for j in same if abs(j - ego_lane) == 1]
    if nb and g.random() < 0.3:
        j = int(g.choice(nb))
        add_mover("cut_in", j, max(6.0, 0.8 * speed) + g.uniform(0, 20), g.uniform(0.4, 0.9) * max(speed, 4.0),
                  d_rate=np.sign(offsets[ego_lane] - offsets[j]) * g.uniform(0.6, 1.2),
                  d_target=offsets[ego_lane])
    # oncoming traffic
    if n_onc:
        for _ in range(int(g.integers(0, 3))):
            add_mover("oncoming", n_lanes - 1, g.uniform(0, 110), g.uniform(0.5, 1.0) * speed_limit)
    # a vehicle behind
    if g.random() < 0.3:
        add_mover("behind", ego_lane, g.uniform(-25, -9), g.uniform(0.6, 1.0) * max(speed, 3.0))
    # a static obstacle: in the ego lane (the route then leaves it where it can) or on the edge
    route_lane = ego_lane
    if g.random() < 0.35:
        s_obs = d_stop + g.uniform(5, 45)
        if g.random() < 0.6:
            lane, d_obs, size = ego_lane, offsets[ego_lane] + g.normal(0, 0.3), (g.uniform(1, 4.6), g.uniform(1, 2))
            free = [j for j in nb if j in same]
            if free:
                route_lane = int(g.choice(free))
        else:
            lane, d_obs, size = 0, d_min + 1.1, (4.6, 1.9)       # parked on the right edge
        pos, hd = polyline_at(ref, s, np.array([s_obs]))
        pos = pos[0] + d_obs * np.array([-np.sin(hd[0]), np.cos(hd[0])])
        agents.append(np.tile(np.array([pos[0], pos[1], hd[0]]), (len(TIME_GRID), 1)))
        sizes.append(size), static.append(True), kinds.append("static")
    elif len(same) > 1 and g.random() < 0.2:
        route_lane = int(g.choice(nb))                          # the route asks for a lane change

    # objects never start on top of the ego or of each other
    ego_box = box_corners(np.zeros(3), EGO_LENGTH + 1.0, EGO_WIDTH + 0.6)
    keep = []
    for a in range(len(agents)):
        ca = box_corners(agents[a][0], sizes[a][0] + 0.5, sizes[a][1] + 0.3)
        if boxes_overlap(ca, ego_box):
            continue
        if any(boxes_overlap(ca, box_corners(agents[b][0], *sizes[b])) for b in keep):
            continue
        keep.append(a)
    agents = np.array([agents[a] for a in keep]).reshape(len(keep), len(TIME_GRID), 3)
    sizes = np.array([sizes[a] for a in keep], dtype=np.float64).reshape(len(keep), 2)
    static = np.array([static[a] for a in keep], dtype=bool)
    kinds = [kinds[a] for a in keep]

    # the route: the route lane ahead of (and a little behind) the ego
    i0 = int(np.searchsorted(s, -10.0))
    route = lanes[route_lane][i0:]
    route_cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(route, axis=0), axis=1))])
    route_cum -= project(route, route_cum, np.zeros((1, 2)))[0][0]
    dpsi = np.interp(50.0, s, psi) - np.interp(0.0, s, psi)
    command = 0 if dpsi > 0.5 else 2 if dpsi < -0.5 else 1
    return Scene(split=split, index=int(index), ref=ref, ref_cum=s.copy(), lane_offsets=offsets,
                 lane_dirs=dirs, lanes=lanes, road_d=(float(d_min), float(d_max)), drivable=drivable,
                 route=route, route_cum=route_cum, route_lane=route_lane, ego_lane=ego_lane,
                 command=command, speed_limit=speed_limit, ego_speed=speed,
                 ego_accel=np.array([accel, speed ** 2 * k0]), history=history, agents=agents,
                 agent_size=sizes, agent_static=static, agent_kind=kinds)
