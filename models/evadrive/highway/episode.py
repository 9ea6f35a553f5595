"""One closed-loop episode in highway-env through a served model (README §16a): the tracking
controller (`Tracker`: pure pursuit and a PI speed controller), `run_episode` and its metrics,
and `picture` (frames of one episode per scenario). The drivers, metrics and seeds are described
in highway.closed_loop, the command that runs them."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from evadrive.world import features
from evadrive.highway import adapter
from evadrive.highway import env as highway
from evadrive.world.world import polyline_at

EVAL_SEED0 = 5_000_000
PERIOD = 1.0 / highway.POLICY_HZ        # s, the deadline of one plan
PLAN_DT = 0.5                           # s between the plan's poses (README §1)
A_MAX, STEER_MAX = 5.0, np.pi / 4       # ContinuousAction's ranges
LENGTH = 5.0                            # highway-env's vehicle length; the pose is its centre


# --- tracking ---------------------------------------------------------------------------------

class Tracker:
    """Pure pursuit on the plan's path plus a PI controller on the plan's speed, previewed
    (`VERSION` names the speed law in closed_loop.json: episodes of another law are not resumed).

    A plan is the ego's pose at planning time followed by the model's 8 poses (0.5 .. 4 s), in
    highway-env's world frame; it is followed until a new plan replaces it (or, after a deadline
    miss, for longer: past its end the path goes straight on at its last speed)."""

    KP, KI, I_MAX = 1.0, 0.2, 5.0
    # s: the speed reference is the plan's this far ahead; chosen from 0.6 / 0.8 / 1.0 s on
    # tuning seeds 1 500 000 + i (30 highway and merge episodes: no collision at any, 0.6 s the
    # fastest), not on the evaluation's
    PREVIEW = 0.6
    VERSION = f"preview-speed {PREVIEW} s"   # closed_loop.json's "tracker" (earlier: "preview-mean")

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
        # the speed reference previews the plan: the speed it holds PREVIEW seconds ahead,
        # reached in PREVIEW seconds, so a planned deceleration is executed in full (a receding
        # plan brakes from its second half second on; its mean speed over the next second, the
        # earlier reference, executed a quarter to a half of it and rear-ended slower leads), and a
        # model that starts every plan at the current speed still slows down
        t_mid = PLAN_DT * (np.arange(len(seg)) + 0.5)             # each half second's mean speed
        v_ref = float(np.interp(tau + self.PREVIEW, t_mid, v_seg))  # held past the plan's end
        e = v_ref - speed
        self.integral = float(np.clip(self.integral + e * self.dt, -self.I_MAX, self.I_MAX))
        accel = self.KP * e / self.PREVIEW + self.KI * self.integral
        # the contract's steering is left positive; highway-env's is mirrored
        return np.array([np.clip(accel / A_MAX, -1, 1), np.clip(-delta / STEER_MAX, -1, 1)])


def constant_velocity(scene, speed: float) -> np.ndarray:
    """[8, 3] ego-frame poses: the current speed along the route (the lane-keeping baseline)."""
    t = PLAN_DT * np.arange(1, 9)
    p, h = polyline_at(scene.route, scene.route_cum, speed * t)
    return np.concatenate([p, h[:, None]], -1)


# --- one episode ------------------------------------------------------------------------------

def _goal_reached(env, name: str) -> bool:
    u = env.unwrapped
    if name == "merge":
        return bool(u.vehicle.position[0] > 370)
    if name == "intersection":
        return bool(u.has_arrived(u.vehicle))
    return False


def run_episode(name: str, seed: int, driver: str = "model", planner=None, k: int = 2,
                preset: str = "balanced", deadline: float = PERIOD, max_steps: int = None,
                picture_steps=(), env=None) -> dict:
    """One seeded episode of scenario `name`; driver "model" (needs `planner`, an
    evadrive_client.Planner), "demo" (the same, the previous default's server), "idm" or "cv". Returns the episode's metrics (and `frames`,
    rendered with the plan drawn, at `picture_steps` when the env renders)."""
    env = env or highway.make_env(name, render=bool(picture_steps))
    env.reset(seed=int(seed))
    if driver == "idm":
        highway.use_idm(env, highway.SCENARIOS[name][3])
    ad = adapter.Adapter(env, name)
    ad.reset()
    tracker = Tracker()
    u = env.unwrapped
    duration = highway.SCENARIOS[name][2]
    n_steps = max_steps or int(round(duration * highway.POLICY_HZ))
    v0 = float(u.vehicle.speed)
    speeds, plan_ms, encode_ms, step_ms, frames = [v0], [], [], [], []
    period = PERIOD
    misses, progress, offroad, goal = 0, 0.0, False, False
    # a gather model (README §5b) reads the fine features; the highway model the coarse ones
    fine = driver in ("model", "demo") and planner.info().d_image == features.D_FINE
    t_ep = time.perf_counter()
    for step in range(n_steps):
        t = step * period
        ts = time.perf_counter()
        scene = ad.scene()
        fr = ad.frame()
        (_, hr) = polyline_at(scene.route, scene.route_cum, 0.0)
        tangent = np.array([np.cos(hr), np.sin(hr)])
        action = np.zeros(2)
        if driver in ("model", "demo"):
            f = features.encode(scene, fine=fine)
            t1 = time.perf_counter()
            plan = planner.plan(f["ego_status"], f["history"], f["image_features"], iterations=k,
                                seed=int(seed) * 1000 + step, preset=preset)
            t2 = time.perf_counter()
            plan_ms.append(1e3 * (t2 - t1))
            encode_ms.append(1e3 * (t1 - ts))
            late = t2 - t1 > deadline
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
           "plan_ms": plan_ms, "encode_ms": encode_ms, "step_ms": float(np.mean(step_ms)),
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


def picture(addr: str, path: Path, steps=(5, 15, 25)):
    """A strip per scenario: frames of one episode (seed EVAL_SEED0, the served model, K = 2)
    at `steps` (5 Hz), rendered offscreen with the plan drawn; one row per scenario."""
    from PIL import Image

    from evadrive_client import Planner
    planner = Planner(addr, timeout=30.0)
    w, rows = 300, []
    for s in ("highway", "merge", "roundabout", "intersection"):
        r = run_episode(s, EVAL_SEED0, "model", planner=planner, picture_steps=tuple(steps), max_steps=max(steps) + 1)
        frames = [Image.fromarray(f) for f in r["frames"]]
        if frames:
            h = w * frames[0].height // frames[0].width
            rows.append([f.resize((w, h)) for f in frames])
    if not rows:
        return
    canvas = Image.new("RGB", (w * len(steps), sum(r[0].height for r in rows)), (255, 255, 255))
    y = 0
    for r in rows:
        for i, t in enumerate(r):
            canvas.paste(t, (i * w, y))
        y += r[0].height
    canvas.save(path, optimize=True)

