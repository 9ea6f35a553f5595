"""The committed demo model in one seeded command (README §17): APO from scratch, then a
fine-tune of its best epoch with refinement rounds trained as half steps towards the expert,
then one epoch that also trains the refinements' shape (train.losses.shape_l1: accelerations and yaw
rates, which the comfort score thresholds): the coarse demo (models/previous/demo-v4). Stage 4
(train_critic, issue 34) keeps its actor and trains the gather critic on the fine features
(models/previous/demo-v5); stage 5 (train_generator) trains the refinement rounds to improve the
plans they refine, then the critic on the loop they make.

    python -m evadrive.train_demo [--out models/demo]      # about 110 minutes on 2 cores
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

from evadrive.train import apo as train
from evadrive.train import critic as train_critic
from evadrive.train import generator

ROOT = Path(__file__).resolve().parents[2]
COMMON = ["--config", "demo-coarse", "--train", "6000", "--val", "200", "--steps", "120", "--batch", "32",
          "--threads", "1"]
STAGE1 = ["--epochs", "30", "--stop-after", "19", "--lr", "1.5e-3", "--seed", "0"]
STAGE2 = ["--epochs", "10", "--lr", "5e-4", "--seed", "1", "--refine-step", "0.5", "--refine-weight", "1.0"]
# Stage 3 stops after its first epoch: on 400 validation scenes x 2 seeds that epoch was the best
# of a 10-epoch run (its critic cycle lowered validation PDMS from 0.84 to 0.78; README §17).
STAGE3 = ["--epochs", "10", "--stop-after", "1", "--lr", "5e-4", "--seed", "1", "--refine-step", "0.5",
          "--refine-weight", "3.0", "--refine-smooth", "2.0"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "demo")
    ap.add_argument("--log-dir", type=Path, default=ROOT / "train")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        stage1 = Path(tmp) / "stage1"
        train.main(COMMON + STAGE1 + ["--out", str(stage1), "--log-dir", str(a.log_dir)])
        shutil.copy(a.log_dir / "demo_log.csv", a.log_dir / "demo_stage1_log.csv")
        stage2 = Path(tmp) / "stage2"
        train.main(COMMON + STAGE2 + ["--init", str(stage1), "--out", str(stage2), "--log-dir", tmp])
        shutil.copy(Path(tmp) / "demo_log.csv", a.log_dir / "demo_finetune_log.csv")
        shutil.copy(Path(tmp) / "demo_curve.png", a.log_dir / "demo_finetune_curve.png")
        coarse = Path(tmp) / "coarse"
        train.main(COMMON + STAGE3 + ["--init", str(stage2), "--out", str(coarse), "--log-dir", tmp])
        shutil.copy(Path(tmp) / "demo_log.csv", a.log_dir / "demo_shape_log.csv")
        gathered = Path(tmp) / "gathered"                        # stage 4 (demo-v5), then stage 5
        train_critic.main(["--init", str(coarse), "--out", str(gathered), "--log-dir", str(a.log_dir)])
        generator.main(["--init", str(gathered), "--out", str(a.out), "--log-dir", str(a.log_dir)])


if __name__ == "__main__":
    main()
