"""highway-env -> the model's scene (README §16a): the adapter of the closed loop (issue 18).

Public API:
- `SCENARIOS`, `make_env(name, render=False)`: the four highway-env scenarios with the closed
  loop's configuration (continuous action, 5 Hz policy, 15 Hz simulation, reward disabled).
- `Adapter(env, name)`: call `reset()` after `env.reset`, then `scene()` once per policy step:
  a `SimScene` in the ego frame that `features.encode` turns into the model's inputs exactly as
  for the synthetic world (same raster, same channels, same projection).
- `Frame`: the ego frame at one instant, to and from highway-env's world coordinates.

Frames. highway-env draws on a screen: x to the right, y *down*, headings turning from +x
towards +y. Seen from a driver going along +x, y points to the right, so highway-env's world is
the mirror image of the contract's (x forward, y left, heading counter-clockwise, README §1).
Every point is mirrored (y -> -y, heading -> -heading) and then expressed relative to the ego's
pose; the steering angle the controller computes (left positive) is negated back for the env.

What the scene holds (the fields `features.bev` reads; README §16's channels):
- drivable area: within half a lane width plus the synthetic world's 0.5 m shoulder of any lane
  centre of the simulator's road network (`road.network`, lanes sampled every 0.25 m with
  `lane.position`, `heading_at`, `width_at`);
- lane centres (same direction as the ego, within 0.5 m) and oncoming lanes (within half a lane
  width): a lane point counts as oncoming where its heading points against the ego's (the
  synthetic world only has with- and against-traffic lanes; crossing lanes at an intersection
  fall on whichever side their angle is);
- the route: the ego's current lane, then the lanes of the network's shortest path to the
  scenario's destination (roundabout `nxs`, intersection the env's `destination`), or, without a
  destination (highway, merge), the same lane id on the following roads; the command is
  left/right when the route turns by more than 0.5 rad within 50 m, else forward (as world.py);
- other vehicles and obstacles on world.TIME_GRID: each vehicle rolled out along the lane it
  heads for (`lane_rollout`; `prediction()` "cv" keeps the constant-velocity roll-out the
  highway models up to v4 saw), obstacles static; training data takes the simulator's own
  future for the scorer's labels, and this roll-out for the inputs, as inference;
- ego speed, acceleration (finite differences over policy steps; lateral = v * yaw rate) and
  the 4-pose 2 Hz history, interpolated from the poses the adapter kept at earlier steps and
  extrapolated backwards at constant speed before the episode's first step.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import List

import numpy as np

from . import world
from .world import N_HISTORY, TIME_GRID, project, polyline_at

POLICY_HZ, SIM_HZ = 5, 15
# (highway-env id, config overrides, episode length s, destination node)
SCENARIOS = {
    "highway": ("highway-v0", {"vehicles_count": 20, "lanes_count": 4}, 15.0, None),
    "merge": ("merge-v0", {}, 20.0, None),
    "roundabout": ("roundabout-v0", {}, 11.0, "nxs"),
    "intersection": ("intersection-v0", {}, 13.0, "o1"),
}
LANE_STEP = 0.25          # m between lane samples: exact enough for the 0.5 m centre-line test
VIEW_RADIUS = 90.0        # m around the ego kept for the raster (x in [-8, 56), |y| <= 16)
ROUTE_AHEAD = 130.0       # m of route ahead of the ego
INTENT_S = 1.0            # s ahead of the constant-velocity position that picks the lane
LANE_TAU = 1.0            # s, the decay of a vehicle's offset from its lane's centre


# the others' roll-out in the inputs: "lane" (`lane_rollout`) or "cv" (constant velocity, what
# the highway models up to v4 were trained on); EVADRIVE_HIGHWAY_PREDICTION selects
def prediction() -> str:
    return os.environ.get("EVADRIVE_HIGHWAY_PREDICTION", "lane")


def make_env(name: str, render: bool = False, overrides: dict = None):
    """The scenario's env (the bare highway-env class, no gymnasium wrappers), configured for
    continuous control, with its reward switched off: it is not used here, and merge-v0's reward
    code breaks on a continuous action (already inside the constructor's reset)."""
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the envs)
    from gymnasium.envs.registration import load_env_creator

    if render and os.environ.get("SDL_VIDEODRIVER", "dummy") == "dummy":
        # highway-env's viewer draws nothing under SDL's "dummy" driver; "offscreen" is headless too
        os.environ["SDL_VIDEODRIVER"] = "offscreen"
    env_id, extra, duration, _ = SCENARIOS[name]
    extra = {**extra, **(overrides or {})}
    base = load_env_creator(gym.spec(env_id).entry_point)
    shipped = _idm_shipped()

    def reset(self, *, seed=None, options=None):
        from highway_env.vehicle.behavior import IDMVehicle
        for k, v in shipped.items():
            setattr(IDMVehicle, k, v)
        return base.reset(self, seed=seed, options=options)

    cls = type(base.__name__ + "NoReward", (base,),
               {"_reward": lambda self, action: 0.0, "_rewards": lambda self, action: {},
                "define_spaces": _unobserved_spaces(base), "reset": reset})
    config = {"action": {"type": "ContinuousAction"}, "policy_frequency": POLICY_HZ,
              "simulation_frequency": SIM_HZ, "duration": duration, "offroad_terminal": False,
              "offscreen_rendering": render,
              **extra}
    return cls(config=config, render_mode="rgb_array" if render else None)


