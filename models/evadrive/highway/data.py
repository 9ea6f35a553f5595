"""Training scenes from highway-env (issue 18; README §16a): the labelled data set of the
highway model (`python -m evadrive.train_highway`).

Public API:
- `episode(split, j) -> [SimScene]`: the scenes of episode j of split "train" or "val", each
  with its expert plan (`scene.expert`, `expert.solve`) and EP normaliser (`scene.progress_bound`).
- `episode(split, j, model)`: the same with `model` (a model folder) driving the ego instead
  (split "dagger"): DAgger's aggregation step, the states a trained model visits, labelled by
  the same expert; scenes are kept up to `DAGGER_WARNING` before a crash.
- `SEED0`: the splits' first episode seeds (all below the closed-loop evaluation's 5 000 000).

Episode j runs scenario `ORDER[j % 4]` with seed `SEED0[split] + j` and one of the scenario's
traffic densities (`DENSITIES`, by j // 4). The ego is highway-env's own IDM/MOBIL vehicle
(`highway.env.use_idm`): it drives the episode, so the states are those a competent driver visits.
Half the episodes give the ego another target speed (`SPEED_FACTOR` times its initial speed)
and half perturb its actions (`NOISE`, highway.env.use_idm): without them every scene is a perfect
driver's, at the speed it keeps and on the lane centre, and a model that drifts (in the closed
loop, it does) meets states it never saw. A scene is taken every `EVERY` policy steps through the closed loop's adapter (the same ego frame,
raster and features as at inference: `scene.inputs`, encoded with the adapter's constant-velocity
roll-out of the other agents, as the closed loop encodes them), and labels from what inference
cannot know:
- the other agents' futures (world.TIME_GRID, 0..5 s) are the simulator's own, recorded as the
  episode runs on (it runs 5 s past its duration for that); an agent that leaves the simulation
  (highway-env removes vehicles at their destination) goes on at its last speed and heading;
- the drivable area the scorer reads (`road_pts`): lane centres of the road network within
  `ROAD_RADIUS` (a plan at 35 m/s reaches 140 m), every 1 m, within half a lane width plus the
  shoulder (as the raster's drivable channel).
The expert is the project's PDM-style planner (evadrive/world/expert.py) on the scene's route, scored by
evadrive/world/scorer.py, as for the synthetic world: highway-env's IDM/MOBIL ego chooses the states, the
PDM-style expert the labels (its proposals carry the scores the preference-conditioned
imitation target needs, which a single IDM trajectory does not). Scenes where the ego crashes
within the next 5 s are dropped.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from evadrive.world import expert
from evadrive.world import features
from evadrive.highway import adapter
from evadrive.highway import env as highway
from evadrive.world import world

ORDER = ("highway", "merge", "roundabout", "intersection")
SEED0 = {"train": 0, "val": 1_000_000, "dagger": 2_000_000, "tune": 3_000_000}   # tune: highway.select
DAGGER_PRESETS = ("balanced", "conservative", "balanced", "aggressive")  # by episode, as served
DAGGER_WARNING = 1.0           # s: model-driven scenes closer than this to their crash are dropped
EVERY = 5                      # policy steps between scenes (1 s)
ROAD_RADIUS = 160.0            # m of lanes kept for the scorer's drivable area
SPEED_FACTOR = (0.5, 1.4)       # half the episodes: the ego's IDM target speed, times its initial speed
NOISE = (0.03, 1.0)             # half the episodes: OU noise on steering (rad) and acceleration (m/s^2)
DENSITIES = {
    "highway": ({}, {"vehicles_count": 10}, {"vehicles_count": 30, "vehicles_density": 1.5},
                {"lanes_count": 3}),
    "merge": ({},),
    "roundabout": ({},),
    "intersection": ({}, {"initial_vehicle_count": 5, "spawn_probability": 0.3},
                     {"initial_vehicle_count": 15, "spawn_probability": 0.8}),
}


def _track(road, t: float, tracks: dict):
    for v in list(road.vehicles) + [o for o in road.objects if o.collidable]:
        tracks.setdefault(id(v), []).append((t, *v.position, v.heading, getattr(v, "speed", 0.0)))


def _future(track: list, times: np.ndarray, static: bool) -> np.ndarray:
    """Poses [T, 3] (highway-env frame) at `times` from a recorded track, extrapolated at the
    last speed and heading past its end (and held at its first pose before its start)."""
    tr = np.array(track)                       # [n, 5] (t, x, y, heading, speed)
    if static or len(tr) == 1:
        return np.repeat(tr[-1:, 1:4], len(times), 0)
    h = np.unwrap(tr[:, 3])
    out = np.stack([np.interp(times, tr[:, 0], tr[:, 1]), np.interp(times, tr[:, 0], tr[:, 2]),
                    np.interp(times, tr[:, 0], h)], -1)
    past = times > tr[-1, 0]
    if past.any():
        dt = times[past] - tr[-1, 0]
        out[past, 0] = tr[-1, 1] + tr[-1, 4] * dt * np.cos(tr[-1, 3])
        out[past, 1] = tr[-1, 2] + tr[-1, 4] * dt * np.sin(tr[-1, 3])
        out[past, 2] = h[-1]
    return out


def episode(split: str, j: int, model: str = None, fine: bool = False) -> list:
    """The labelled scenes of episode j of `split` (see the module docstring); with `model` (a
    model folder), split "dagger": the model drives (module docstring, DAgger); `fine`: the
    inputs carry the fine layer (features.encode(fine=True)) that a gather model reads."""
    name = ORDER[j % len(ORDER)]
    dens = DENSITIES[name][(j // len(ORDER)) % len(DENSITIES[name])]
    env = highway.make_env(name, overrides=dens)
    env.reset(seed=int(SEED0[split] + j))
    rng = np.random.default_rng(SEED0[split] + j)
    v0 = float(env.unwrapped.vehicle.speed)
    target = float(np.clip(v0 * rng.uniform(*SPEED_FACTOR), 4.0, 38.0)) if rng.random() < 0.5 else None
    noise = (rng, *NOISE) if rng.random() < 0.5 else None
    if model is None:
        highway.use_idm(env, highway.SCENARIOS[name][3], target_speed=target, noise=noise)
    else:
        drive = _Driver(model, DAGGER_PRESETS[j % len(DAGGER_PRESETS)], int(SEED0[split] + j))
        fine = fine or drive.cfg.gather          # a gather model drives on the inputs it reads
    ad = adapter.Adapter(env, name)
    ad.reset()
    road_pts, road_width = ad.net[0][::4], ad.net[2][::4]
    u, duration = env.unwrapped, highway.SCENARIOS[name][2]
    n_steps = int(round(duration * highway.POLICY_HZ))
    n_future = int(round(world.TIME_GRID[-1] * highway.POLICY_HZ))
    tracks, pending, t_crash = {}, [], np.inf
    for step in range(n_steps + n_future + 1):
        t = step * ad.dt
        action = np.zeros(2)
        if (step < n_steps and step % EVERY == 0) or model is not None:
            sc = ad.scene()
            fr = ad.frame()
            # the model's inputs as inference encodes them: agents rolled out at constant velocity
            sc.inputs = features.encode(sc, fine=fine)
            if model is not None:
                action = drive(sc.inputs, fr, float(u.vehicle.speed), t, step)
            if step < n_steps and step % EVERY == 0:
                near = np.linalg.norm(road_pts - u.vehicle.position, axis=1) <= ROAD_RADIUS
                sc.road_pts, sc.road_width = fr.points(road_pts[near]), road_width[near]
                sc.lane_pts = sc.lane_heading = sc.lane_width = None
                pending.append((t, sc, fr, list(ad.in_view)))
        else:
            ad.record()
        _track(u.road, t, tracks)
        if u.vehicle.crashed:
            t_crash = t
            break
        env.step(action)
        ad.advance()
    env.close()
    out = []
    # an expert-driven scene needs 5 s of real futures; a model-driven one is kept up to
    # DAGGER_WARNING before its crash (the states that lead into a crash are the ones to learn
    # the way out of), the other agents' futures past the crash at their last speed (_future)
    keep = world.TIME_GRID[-1] if model is None else DAGGER_WARNING
    for t, sc, fr, objs in pending:
        if t + keep >= t_crash:
            continue
        times = t + world.TIME_GRID
        for a, (v, static) in enumerate(zip(objs, sc.agent_static)):
            sc.agents[a] = fr.poses(_future(tracks[id(v)], times, bool(static)))
        sc.split, sc.index = split, j
        sc.expert, sc.progress_bound = expert.solve(sc)
        out.append(sc)
    return out


def _fine_episode(args):
    return episode(*args, fine=True)


def fine_worlds(split: str, n: int, workers: int, cache: Path) -> list:
    """[(scene, inputs)] of the first n scenes of `split`'s episodes (in order) with the fine
    inputs encoded while the episode ran (the roll-out, not the true futures the labels use),
    the gather critic's training worlds (train.critic --data highway), cached as a pickle."""
    import pickle
    from multiprocessing import Pool
    path = cache / f"highway_fine_{split}_{n}_{highway.prediction()}_v4.pkl"
    if path.is_file():
        from evadrive.world import cache as cache_file
        return cache_file.load(path)
    out, j = [], 0
    with Pool(workers) as pool:
        while len(out) < n:
            for got in pool.map(_fine_episode, [(split, j + i) for i in range(4 * workers)]):
                out.extend(got)
            j += 4 * workers
    items = [(sc, sc.inputs) for sc in out[:n]]
    cache.mkdir(parents=True, exist_ok=True)
    part = path.with_name(path.name + ".part")
    part.write_bytes(pickle.dumps(items))
    part.replace(path)
    return items


