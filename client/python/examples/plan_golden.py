"""Plans one scene of the served model's default scene set with the Python client and prints
the answer. The set is found as `evadrive-client` finds it (client/src/scenes.rs), by the model
name ModelInfo reports: `$EVADRIVE_SCENES/<model>.safetensors`, else
`models/scenes/<model>.safetensors` (the demo model's held-out scenes), else
`models/golden/<model>.safetensors` (the golden scenes of `tiny` and `paper`).

    .venv/bin/python client/python/examples/plan_golden.py --addr 127.0.0.1:50051
"""
import argparse
import os
import sys
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file

from evadrive_client import Planner

ap = argparse.ArgumentParser()
ap.add_argument("--addr", default="127.0.0.1:50051")
ap.add_argument("--scene", type=int, default=0)
ap.add_argument("-k", "--iterations", type=int, default=2)
ap.add_argument("--seed", type=int, default=42)
a = ap.parse_args()

with Planner(a.addr) as p:
    info = p.info()
    models = Path(__file__).resolve().parents[3] / "models"
    dirs = [Path(os.environ["EVADRIVE_SCENES"])] if os.environ.get("EVADRIVE_SCENES") else [
        models / "scenes", models / "golden"]
    found = [d / f"{info.name}.safetensors" for d in dirs if (d / f"{info.name}.safetensors").is_file()]
    if not found:
        sys.exit(f"no default scenes for model {info.name!r} in {', '.join(map(str, dirs))} "
                 "(set EVADRIVE_SCENES to a folder with <model>.safetensors)")
    t = load_file(str(found[0]))
    s = f"scene.{a.scene}"
    plan = p.plan(t[f"{s}.ego_status"], t[f"{s}.history"], t[f"{s}.image_features"],
                  preset="aggressive", iterations=a.iterations, seed=a.seed)
    np.set_printoptions(precision=3, suppress=True)
    print(f"model {info.name}: final candidate #{plan.final_index}, rewards {plan.final_rewards}")
    print("trajectory (x, y, heading):")
    print(plan.trajectory)
    print("front sizes per round:", [len(r.front) for r in plan.rounds])
    print(f"queue {plan.queue_ms:.2f} ms, compute {plan.compute_ms:.2f} ms, batch {plan.batch_size}")
