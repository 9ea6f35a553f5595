"""Choose a model's served loop steps (README §6 step 2) on validation worlds, never on test.

For each (elite_step, offspring_step), the Python reference plans validation worlds at K = 1..4
(balanced) and reports mean true PDMS and K = 2 - K = 1, K = 4 - K = 2 with paired 95%
bootstrap intervals over worlds (evaluate.scores.paired_ci).

    python -m evadrive.select_steps --model /tmp/demo --first 400 --n 1000 --seeds 1,2 \\
        --steps 0.15,0.15 0,1 0.5,0.5
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from evadrive.contract import export
from evadrive.evaluate.scores import paired_ci
from evadrive.train.critic import ROOT, pdms, worlds


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--first", type=int, default=400, help="the first validation world used (training monitored 0..first-1)")
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--seeds", default="1,2")
    ap.add_argument("--steps", nargs="+", default=["0.15,0.15", "0,1"])
    ap.add_argument("--ks", default="1,2,3,4")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cache", type=Path, default=ROOT / ".cache")
    ap.add_argument("--out", type=Path, default=None, help="a JSON file for the table")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    seeds = [int(s) for s in a.seeds.split(",")]
    ks = [int(k) for k in a.ks.split(",")]
    ws = worlds("val", a.first + a.n, a.cache)[a.first:]
    actor, critic, cfg = export.load(a.model)
    table = {}
    for st in a.steps:
        e, o = (float(x) for x in st.split(","))
        actor.cfg = dataclasses.replace(cfg, elite_step=e, offspring_step=o)
        scores = {k: pdms(actor, critic, actor.cfg, ws, k, seeds) for k in ks}
        row = {f"K = {k}": float(scores[k].mean()) for k in ks}
        if 1 in ks and 2 in ks:
            row["K2 - K1"] = paired_ci(scores[2], scores[1])
        if 2 in ks and 4 in ks:
            row["K4 - K2"] = paired_ci(scores[4], scores[2])
        table[st] = row
        print(st, json.dumps(row), flush=True)
    actor.cfg = cfg
    if a.out is not None:
        a.out.write_text(json.dumps({"model": str(a.model), "worlds": [a.first, a.first + a.n], "seeds": seeds,
                                     "table": table}, indent=1) + "\n")


if __name__ == "__main__":
    main()
