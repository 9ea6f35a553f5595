"""`python -m evadrive.make_models [--out models]` regenerates models/tiny, models/paper and
models/stepped.

Weights come from numpy generators seeded per tensor name (evadrive/contract/weights.py), never from torch, so
the folders are bit-identical on every run.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from evadrive.contract.config import CONFIGS, RANDOM_CONFIGS
from evadrive.contract.export import save_state
from evadrive.contract.weights import random_state

ROOT = Path(__file__).resolve().parents[2]   # the models/ folder


def make(name: str, out: Path) -> Path:
    from evadrive.contract.actor import Actor
    from evadrive.contract.critic import Critic
    cfg = CONFIGS[name]
    folder = out / name
    save_state(random_state(Actor(cfg), cfg), random_state(Critic(cfg), cfg), cfg, folder)
    return folder


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=ROOT)
    ap.add_argument("configs", nargs="*", default=list(RANDOM_CONFIGS))
    args = ap.parse_args(argv)
    for name in args.configs:
        print(make(name, args.out))


if __name__ == "__main__":
    main()
