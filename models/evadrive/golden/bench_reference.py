"""Times the PyTorch reference planner (CPU): the Rust engine benchmark's peer.

    python -m evadrive.bench_reference --model models/paper --threads 2 \
        --batches 1,8,32 --iterations 1,2,3,4 [--dtype float32|bfloat16] --json OUT

`--dtype bfloat16` runs the float32 module under `torch.autocast("cpu", torch.bfloat16)` (the
way a PyTorch user asks for bfloat16 on a CPU: linear layers and matmuls in bfloat16 on oneDNN,
softmax and layer norm in float32), the peer of the engine's `--precision bf16`.

Each (batch, K) point runs the whole request path of `planner.plan` (scene encoding, K rounds of
actor + critic, the numpy Pareto loop, selection; trace off) under torch.inference_mode, after
warm-up, and reports the median of several repetitions, in ms per batch and per scene.
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np


def scenes(cfg, batch: int, K: int):
    from evadrive.golden.vectors import make_scene
    from evadrive.contract.planner import Request
    w = np.array(cfg.presets["balanced"], dtype=np.float32)
    base = [make_scene(cfg, s) for s in range(min(batch, 8))]
    return [Request(*base[s % len(base)], preference=w, iterations=K, guidance=cfg.default_guidance,
                    seed=1000 + s) for s in range(batch)]


def run(model: Path, threads: int, batches, iterations, warmup: int, reps: int, min_time: float,
        dtype: str = "float32"):
    import contextlib

    import torch
    from evadrive.contract.export import load
    from evadrive.contract.planner import plan as plan_f32
    torch.set_num_threads(threads)
    actor, critic, cfg = load(model)          # float32

    def plan(*a, **kw):
        ctx = torch.autocast("cpu", dtype=torch.bfloat16) if dtype == "bfloat16" else contextlib.nullcontext()
        with ctx:
            return plan_f32(*a, **kw)
    points = []
    for B in batches:
        for K in iterations:
            reqs = scenes(cfg, B, K)
            for _ in range(warmup):
                plan(actor, critic, reqs, dtype=torch.float32, trace=False)
            times, start = [], time.perf_counter()
            while len(times) < reps or (time.perf_counter() - start < min_time and len(times) < 100):
                t0 = time.perf_counter()
                plan(actor, critic, reqs, dtype=torch.float32, trace=False)
                times.append(time.perf_counter() - t0)
            ms = 1e3 * statistics.median(times)
            points.append({"batch": B, "iterations": K, "guidance": cfg.default_guidance,
                           "reps": len(times), "ms_per_batch": ms, "ms_per_scene": ms / B,
                           "ms_min": 1e3 * min(times)})
            print(f"batch {B:3d}  K {K}  {ms:9.2f} ms/batch  {ms / B:8.2f} ms/scene  ({len(times)} reps)",
                  flush=True)
    # torch.matmul on the head's layer shapes in this dtype (the engine bench's GEMM table).
    tdt = torch.bfloat16 if dtype == "bfloat16" else torch.float32
    gemm = []
    for (m, k, n) in [(512, 256, 256), (512, 256, 1024), (512, 1024, 256)]:
        x, w = torch.randn(m, k, dtype=tdt), torch.randn(k, n, dtype=tdt)
        for _ in range(3):
            torch.matmul(x, w)
        times, start = [], time.perf_counter()
        while len(times) < 5 or (time.perf_counter() - start < min_time / 4 and len(times) < 200):
            t0 = time.perf_counter()
            torch.matmul(x, w)
            times.append(time.perf_counter() - t0)
        gemm.append({"m": m, "k": k, "n": n, "gflops": 2 * m * k * n / min(times) / 1e9})
        print(f"torch.matmul {dtype} {m}x{k}x{n}: {gemm[-1]['gflops']:.1f} GFLOP/s", flush=True)
    return {"implementation": "pytorch-reference", "model": cfg.name, "dtype": dtype, "gemm": gemm,
            "autocast": dtype != "float32",
            "threads": threads, "torch": torch.__version__, "numpy": np.__version__,
            "machine": platform.machine(), "processor": platform.processor() or platform.machine(),
            "points": points}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=Path(__file__).resolve().parents[2] / "paper")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batches", default="1,8,32")
    ap.add_argument("--iterations", default="1,2,3,4")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--min-time", type=float, default=1.0, help="keep repeating up to this many seconds")
    ap.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32",
                    help="bfloat16: the float32 module under torch.autocast('cpu', torch.bfloat16)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    ints = lambda s: [int(x) for x in s.split(",") if x]  # noqa: E731
    result = run(args.model, args.threads, ints(args.batches), ints(args.iterations),
                 args.warmup, args.reps, args.min_time, args.dtype)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