class _Driver:
    """The model driving the ego as in the closed loop (README §6 planner in float32 in this
    process, episode.Tracker following each plan), for DAgger's episodes."""
    _models = {}

    def __init__(self, model: str, preset: str, seed: int):
        import torch

        from evadrive.contract import export
        from evadrive.highway.episode import Tracker
        if model not in self._models:
            actor, critic, cfg = export.load(model)
            self._models[model] = (actor.float().eval(), critic.float().eval(), cfg)
        self.actor, self.critic, self.cfg = self._models[model]
        self.w = np.array(self.cfg.presets[preset], np.float32)
        self.seed, self.tracker, self.dtype = seed, Tracker(), torch.float32

    def __call__(self, f: dict, fr, speed: float, t: float, step: int) -> np.ndarray:
        from evadrive.contract.planner import Request, plan
        q = Request(f["ego_status"], f["history"], f["image_features"], self.w,
                    self.cfg.default_iterations, self.cfg.default_guidance, self.seed * 1000 + step)
        traj = plan(self.actor, self.critic, [q], dtype=self.dtype, trace=False)[0].trajectory
        self.tracker.set_plan(fr.to_world(np.concatenate([np.zeros((1, 3)), traj.astype(np.float64)])), t)
        return self.tracker.action(fr, speed, t)


__all__ = ["episode", "SEED0", "ORDER", "DENSITIES", "EVERY", "DAGGER_PRESETS"]
