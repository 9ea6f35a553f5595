"""Scenes for the server tests: the golden scenes of a model config, as requests."""
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file

from .server import planner_pb2

ROOT = Path(__file__).resolve().parents[2]


def golden(config="tiny"):
    return load_file(str(ROOT / "models" / "golden" / f"{config}.safetensors"))


def demo_scenes():
    """The demo model's held-out scenes (models/scenes/demo.safetensors, the same layout)."""
    return load_file(str(ROOT / "models" / "scenes" / "demo.safetensors"))


def scene_arrays(g, s):
    return (g[f"scene.{s}.ego_status"], g[f"scene.{s}.history"], g[f"scene.{s}.image_features"])


def request(ego, history, image, weights=None, preset=None, k=0, m=0, seed=0, request_id="", f16=False,
            return_candidates=False):
    img = image.astype(np.float16 if f16 else np.float32)
    pref = None
    if weights is not None:
        w = [float(x) for x in weights]
        pref = planner_pb2.Preference(weights=planner_pb2.Weights(nc=w[0], dac=w[1], ep=w[2], ttc=w[3], c=w[4]))
    elif preset is not None:
        pref = planner_pb2.Preference(preset=preset)
    return planner_pb2.PlanRequest(
        request_id=request_id,
        scene=planner_pb2.Scene(
            ego_status=[float(x) for x in ego.ravel()],
            history=[float(x) for x in history.ravel()],
            image_features=planner_pb2.ImageFeatures(
                tokens=image.shape[0], channels=image.shape[1],
                dtype=planner_pb2.DTYPE_F16 if f16 else planner_pb2.DTYPE_F32,
                data=img.astype("<f2" if f16 else "<f4").tobytes()),
        ),
        preference=pref, iterations=k, guidance=m, seed=seed, return_candidates=return_candidates)


def random_request(rng, dims, **kw):
    ego = np.zeros(dims["d_ego"], np.float32)
    ego[rng.integers(0, 4)] = 1
    ego[4:] = rng.normal(0, 1, dims["d_ego"] - 4)
    ego[4] = rng.uniform(0, 15)
    t = np.arange(-dims["n_history"] + 1, 1) * 0.5
    hist = np.stack([ego[4] * t, np.zeros_like(t), np.zeros_like(t)], 1).astype(np.float32)
    img = np.maximum(rng.normal(0, 1, (dims["n_image_tokens"], dims["d_image"])), 0).astype(np.float32)
    return request(ego, hist, img, **kw)


def trajectory(resp):
    return np.array([[p.x, p.y, p.heading] for p in resp.trajectory.poses])
