"""Held-out scene sets, the client's and the load test's default inputs (README §16).

    python -m evadrive.scenes [--split test --n 100 --out models/scenes/demo.safetensors]

Layout: the scene part of README §12, `scene.{s}.ego_status [E]`, `scene.{s}.history [M_h, 3]`,
`scene.{s}.image_features [L, D_f]` (float32, exactly what a gRPC scene carries), plus
`scene.{s}.world_index` (int64 [1]: `labelled.generate(split, index)` rebuilds the world scene, for
the scorer and the pictures) and `scene.{s}.expert` (float32 [P, 3], the expert plan).
Metadata: `{"config", "split", "n_scenes", "format_version": "1"}`.
`read(path) -> (metadata, [dict per scene])`.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from evadrive.world import features
from evadrive.world import labelled
from evadrive.contract import st_io
from evadrive.contract.config import CONFIGS

ROOT = Path(__file__).resolve().parents[2]


def write(path, split: str = "test", n: int = 100, config: str = "demo") -> Path:
    tensors = {}
    for s in range(n):
        sc = labelled.generate(split, s)
        f = features.encode(sc, fine=CONFIGS[config].gather)
        for k, v in f.items():
            tensors[f"scene.{s}.{k}"] = np.asarray(v, dtype="<f4")
        tensors[f"scene.{s}.world_index"] = np.array([s], dtype="<i8")
        tensors[f"scene.{s}.expert"] = np.asarray(sc.expert, dtype="<f4")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    st_io.save(tensors, path, {"config": config, "split": split, "n_scenes": n, "format_version": 1})
    return path


def read(path):
    from safetensors import safe_open
    with safe_open(str(path), framework="numpy") as f:
        meta = f.metadata() or {}
        out = []
        for s in range(int(meta["n_scenes"])):
            out.append({k: f.get_tensor(f"scene.{s}.{k}")
                        for k in ("ego_status", "history", "image_features", "world_index", "expert")})
    return meta, out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--split", default="test")
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--config", default="demo")
    ap.add_argument("--out", type=Path, default=ROOT / "scenes" / "demo.safetensors")
    args = ap.parse_args(argv)
    print(write(args.out, args.split, args.n, args.config))


if __name__ == "__main__":
    main()