# highway-env's intersection env writes three IDM parameters on the *class* of its other
# vehicles (IntersectionEnv._make_vehicles: jam distance 7 m, comfort accelerations +6 / -3 m/s^2
# where highway-env ships 10 m, +3, -5), so every env of a process that had run one intersection
# episode drove its traffic, and its IDM ego, with them; which training and DAgger episodes did
# depended on what each worker process had run before (stop 31). make_env's envs put
# highway-env's values back before each reset; an intersection env sets its own again inside it.
IDM_PARAMETERS = ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN")
_IDM_SHIPPED = {}


def _idm_shipped() -> dict:
    """highway-env's own IDM parameters, read once, before any env of this module has reset."""
    if not _IDM_SHIPPED:
        from highway_env.vehicle.behavior import IDMVehicle
        _IDM_SHIPPED.update({k: getattr(IDMVehicle, k) for k in IDM_PARAMETERS})
    return _IDM_SHIPPED


class _Unobserved:
    """An observation type whose `observe()` is None: the adapter reads the road itself, and
    highway-env's Kinematics observation (a pandas frame per step, read by no one here) was a
    third of an episode's time. Observing changes nothing in the simulation (tested)."""

    def __init__(self, inner):
        self.inner = inner

    def observe(self):
        return None

    def __getattr__(self, name):
        return getattr(self.inner, name)


def _unobserved_spaces(base):
    def define_spaces(self):
        base.define_spaces(self)
        self.observation_type = _Unobserved(self.observation_type)
    return define_spaces


# --- frames ---------------------------------------------------------------------------------

def mirror(xy):
    """highway-env world -> a right-handed world (y left)."""
    xy = np.asarray(xy, dtype=np.float64)
    return np.stack([xy[..., 0], -xy[..., 1]], -1)


class Frame:
    """The ego frame at one instant; `pose` is the ego's highway-env (x, y, heading)."""

    def __init__(self, x: float, y: float, heading: float):
        self.origin = mirror([x, y])
        self.h = -float(heading)
        self.c, self.s = np.cos(self.h), np.sin(self.h)

    def points(self, xy_hw):
        d = mirror(xy_hw) - self.origin
        return np.stack([self.c * d[..., 0] + self.s * d[..., 1], -self.s * d[..., 0] + self.c * d[..., 1]], -1)

    def headings(self, heading_hw):
        return np.angle(np.exp(1j * (-np.asarray(heading_hw, dtype=np.float64) - self.h)))

    def poses(self, xyh_hw):
        xyh_hw = np.asarray(xyh_hw, dtype=np.float64)
        return np.concatenate([self.points(xyh_hw[..., :2]), self.headings(xyh_hw[..., 2])[..., None]], -1)

    def to_world(self, xyh_ego):
        """Ego-frame poses [..., 3] -> highway-env (x, y, heading)."""
        p = np.asarray(xyh_ego, dtype=np.float64)
        x = self.origin[0] + self.c * p[..., 0] - self.s * p[..., 1]
        y = self.origin[1] + self.s * p[..., 0] + self.c * p[..., 1]
        return np.stack([x, -y, -(p[..., 2] + self.h)], -1)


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
    expert: np.ndarray = None     # [8, 3] the expert plan (training scenes, highway_data.py)
    progress_bound: float = 0.0   # EP normaliser (expert.solve)
    road_pts: np.ndarray = None   # [Q, 2] lane centres for the scorer's DAC (training scenes)
    road_width: np.ndarray = None # [Q]
    ego_world: np.ndarray = None  # [3] the ego's pose in highway-env's frame (x, y, heading)
    inputs: dict = None           # training scenes: the model's inputs (highway_data.py)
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
        keeps the objects in the same order (highway_data replaces the roll-out by their future)."""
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


def use_idm(env, destination, target_speed: float = None, noise: tuple = None):
    """Replaces the ego by highway-env's IDM/MOBIL vehicle (same pose and speed): it drives itself
    (the closed loop's IDM/MOBIL baseline, the training episodes' driver). Training episodes may
    give it another `target_speed` (m/s) and `noise = (rng, steering rad, acceleration m/s^2)`:
    Ornstein-Uhlenbeck perturbations (1 s correlation time, those stationary deviations) added
    to its actions, so the scenes include states off the lane centre and away from the speed a
    perfect driver keeps, labelled with the way back (noise injection, as DART)."""
    from highway_env.vehicle.behavior import IDMVehicle
    u = env.unwrapped
    ego = u.vehicle
    cls = IDMVehicle if noise is None else _noisy_idm(*noise)
    idm = cls(u.road, ego.position.copy(), heading=ego.heading, speed=ego.speed, target_speed=target_speed)
    if destination:
        idm.plan_route_to(destination)
    u.road.vehicles[u.road.vehicles.index(ego)] = idm
    u.vehicle = idm


def _noisy_idm(rng, steer_sd: float, accel_sd: float):
    from highway_env.vehicle.behavior import IDMVehicle

    class NoisyIDM(IDMVehicle):
        dt = 1.0 / SIM_HZ            # act() runs once per simulation frame
        state = np.zeros(2)

        def act(self, action=None):
            super().act(action)
            if self.crashed:
                return
            a = np.exp(-self.dt)     # OU with a 1 s correlation time
            self.state = a * self.state + np.sqrt(1 - a * a) * rng.standard_normal(2) * (steer_sd, accel_sd)
            if self.speed < 1.0:     # no noise pushes a stopped car backwards
                self.state[1] = max(self.state[1], 0.0)
            self.action = {**self.action, "steering": float(np.clip(self.action["steering"] + self.state[0],
                                                                  -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE)),
                           "acceleration": float(self.action["acceleration"] + self.state[1])}
    return NoisyIDM
