"""Closed-loop driving in highway-env through the running gRPC server (issue 18; README §16a).

    python -m evadrive.closed_loop [--episodes 20] [--variation-episodes 8] [--out models/eval]
                                   [--addr HOST:PORT] [--scenarios highway,merge,roundabout,intersection]

At each 5 Hz policy step the env's state goes through the adapter (`highway.Adapter`) and the
feature encoder, one Plan goes over gRPC to the server (the real binary, through the Python
client; started here on loopback with its embedded default model unless `--addr` names a running
one), and a tracking controller (pure pursuit for steering, a PI speed controller with the plan's
acceleration as feed-forward) turns the returned trajectory into highway-env's continuous action
(acceleration, steering). A plan whose encode + Plan time exceeds the step period (200 ms) is a
deadline miss: it is counted and dropped, and the car keeps following its previous plan.

Drivers: the served model (K, preset); highway-env's own IDM/MOBIL ego (the ego is replaced by an
`IDMVehicle` with the scenario's destination; it drives itself); constant velocity (the current
speed along the route, through the same controller).

Metrics per episode (`run_episode`): collision (the ego crashed), off-road (the ego's centre left
its closest lane at some step, highway-env's `on_road`), route completion (1 if the scenario's
goal was reached, merge's end line or an intersection exit, else the distance travelled along the
route over the distance at the ego's initial speed for the whole episode, capped at 1), mean
speed, mean absolute longitudinal jerk (from the speeds at the policy steps), Plan latency and
deadline misses. Evaluation seeds are `EVAL_SEED0 + i`: no model has been trained on highway-env,
and seeds below 5 000 000 are left to a future highway-env training set.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

from . import features, highway
from .world import polyline_at

EVAL_SEED0 = 5_000_000
PERIOD = 1.0 / highway.POLICY_HZ        # s, the deadline of one plan
PLAN_DT = 0.5                           # s between the plan's poses (README §1)
A_MAX, STEER_MAX = 5.0, np.pi / 4       # ContinuousAction's ranges
LENGTH = 5.0                            # highway-env's vehicle length; the pose is its centre


# --- tracking ---------------------------------------------------------------------------------

class Tracker:
    """Pure pursuit on the plan's path plus a PI controller on the plan's speed profile.

    A plan is the ego's pose at planning time followed by the model's 8 poses (0.5 .. 4 s), in
    highway-env's world frame; it is followed until a new plan replaces it (or, after a deadline
    miss, for longer: past its end the path goes straight on at its last speed)."""

    KP, KI, I_MAX = 1.0, 0.2, 5.0

    def __init__(self, dt: float = PERIOD):
        self.dt, self.integral = dt, 0.0
        self.plan, self.t0 = None, 0.0

    def set_plan(self, poses_world: np.ndarray, t0: float):
        self.plan, self.t0 = poses_world, t0

    def action(self, fr: highway.Frame, speed: float, t: float) -> np.ndarray:
        pts = fr.points(self.plan[:, :2])                       # ego frame now
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        v_seg = seg / PLAN_DT                                   # speed over each 0.5 s
        # the path, extended straight past its end so a lookahead point always exists
        d = pts[-1] - pts[-2] if seg[-1] > 1e-3 else np.array([np.cos(self.plan[-1, 2]), -np.sin(self.plan[-1, 2])])
        path = np.concatenate([pts, pts[-1] + np.outer(np.arange(1, 61), d / max(np.linalg.norm(d), 1e-6))])
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
        i = int(np.argmin(np.linalg.norm(path, axis=1)))        # the path point nearest the ego
        ld = max(5.0, 1.0 * speed)                              # lookahead: 1 s, at least 5 m
        (target, _) = polyline_at(path, cum, cum[i] + ld)
        alpha = np.arctan2(target[1], target[0])
        kappa = 2.0 * np.sin(alpha) / max(np.linalg.norm(target), 1e-3)
        # highway-env's bicycle turns at v sin(beta) / (L/2), beta = atan(tan(delta) / 2)
        beta = np.arcsin(np.clip(kappa * LENGTH / 2, -1.0, 1.0))
        delta = np.arctan(2.0 * np.tan(beta))
        tau = t - self.t0
        mids = PLAN_DT * (np.arange(len(v_seg)) + 0.5)
        v_ref = float(np.interp(tau + self.dt / 2, mids, v_seg))
        a_ff = float(np.interp(tau + self.dt / 2, mids[1:] - PLAN_DT / 2, np.diff(v_seg) / PLAN_DT)) \
            if tau + self.dt / 2 < mids[-1] else 0.0
        e = v_ref - speed
        self.integral = float(np.clip(self.integral + e * self.dt, -self.I_MAX, self.I_MAX))
        accel = a_ff + self.KP * e + self.KI * self.integral
        # the contract's steering is left positive; highway-env's is mirrored
        return np.array([np.clip(accel / A_MAX, -1, 1), np.clip(-delta / STEER_MAX, -1, 1)])


def constant_velocity(scene, speed: float) -> np.ndarray:
    """[8, 3] ego-frame poses: the current speed along the route (the lane-keeping baseline)."""
    t = PLAN_DT * np.arange(1, 9)
    p, h = polyline_at(scene.route, scene.route_cum, speed * t)
    return np.concatenate([p, h[:, None]], -1)


# --- one episode ------------------------------------------------------------------------------

def _use_idm(env, destination):
    """Replaces the ego by highway-env's IDM/MOBIL vehicle (same pose and speed)."""
    from highway_env.vehicle.behavior import IDMVehicle
    u = env.unwrapped
    ego = u.vehicle
    idm = IDMVehicle(u.road, ego.position.copy(), heading=ego.heading, speed=ego.speed)
    if destination:
        idm.plan_route_to(destination)
    u.road.vehicles[u.road.vehicles.index(ego)] = idm
    u.vehicle = idm


