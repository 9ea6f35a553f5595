"""highway-env -> the model's scene, step by step (README §16a; the frames and what the scene
holds: highway.env's docstring): `Adapter(env, name)`, `reset()` after `env.reset`, then
`scene()` once per policy step, a `SimScene` in the ego frame that `features.encode` turns into
the model's inputs as for the synthetic world; `lane_rollout`, the others' roll-out along the
lane each heads for."""
from __future__ import annotations

from dataclasses import dataclass
from typing import List

import numpy as np

from evadrive.highway.env import (INTENT_S, LANE_STEP, LANE_TAU, POLICY_HZ, ROUTE_AHEAD, SCENARIOS,
                                  VIEW_RADIUS, Frame, prediction)
from evadrive.world import world
from evadrive.world.world import N_HISTORY, TIME_GRID, project, polyline_at


# --- the road network -----------------------------------------------------------------------

def _sample_lane(lane, step=LANE_STEP):
    """Points [n, 2], headings [n] and widths [n] along a lane's centre (highway-env frame)."""
    from highway_env.road.lane import StraightLane
    s = np.arange(0.0, lane.length + step / 2, step)
    if type(lane) is StraightLane:        # the highway's 10 km lanes: vectorised
        pts = lane.start[None] + s[:, None] * lane.direction[None]
        return pts, np.full(len(s), lane.heading), np.full(len(s), lane.width)
    pts = np.array([lane.position(si, 0.0) for si in s])
    return pts, np.array([lane.heading_at(si) for si in s]), np.array([lane.width_at(si) for si in s])


@dataclass
class SimScene:
    """What `features.bev` needs of a scene (a duck-typed world.Scene), built from highway-env."""
    lane_pts: np.ndarray          # [P, 2] lane-centre samples near the ego, ego frame
    lane_heading: np.ndarray      # [P] their heading, ego frame
    lane_width: np.ndarray        # [P]
    route: np.ndarray             # [R, 2] route centreline, ego frame
    route_cum: np.ndarray         # [R] arc length, 0 at the ego
    command: int
    speed_limit: float
    ego_speed: float
    ego_accel: np.ndarray         # [2] (longitudinal, lateral)
    history: np.ndarray           # [4, 3]
    agents: np.ndarray            # [A, len(TIME_GRID), 3]
    agent_size: np.ndarray        # [A, 2]
    agent_static: np.ndarray      # [A]
    agent_kind: List[str] = None
    expert: np.ndarray = None     # [8, 3] the expert plan (training scenes, evadrive/highway/data.py)
    progress_bound: float = 0.0   # EP normaliser (expert.solve)
    road_pts: np.ndarray = None   # [Q, 2] lane centres for the scorer's DAC (training scenes)
    road_width: np.ndarray = None # [Q]
    ego_world: np.ndarray = None  # [3] the ego's pose in highway-env's frame (x, y, heading)
    inputs: dict = None           # training scenes: the model's inputs (evadrive/highway/data.py)
    split: str = "closed-loop"
    index: int = 0

    ego_status = world.Scene.ego_status
    agents_at = world.Scene.agents_at

    def on_road(self, pts: np.ndarray) -> np.ndarray:
        """Whether points [..., 2] lie on the drivable area: within half a lane width plus the
        shoulder of a lane centre (the raster's drivable channel, for the scorer's DAC)."""
        from scipy.spatial import cKDTree
        lanes, width = (self.lane_pts, self.lane_width) if self.road_pts is None else (self.road_pts, self.road_width)
        if len(lanes) == 0:
            return np.zeros(pts.shape[:-1], dtype=bool)
        dist, k = cKDTree(lanes).query(pts.reshape(-1, 2))
        return (dist <= width[k] / 2 + world.SHOULDER).reshape(pts.shape[:-1])

    def map_layers(self, grid: np.ndarray):
        """drivable, route, lane centres, oncoming lanes [4, H, W] on grid [H, W, 2] (README §16)."""
        from scipy.spatial import cKDTree
        g = grid.reshape(-1, 2)
        if len(self.lane_pts) == 0:            # far off the network: no road in view
            return [np.zeros(grid.shape[:-1], dtype=bool)] * 2 + [np.zeros(grid.shape[:-1], dtype=bool)] * 2
        dist, k = cKDTree(self.lane_pts).query(g)
        on_road = dist <= self.lane_width[k] / 2 + world.SHOULDER
        same = np.cos(self.lane_heading) >= 0.0

        def near(mask, tol):
            if not mask.any():
                return np.zeros(len(g), dtype=bool)
            d, j = cKDTree(self.lane_pts[mask]).query(g)
            return d <= (tol if tol is not None else self.lane_width[mask][j] / 2)

        centres = on_road & near(same, 0.5)
        oncoming = on_road & near(~same, None)
        rs, rd = project(self.route, self.route_cum, g)
        route = (np.abs(rd) <= 1.75) & (rs >= -2.0)
        return [m.reshape(grid.shape[:-1]) for m in (on_road, route, centres, oncoming)]


