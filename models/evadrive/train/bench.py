"""Times the two hot spots of the highway training chain (train_highway) against what they were,
in one run, and checks that both give the same answer:

- the scorer on one critic training batch: the critic's labels (`scorer.score` of every round's
  candidates, headway TTC on), with `world.boxes_overlap` (circumcircle prefilter) against the
  separating-axis test on every pair;
- one highway-env training episode (`highway.data.episode`): without highway-env's
  observation (`highway.env._Unobserved`) against with it.

    python -m evadrive.bench_training --model models/highway --repeats 5
"""
from __future__ import annotations

import argparse
import pickle
import statistics
import time
from pathlib import Path
from unittest import mock

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


def critic_batch(model: Path, cache: Path, batch: int, seed: int):
    """(scenes, trajectories [B, rounds N, 8, 3]) as critic_loss scores them, K = 2."""
    import torch

    from evadrive.contract import export
    from evadrive.train import data, losses
    from evadrive.contract.config import PRESETS
    scenes, tr = data.dataset("val", 200, 1, cache, "highway")
    actor, critic, cfg = export.load(model)
    idx = np.random.default_rng(seed).choice(len(scenes), batch, replace=False)
    w = np.tile(np.array(PRESETS["balanced"], np.float32), (batch, 1))
    with torch.no_grad():
        cache_t = actor.encode_scene(torch.from_numpy(tr["ego_status"][idx]), torch.from_numpy(tr["history"][idx]),
                                     torch.from_numpy(tr["image_features"][idx]), torch.from_numpy(cfg.preference_bar(w)))
        rounds = losses.rollout(actor, critic, cache_t, actor.anchors[None], 2, 4, torch.Generator().manual_seed(seed),
                               np.arange(batch, dtype=np.uint64), torch.from_numpy(w))
    traj = torch.cat([x[1] for x in rounds], 1).double().numpy()
    return [scenes[i] for i in idx], traj


def timed(fn, repeats: int):
    out, times = None, []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return out, times


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=ROOT / "highway")
    ap.add_argument("--cache", type=Path, default=ROOT / ".cache")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--episode", type=int, default=100, help="the training episode timed")
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args(argv)

    from evadrive.highway import env as highway
    from evadrive.highway import data as highway_data
    from evadrive.world import scorer
    from evadrive.world import world
    from evadrive.highway.closed_loop import machine
    print(f"machine: {machine()}")
    scenes, traj = critic_batch(a.model, a.cache, a.batch, 0)

    def labels():
        return [scorer.score(sc, traj[b], headway=True) for b, sc in enumerate(scenes)]

    def episode():
        return highway_data.episode("train", a.episode)

    rows = []
    for name, fn, old in (
            (f"critic labels, {a.batch} scenes x {traj.shape[1]} candidates", labels,
             mock.patch.object(scorer, "boxes_overlap", world.separating_axes_overlap)),
            (f"training episode {a.episode}", episode,
             mock.patch.object(highway._Unobserved, "observe", lambda self: self.inner.observe()))):
        fn()                                                            # warm-up (imports, caches)
        times = {"new": [], "old": []}
        for _ in range(a.repeats):                                      # alternated: same conditions
            got, t = timed(fn, 1)
            times["new"] += t
            with old:
                want, t = timed(fn, 1)
            times["old"] += t
        same = pickle.dumps(got) == pickle.dumps(want)                 # bit for bit
        med = {k: statistics.median(v) for k, v in times.items()}
        rows.append((name, med["old"], med["new"], same))
        print(f"{name}: before {med['old'] * 1e3:.0f} ms (min {min(times['old']) * 1e3:.0f}), "
              f"now {med['new'] * 1e3:.0f} ms (min {min(times['new']) * 1e3:.0f}); "
              f"x{med['old'] / med['new']:.2f} faster; same answer: {same}")
    if not all(r[3] for r in rows):
        raise SystemExit("the answers differ")


if __name__ == "__main__":
    main()