def _goal_reached(env, name: str) -> bool:
    u = env.unwrapped
    if name == "merge":
        return bool(u.vehicle.position[0] > 370)
    if name == "intersection":
        return bool(u.has_arrived(u.vehicle))
    return False


def run_episode(name: str, seed: int, driver: str = "model", planner=None, k: int = 2,
                preset: str = "balanced", period: float = PERIOD, max_steps: int = None,
                picture_steps=(), env=None) -> dict:
    """One seeded episode of scenario `name`; driver "model" (needs `planner`, an
    evadrive_client.Planner), "idm" or "cv". Returns the episode's metrics (and `frames`,
    rendered with the plan drawn, at `picture_steps` when the env renders)."""
    env = env or highway.make_env(name, render=bool(picture_steps))
    env.reset(seed=int(seed))
    if driver == "idm":
        _use_idm(env, highway.SCENARIOS[name][3])
    ad = highway.Adapter(env, name)
    ad.reset()
    tracker = Tracker()
    u = env.unwrapped
    duration = highway.SCENARIOS[name][2]
    n_steps = max_steps or int(round(duration * highway.POLICY_HZ))
    v0 = float(u.vehicle.speed)
    speeds, plan_ms, total_ms, step_ms, frames = [v0], [], [], [], []
    misses, progress, offroad, goal = 0, 0.0, False, False
    t_ep = time.perf_counter()
    for step in range(n_steps):
        t = step * period
        ts = time.perf_counter()
        scene = ad.scene()
        fr = ad.frame()
        (_, hr) = polyline_at(scene.route, scene.route_cum, 0.0)
        tangent = np.array([np.cos(hr), np.sin(hr)])
        action = np.zeros(2)
        if driver == "model":
            f = features.encode(scene)
            t1 = time.perf_counter()
            plan = planner.plan(f["ego_status"], f["history"], f["image_features"], iterations=k,
                                seed=int(seed) * 1000 + step, preset=preset)
            t2 = time.perf_counter()
            plan_ms.append(1e3 * (t2 - t1))
            total_ms.append(1e3 * (t2 - ts))
            late = t2 - ts > period
            misses += int(late)
            if not late or tracker.plan is None:   # the first plan has nothing to fall back on
                traj = np.concatenate([np.zeros((1, 3)), plan.trajectory.astype(np.float64)])
                tracker.set_plan(fr.to_world(traj), t)
        elif driver == "cv":
            traj = np.concatenate([np.zeros((1, 3)), constant_velocity(scene, v0)])
            tracker.set_plan(fr.to_world(traj), t)
        if driver != "idm":
            action = tracker.action(fr, float(u.vehicle.speed), t)
        if step in picture_steps and u.render_mode:
            frames.append(_frame(env, tracker.plan if driver != "idm" else None))
        _, _, terminated, truncated, _ = env.step(action)
        ad.advance()
        progress += float(fr.points(u.vehicle.position) @ tangent)   # along the route
        speeds.append(float(u.vehicle.speed))
        offroad |= not u.vehicle.on_road
        goal |= _goal_reached(env, name)
        step_ms.append(1e3 * (time.perf_counter() - ts))
        if terminated or truncated or u.vehicle.crashed:
            break
    crashed = bool(u.vehicle.crashed)
    # after a crash highway-env brakes the car to a stop: not the driver's speed or jerk
    v = np.array(speeds[:-1] if crashed and len(speeds) > 2 else speeds)
    acc = np.diff(v) / period
    jerk = np.abs(np.diff(acc)) / period
    budget = v0 * duration
    out = {"scenario": name, "seed": int(seed), "driver": driver, "k": k, "preset": preset,
           "steps": len(speeds) - 1, "collision": float(crashed), "offroad": float(offroad),
           "route_completion": 1.0 if goal else float(np.clip(progress / budget, 0.0, 1.0)),
           "goal": float(goal), "progress_m": progress, "mean_speed": float(v[1:].mean()),
           "mean_abs_jerk": float(jerk.mean()) if len(jerk) else 0.0, "misses": misses,
           "plan_ms": plan_ms, "total_ms": total_ms, "step_ms": float(np.mean(step_ms)),
           "episode_s": time.perf_counter() - t_ep}
    if picture_steps:
        out["frames"] = frames
    return out


def _frame(env, plan_world):
    """The env's offscreen render with the plan (highway-env world poses) drawn on it."""
    from PIL import Image, ImageDraw
    img = Image.fromarray(env.render())
    if plan_world is not None:
        surf = env.unwrapped.viewer.sim_surface
        pts = [surf.pos2pix(x, y) for x, y, _ in plan_world]
        draw = ImageDraw.Draw(img)
        draw.line(pts, fill=(220, 30, 30), width=3)
        for p in pts[1:]:
            draw.ellipse([p[0] - 3, p[1] - 3, p[0] + 3, p[1] + 3], fill=(220, 30, 30))
    return np.asarray(img)
