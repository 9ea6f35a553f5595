"""The training scenes of APO (train.apo): the synthetic world's labelled scenes or highway-env
episodes' scenes, with their features, expert proposals and scores, cached as a pickle under
models/.cache (ignored by git); and the k-means anchor vocabulary over their experts."""
from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np

from evadrive.world import cache as cache_file
from evadrive.world import expert
from evadrive.world import features
from evadrive.world import labelled
from evadrive.world import scorer

def _make(args):
    split, i = args
    return _arrays(labelled.generate(split, i))


def _make_episode(args):
    """The scenes of one highway-env episode with their arrays."""
    from evadrive.highway import data as highway_data
    return [_arrays(sc) for sc in highway_data.episode(*args)]


def _arrays(sc):
    """A labelled scene's features, expert proposals and their scores (PDMS, progress, margin)."""
    # a highway-env scene holds the inputs inference would see (evadrive/highway/data.py)
    f = dict(sc.inputs) if getattr(sc, "inputs", None) is not None else features.encode(sc)
    props = expert.proposals(sc)
    sp = scorer.score(sc, props)
    f["proposals"] = props.astype(np.float32)
    f["prop_score"] = np.stack([sp["PDMS"], sp["progress"], scorer.margin(sc, props)], -1)
    return sc, f


def cache_path(split: str, n: int, cache: Path, data: str = "world", model: Path = None) -> Path:
    """Where `dataset` keeps its pickle. DAgger's scenes: one cache per model and tracking
    controller that drove them, the model named by its weights (`export.content_version`), not by
    its folder, whose name in the chain carries the pid: a rerun finds them, another model does not."""
    driver = ""
    if model is not None:
        from evadrive.highway.episode import Tracker
        from evadrive.contract.export import content_version
        driver = f"{content_version(model)}_{Tracker.VERSION.replace(' ', '')}_"
    # highway-env inputs hold the others' roll-out (highway.env.prediction()): one cache per kind;
    # v4: scenes made since the IDM parameters are reset per episode (highway.env._idm_shipped)
    from evadrive.highway.env import prediction
    return cache / (f"{split}_{n}_v2.pkl" if data == "world" else f"highway_{split}_{driver}{n}_{prediction()}_v4.pkl")


def dataset(split: str, n: int, workers: int, cache: Path, data: str = "world", model: Path = None):
    """(scenes, arrays) for the first n scenes of split, cached as a pickle: world.py's scenes
    0..n-1, or (data "highway") the scenes of highway-env episodes 0, 1, ... (evadrive/highway/data.py),
    driven by highway-env's IDM/MOBIL or (split "dagger") by `model`."""
    path = cache_path(split, n, cache, data, model)
    if path.is_file():
        return cache_file.load(path)
    from multiprocessing import Pool

    from tqdm import tqdm
    with Pool(workers) as pool:
        if data == "world":
            out = list(tqdm(pool.imap(_make, [(split, i) for i in range(n)], chunksize=16),
                            total=n, desc=f"scenes {split}"))
        else:                            # episodes in order until n scenes (deterministic)
            out, j, bar = [], 0, tqdm(total=n, desc=f"highway-env scenes {split}")
            while len(out) < n:
                jobs = [(split, j + i) + ((str(model),) if model is not None else ()) for i in range(4 * workers)]
                for got in pool.map(_make_episode, jobs):
                    out.extend(got), bar.update(len(got))
                j += 4 * workers
            out = out[:n]
    scenes = [s for s, _ in out]
    arrays = {k: np.stack([f[k] for _, f in out])
              for k in ("ego_status", "history", "image_features", "proposals", "prop_score")}
    arrays["expert"] = np.stack([s.expert for s in scenes]).astype(np.float32)
    data = (scenes, arrays)
    cache.mkdir(parents=True, exist_ok=True)
    part = path.with_name(path.name + f".{os.getpid()}.part")   # a killed run leaves no half cache
    part.write_bytes(pickle.dumps(data))
    part.replace(path)
    return data


def kmeans_anchors(expert: np.ndarray, k: int, seed: int, iters: int = 50) -> np.ndarray:
    """k-means over expert trajectories [S, P, 3] (x, y and 5 x heading) -> [k, P, 3]."""
    g = np.random.default_rng(seed)
    X = (expert * np.array([1, 1, 5.0])).reshape(len(expert), -1)
    C = X[g.choice(len(X), k, replace=False)]
    for _ in range(iters):
        lab = ((X[:, None] - C[None]) ** 2).sum(-1).argmin(1)
        for j in range(k):
            if (lab == j).any():
                C[j] = X[lab == j].mean(0)
            else:                                   # an empty cluster takes the worst-fit point
                C[j] = X[((X - C[lab]) ** 2).sum(-1).argmax()]
    return (C.reshape(k, -1, 3) / np.array([1, 1, 5.0])).astype(np.float32)