class Adapter:
    """Builds the model's scene from an env at each policy step, keeping the ego's past poses."""

    def __init__(self, env, name: str):
        self.env, self.name = env, name
        self.destination = SCENARIOS[name][3]
        self.dt = 1.0 / POLICY_HZ

    @property
    def road(self):
        return self.env.unwrapped.road

    @property
    def ego(self):
        return self.env.unwrapped.vehicle

    def reset(self):
        """After env.reset: samples the (static) road network once, forgets the past."""
        pts, hd, wd = [], [], []
        for lane in self.road.network.lanes_list():
            p, h, w = _sample_lane(lane)
            pts.append(p), hd.append(h), wd.append(w)
        self.net = (np.concatenate(pts), np.concatenate(hd), np.concatenate(wd))
        from scipy.spatial import cKDTree
        self.net_tree = cKDTree(self.net[0])      # the highway's lanes are 10 km long
        self.past: list = []             # (t, x, y, heading, speed) in highway-env's frame
        self.t = 0.0

    def record(self):
        e = self.ego
        self.past.append((self.t, *e.position, e.heading, e.speed))

    # -- the route
    def route_lanes(self) -> list:
        net, cur = self.road.network, self.ego.lane_index
        seq = [cur]
        path = net.shortest_path(cur[1], self.destination) if self.destination else []
        if self.destination and cur[1] != self.destination and len(path) > 1:
            for a, b in zip(path[:-1], path[1:]):
                seq.append((a, b, min(seq[-1][2], len(net.graph[a][b]) - 1)))
        else:                            # the same lane id on the following roads
            while len(seq) < 6 and seq[-1][1] in net.graph and net.graph[seq[-1][1]]:
                a = seq[-1][1]
                b = next(iter(net.graph[a]))
                seq.append((a, b, min(seq[-1][2], len(net.graph[a][b]) - 1)))
        return seq

    def route_world(self, ahead: float = ROUTE_AHEAD) -> np.ndarray:
        """The route centreline [R, 2] (highway-env frame), from 10 m behind the ego on."""
        net, pts = self.road.network, []
        seq = self.route_lanes()
        s0 = net.get_lane(seq[0]).local_coordinates(self.ego.position)[0]
        total = 0.0
        for i, idx in enumerate(seq):
            lane = net.get_lane(idx)
            lo = s0 - 10.0 if i == 0 else 0.0
            hi = lane.length if i < len(seq) - 1 else max(lane.length, lo + 1.0)
            hi = min(hi, lo + ahead + 10.0 - total)
            s = np.arange(lo, hi, 1.0)
            if len(s):
                pts.extend(lane.position(si, 0.0) for si in s)
                total += hi - lo
            if total >= ahead + 10.0:
                break
        last = net.get_lane(seq[-1])
        if total < ahead + 10.0:         # past the network's end: straight on
            end, h = last.position(last.length, 0.0), last.heading_at(last.length)
            for u in np.arange(1.0, ahead + 10.0 - total, 1.0):
                pts.append(end + u * np.array([np.cos(h), np.sin(h)]))
        return np.array(pts)

    # -- the scene
    def frame(self) -> Frame:
        e = self.ego
        return Frame(e.position[0], e.position[1], e.heading)

    def _history(self, fr: Frame) -> np.ndarray:
        past = np.array(self.past)       # [n, 5], the last is now
        ts = self.t - world.DT * np.arange(N_HISTORY - 1, -1, -1)
        t0, x0, y0, h0, v0 = past[0]
        out = []
        for t in ts:
            if t >= t0 and len(past) > 1:
                x, y = np.interp(t, past[:, 0], past[:, 1]), np.interp(t, past[:, 0], past[:, 2])
                h = np.interp(t, past[:, 0], np.unwrap(past[:, 3]))
            elif t >= t0:
                x, y, h = x0, y0, h0
            else:                        # before the episode: straight back at the first speed
                x, y, h = x0 + v0 * (t - t0) * np.cos(h0), y0 + v0 * (t - t0) * np.sin(h0), h0
            out.append((x, y, h))
        hist = fr.poses(np.array(out))
        hist[-1] = 0.0
        return hist

    def _accel(self) -> np.ndarray:
        if len(self.past) < 2:
            return np.zeros(2)
        (_, _, _, h1, v1), (_, _, _, h2, v2) = self.past[-2], self.past[-1]
        yaw_rate = -np.angle(np.exp(1j * (h2 - h1))) / self.dt     # mirrored: left positive
        return np.array([(v2 - v1) / self.dt, v2 * yaw_rate])

    def _agents(self, fr: Frame):
        """Other vehicles and obstacles in view, rolled out by `lane_rollout`; `self.in_view`
        keeps the objects in the same order (highway.data replaces the roll-out by their future)."""
        e, poses, sizes, static, kinds = self.ego, [], [], [], []
        others = [v for v in self.road.vehicles if v is not e] + \
                 [o for o in self.road.objects if o.collidable]
        self.in_view = [v for v in others if np.linalg.norm(v.position - e.position) <= VIEW_RADIUS]
        for v in self.in_view:
            moving = v in self.road.vehicles and v.speed != 0.0
            if moving and prediction() == "lane":
                xyh = lane_rollout(self.road.network, v.position, v.heading, v.speed, TIME_GRID)
            else:
                vel = v.speed * np.array([np.cos(v.heading), np.sin(v.heading)]) if moving else np.zeros(2)
                xy = v.position[None] + TIME_GRID[:, None] * vel[None]
                xyh = np.concatenate([xy, np.full((len(TIME_GRID), 1), v.heading)], -1)
            poses.append(fr.poses(xyh))
            sizes.append((v.LENGTH, v.WIDTH)), static.append(not moving)
            kinds.append(type(v).__name__)
        n = len(poses)
        return (np.array(poses).reshape(n, len(TIME_GRID), 3), np.array(sizes, dtype=np.float64).reshape(n, 2),
                np.array(static, dtype=bool), kinds)

    def scene(self) -> SimScene:
        """The scene now; records the ego's pose for later histories (call once per step)."""
        self.record()
        fr, e = self.frame(), self.ego
        pts, hd, wd = self.net
        near = np.sort(np.asarray(self.net_tree.query_ball_point(e.position, VIEW_RADIUS), dtype=int))
        route = fr.points(self.route_world())
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(route, axis=0), axis=1))])
        cum -= project(route, cum, np.zeros((1, 2)))[0][0]
        (_, h0), (_, h50) = polyline_at(route, cum, 0.0), polyline_at(route, cum, 50.0)
        turn = float(np.angle(np.exp(1j * (h50 - h0))))
        command = 0 if turn > 0.5 else 2 if turn < -0.5 else 1
        agents, sizes, static, kinds = self._agents(fr)
        limit = getattr(e.lane, "speed_limit", None) or 20.0
        return SimScene(lane_pts=fr.points(pts[near]), lane_heading=fr.headings(hd[near]), lane_width=wd[near],
                        route=route, route_cum=cum, command=command, speed_limit=float(limit),
                        ego_speed=float(e.speed), ego_accel=self._accel(), history=self._history(fr),
                        agents=agents, agent_size=sizes, agent_static=static, agent_kind=kinds,
                        ego_world=np.array([e.position[0], e.position[1], e.heading]))

    def advance(self):
        self.t += self.dt


