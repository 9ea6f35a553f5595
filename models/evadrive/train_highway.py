"""The highway model in one seeded command (issue 18; README §16a): highway-env training scenes
(highway_data.py) generated and the demo model fine-tuned on them.

    python -m evadrive.train_highway [--out models/highway]      # about 65 minutes on 2 cores (22 of them the scenes)

Why a fine-tune of the demo model on highway-env scenes only, and not a model trained from
scratch on both worlds: the demo model already holds the synthetic world (its features, its
loop); starting from it, a few APO cycles on highway-env's states (faster roads, other lane
widths, simulated traffic) fit the 2-core budget, where a mixed run from scratch would not
(the demo recipe alone is 55 minutes). The served default stays the demo model (the open-loop
evaluation, the golden vectors and the service tests are about it); the closed loop serves this
folder with `--model`.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from . import train

ROOT = Path(__file__).resolve().parent.parent
RECIPE = ["--config", "highway", "--data", "highway", "--train", "6000", "--val", "200",
          "--steps", "150", "--batch", "32", "--threads", "1", "--workers", "2",
          "--epochs", "20", "--cycle", "5", "--lr", "1e-3", "--seed", "2", "--refit-vocabulary",
          "--refine-step", "0.5", "--refine-weight", "1.0"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "highway")
    ap.add_argument("--init", type=Path, default=ROOT / "demo")
    ap.add_argument("--log-dir", type=Path, default=ROOT / "train")
    a = ap.parse_args(argv)
    t0 = time.time()
    train.main(RECIPE + ["--init", str(a.init), "--out", str(a.out), "--log-dir", str(a.log_dir)])
    print(f"train_highway: {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
