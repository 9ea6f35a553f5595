"""The committed demo model in one seeded command (README §17): APO from scratch, then a
fine-tune of its best epoch with refinement rounds trained as half steps towards the expert.

    python -m evadrive.train_demo [--out models/demo]      # about 55 minutes on 2 cores
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

from . import train

ROOT = Path(__file__).resolve().parent.parent
COMMON = ["--config", "demo", "--train", "6000", "--val", "200", "--steps", "120", "--batch", "32",
          "--threads", "1"]
STAGE1 = ["--epochs", "30", "--stop-after", "19", "--lr", "1.5e-3", "--seed", "0"]
STAGE2 = ["--epochs", "10", "--lr", "5e-4", "--seed", "1", "--refine-step", "0.5", "--refine-weight", "1.0"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "demo")
    ap.add_argument("--log-dir", type=Path, default=ROOT / "train")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        stage1 = Path(tmp) / "stage1"
        train.main(COMMON + STAGE1 + ["--out", str(stage1), "--log-dir", str(a.log_dir)])
        shutil.copy(a.log_dir / "demo_log.csv", a.log_dir / "demo_stage1_log.csv")
        train.main(COMMON + STAGE2 + ["--init", str(stage1), "--out", str(a.out), "--log-dir", tmp])
        shutil.copy(Path(tmp) / "demo_log.csv", a.log_dir / "demo_finetune_log.csv")
        shutil.copy(Path(tmp) / "demo_curve.png", a.log_dir / "demo_finetune_curve.png")


if __name__ == "__main__":
    main()
