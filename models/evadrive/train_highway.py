"""The highway model in one seeded command (issue 18; README §16a): highway-env training scenes
(highway_data.py) generated and the demo model fine-tuned on them (stage 1); then DAgger's
aggregation step (stage 2: scenes of episodes the stage-1 model drives itself, labelled by the
expert, added to the training scenes, and a fine-tune on both) and the refinements' shape term
for one epoch (stage 3, as the demo model's, README §17).

    python -m evadrive.train_highway [--out models/highway]      # about 3 h on 2 cores
    python -m evadrive.train_highway --from-v4 models/highway-v4  # stages 4-7 only: about 48 min

Stages 1-3 give v4 (constant-velocity inputs); stages 4-6 give v5 and stage 7 v6, the served
model, on the lane roll-out's inputs (highway.lane_rollout, README §16a).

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
import os
import shutil
import tempfile
import time
from pathlib import Path

from . import train

ROOT = Path(__file__).resolve().parent.parent
RECIPE = ["--config", "highway", "--data", "highway", "--train", "6000", "--val", "200",
          "--steps", "150", "--batch", "32", "--threads", "1", "--workers", "2",
          "--epochs", "20", "--cycle", "5", "--lr", "1e-3", "--seed", "2", "--refit-vocabulary",
          "--refine-step", "0.5", "--refine-weight", "1.0"]
COMMON = ["--config", "highway", "--data", "highway", "--train", "6000", "--val", "200",
          "--steps", "150", "--batch", "32", "--threads", "1", "--workers", "2", "--lr", "5e-4",
          "--seed", "3", "--refine-step", "0.5", "--caution-floor", "0.25", "--dagger-scenes", "1500"]
STAGE2 = ["--epochs", "10", "--cycle", "5", "--refine-weight", "1.0"]
STAGE3 = ["--epochs", "10", "--stop-after", "1", "--refine-weight", "3.0", "--refine-smooth", "2.0"]
# v5: the inputs roll the others out along their lanes (highway.prediction() "lane"); the
# training scenes are made again with it, and DAgger's scenes are those v4 drives with it (its
# rear-end crashes: README §16a), 2 000 of them; then the shape term again for one epoch
LANE = ["--dagger-scenes", "2000"]
STAGE4 = LANE + ["--epochs", "6", "--cycle", "3", "--refine-weight", "1.0", "--seed", "4"]
STAGE5 = LANE + STAGE3 + ["--seed", "4"]
# and a last critic cycle whose BCE weighs the rare NC and TTC failures 4x (`--safety-weight`)
SAFETY = LANE + ["--critic-only", "--epochs", "3", "--safety-weight", "4"]
STAGE6 = SAFETY + ["--seed", "5"]
# v6: one more such cycle whose TTC label also fails on a time headway under 1 s (--headway-ttc)
STAGE7 = SAFETY + ["--headway-ttc", "--seed", "6"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "highway")
    ap.add_argument("--init", type=Path, default=ROOT / "demo-v2", help="the model stage 1 fine-tunes")
    ap.add_argument("--log-dir", type=Path, default=ROOT / "train")
    ap.add_argument("--from-v4", type=Path,
                    help="skip stages 1-3 and start stage 4 from this v4 model (the committed models/highway-v4)")
    a = ap.parse_args(argv)
    t0 = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        # the DAgger scenes' cache is named after the driving model's folder: one per run
        v4 = Path(tmp) / f"highway-v4-{os.getpid()}"
        if a.from_v4 is None:
            s1, s2 = Path(tmp) / f"highway-stage1-{os.getpid()}", Path(tmp) / "stage2"
            os.environ["EVADRIVE_HIGHWAY_PREDICTION"] = "cv"     # v3 and v4 saw constant velocity
            train.main(RECIPE + ["--init", str(a.init), "--out", str(s1), "--log-dir", str(a.log_dir)])
            train.main(COMMON + STAGE2 + ["--init", str(s1), "--dagger", str(s1), "--out", str(s2),
                                          "--log-dir", tmp])
            shutil.copy(Path(tmp) / "highway_log.csv", a.log_dir / "highway_dagger_log.csv")
            train.main(COMMON + STAGE3 + ["--init", str(s2), "--dagger", str(s1), "--out", str(v4),
                                          "--log-dir", tmp])
        else:
            shutil.copytree(a.from_v4, v4)
        os.environ["EVADRIVE_HIGHWAY_PREDICTION"] = "lane"
        s4 = Path(tmp) / "stage4"
        train.main(COMMON + STAGE4 + ["--init", str(v4), "--dagger", str(v4), "--out", str(s4), "--log-dir", tmp])
        shutil.copy(Path(tmp) / "highway_log.csv", a.log_dir / "highway_lane_log.csv")
        s5, s6 = Path(tmp) / "stage5", Path(tmp) / "stage6"
        train.main(COMMON + STAGE5 + ["--init", str(s4), "--dagger", str(v4), "--out", str(s5), "--log-dir", tmp])
        train.main(COMMON + STAGE6 + ["--init", str(s5), "--dagger", str(v4), "--out", str(s6), "--log-dir", tmp])
        shutil.copy(Path(tmp) / "highway_log.csv", a.log_dir / "highway_safety_log.csv")
        train.main(COMMON + STAGE7 + ["--init", str(s6), "--dagger", str(v4), "--out", str(a.out),
                                      "--log-dir", tmp])
        shutil.copy(Path(tmp) / "highway_log.csv", a.log_dir / "highway_headway_log.csv")
    print(f"train_highway: {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
