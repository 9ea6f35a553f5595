"""The highway chain's last step (issue 18; README §16a): the last stage's safety weight,
chosen in the closed loop on tuning episodes.

Why: the chain's closed-loop outcome swings from run to run, between slow and safe (a cold
rerun: 76% of IDM/MOBIL's speed on the highway, 1% collisions) and fast but colliding (stages
4-7 rerun from v4: 96%, 12%), while the open-loop validation PDMS that picks each stage's epoch
does not see it. Where a run lands is set largely by the last critic: the served v6's actor with
the slow rerun's critic drove at 105% of IDM/MOBIL's highway speed with 20% collisions, and the
rerun's actor with v6's critic at 83% with none (50 episodes each); the rerun given one more
critic cycle with the failures weighed 1x or 2x (evadrive/train/apo.py --safety-weight; its own was 4x:
1%, 76%) collided on 20% or 12% of the highway episodes at 90% or 83% of the speed (stop 31).
So the last stage, a critic-only cycle, is a dial, and this module turns it as a threshold is
chosen on held-out data:

    search(train_candidate, n, log_dir) -> (model folder, record)

`train_candidate(w)` trains the last stage with safety weight w from the same stage-6 model and
seed. Each candidate is served by the release binary and drives `n` episodes of highway and of
merge (the two scenarios with targets) at K = 2, balanced, on the tuning seeds
`highway.data.SEED0["tune"] + i`, which are neither training, validation, DAgger nor evaluation
seeds (closed_loop.EVAL_SEED0); IDM/MOBIL drives the same seeds. The search starts at the
recipe's weight (4, the served v6's) and, while candidates are left (`max_candidates`), doubles
it if the candidate collides more than IDM/MOBIL plus `SLACK` (the issue's "within 2 points",
on 2n episodes), halves it if it is safe but slower than `SPEED` of IDM/MOBIL on either
scenario, and stops when it meets both or the step would go back to a weight already tried.
Kept (`choose`): the fastest safe candidate, else the one that collides least.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from evadrive.highway import closed_loop
from evadrive.highway import data as highway_data

START = 4.0                       # the recipe's safety weight (the served v6's)
SPEED = 0.9                       # the speed target, of IDM/MOBIL's
SCENARIOS = ("highway", "merge")
SETTING = "model K = 2, balanced"
SLACK = 1                         # collisions over IDM/MOBIL's, of the 2n tuning episodes


def summary(eps: dict, idm: dict) -> dict:
    """One driver's tuning episodes per scenario, against IDM/MOBIL's on the same seeds."""
    out = {"collisions": 0, "speed_ratio": 1e9, "misses": 0, "scenarios": {}}
    for s, e in eps.items():
        speed = float(np.mean([x["mean_speed"] for x in e]))
        ratio = round(speed / float(np.mean([x["mean_speed"] for x in idm[s]])), 4)
        c = int(sum(x["collision"] for x in e))
        out["scenarios"][s] = {"episodes": len(e), "collisions": c, "mean_speed": round(speed, 3), "speed_ratio": ratio}
        out["collisions"] += c
        out["speed_ratio"] = min(out["speed_ratio"], ratio)
        out["misses"] += int(sum(x.get("misses", 0) for x in e))
    return out


def choose(summaries: dict, idm_collisions: int, slack: int = SLACK) -> str:
    """The candidate to serve (module doc): the fastest one that collides at most `slack` more
    often than IDM/MOBIL, else the one that collides least (ties: the faster)."""
    ok = [n for n, s in summaries.items() if s["collisions"] <= idm_collisions + slack]
    if ok:
        return max(ok, key=lambda n: summaries[n]["speed_ratio"])
    return min(summaries, key=lambda n: (summaries[n]["collisions"], -summaries[n]["speed_ratio"]))


def next_weight(w: float, s: dict, idm_collisions: int, tried) -> float | None:
    """The search's step (module doc): None when the candidate meets both targets or the step
    leads back to a weight already tried."""
    if s["collisions"] > idm_collisions + SLACK:
        nxt = 2.0 * w
    elif s["speed_ratio"] < SPEED:
        nxt = 0.5 * w
    else:
        return None
    return None if nxt in tried else nxt


def search(train_candidate, n: int, log_dir: Path, max_candidates: int = 2, log=print) -> tuple[Path, dict]:
    """Drive IDM/MOBIL and the candidates on `n` tuning episodes per scenario, the two scenarios
    at once (worker processes); returns the chosen model folder and a record of every summary
    (written to log_dir/highway_selection.json by the caller)."""
    from multiprocessing import get_context

    from evadrive.evaluate.serving import Server
    seed0 = highway_data.SEED0["tune"]
    t0 = time.time()

    def drive(pool, name, addrs):
        jobs = [(s, name, n, addrs, seed0) for s in SCENARIOS]
        return {s: e for s, _, e, _ in pool.imap_unordered(closed_loop._run_setting, jobs)}

    with get_context("spawn").Pool(len(SCENARIOS)) as pool:
        idm = drive(pool, "IDM/MOBIL", {})
        idm_c = int(sum(x["collision"] for e in idm.values() for x in e))
        record = {"episodes_per_scenario": n, "seed0": seed0, "slack": SLACK, "speed_target": SPEED,
                  "idm": summary(idm, idm), "candidates": {}}
        folders, w = {}, START
        while w is not None and len(folders) < max_candidates:
            name = f"safety weight {w:g}"
            folders[name] = train_candidate(w)
            t = time.time()
            server = Server(folders[name], log_dir / "highway_selection_server.log")
            try:
                server.wait_serving()
                s = summary(drive(pool, SETTING, {"model": server.addr}), idm)
            finally:
                server.close()
            record["candidates"][name] = {"safety_weight": w, **s, "tuning_seconds": round(time.time() - t, 1)}
            log(f"tuning {name}: {s['collisions']} collisions (IDM/MOBIL {idm_c}) in {2 * n} episodes, "
                f"speed {s['speed_ratio']:.3f} of IDM/MOBIL's, {s['misses']} deadline misses", flush=True)
            w = next_weight(w, s, idm_c, [c["safety_weight"] for c in record["candidates"].values()])
    (log_dir / "highway_selection_server.log").unlink(missing_ok=True)
    best = choose(record["candidates"], idm_c)
    record.update(chosen=best, seconds=round(time.time() - t0, 1))
    return folders[best], record


def write(record: dict, path: Path):
    path.write_text(json.dumps(record, indent=1) + "\n")