def lane_rollout(network, position, heading, speed: float, times: np.ndarray) -> np.ndarray:
    """[T, 3] highway-env-frame poses of a vehicle at `times` (s, times[0] = 0 is its pose now):
    its speed kept along the lane it heads for, its offset from that lane's centre decaying with
    time constant LANE_TAU, on to the following lane (`network.next_lane`) past a lane's end.

    The lane it heads for is, of its closest lane and that lane's neighbours, the one whose
    centre is nearest its constant-velocity position INTENT_S ahead. Why not constant velocity
    itself: highway-env's MOBIL drivers abort lane changes, and a car steering back into its lane
    rolled out along its heading leaves the road within 2 s, so the lane behind it looks free
    until it is too late to brake (every rear-end collision of the first highway model)."""
    position = np.asarray(position, dtype=np.float64)
    ahead = position + INTENT_S * speed * np.array([np.cos(heading), np.sin(heading)])
    closest = network.get_closest_lane_index(position, heading)
    index = min([closest] + network.side_lanes(closest),
                key=lambda li: abs(network.get_lane(li).local_coordinates(ahead)[1]))
    lane = network.get_lane(index)
    s0, lat0 = lane.local_coordinates(position)
    out = np.empty((len(times), 3))
    out[0] = (position[0], position[1], heading)
    base = s0                          # arc length on the current lane = base + travelled
    for i, t in enumerate(times[1:], 1):
        travelled = speed * t
        for _ in range(8):             # past the lane's end, on to the next one
            if base + travelled <= lane.length or not np.isfinite(lane.length):
                break
            nxt = network.next_lane(index, position=lane.position(base + travelled, 0.0))
            if nxt == index:
                break
            base -= lane.length
            index, lane = nxt, network.get_lane(nxt)
        s = base + travelled
        lat = lat0 * np.exp(-t / LANE_TAU)
        xy = lane.position(s, lat)
        h = lane.heading_at(s) - np.arctan2(lat / LANE_TAU, max(speed, 1e-3))
        out[i] = (xy[0], xy[1], h)
    return out
