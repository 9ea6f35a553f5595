"""highway-env -> the model's scene (README §16a): the adapter of the closed loop (issue 18).

Public API:
- `SCENARIOS`, `make_env(name, render=False)`: the four highway-env scenarios with the closed
  loop's configuration (continuous action, 5 Hz policy, 15 Hz simulation, reward disabled).
- `Adapter(env, name)` (highway.adapter): call `reset()` after `env.reset`, then `scene()` once per policy step:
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
  left/right when the route turns by more than 0.5 rad within 50 m, else forward (as evadrive/world/world.py);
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

import numpy as np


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
