"""Golden vectors (README §12): `python -m evadrive.golden [--check] [config ...]`.

Computed in float64 from the committed float32 weights and float32 scene inputs. Scenes and
cases are drawn from numpy generators seeded by name, so regenerating gives identical bytes.
--check recomputes and compares with the committed files (floats 1e-12 relative, ints exact).
"""
from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

import numpy as np

from evadrive.contract.config import CONFIGS, PRESETS, RANDOM_CONFIGS, Config

ROOT = Path(__file__).resolve().parents[2]   # models/
GOLDEN_DIR = ROOT / "golden"
FLOAT_RTOL = 1e-12


def _rng(*parts) -> np.random.Generator:
    d = hashlib.sha256(":".join(map(str, ("golden",) + parts)).encode()).digest()
    return np.random.default_rng(int.from_bytes(d[:8], "big"))


def make_scene(cfg: Config, s: int):
    """Realistic-range float32 inputs: ego status, 2 Hz history consistent with it, image tokens."""
    g = _rng(cfg.name, "scene", s)
    command = np.zeros(4)
    command[g.integers(4)] = 1.0
    speed = g.uniform(0.0, 20.0)
    vy = g.normal(0.0, 0.3)
    ax, ay = g.normal(0.0, 1.0, size=2)
    ego = np.concatenate([command, [speed, vy, ax, ay]]).astype(np.float32)
    # past poses on a gentle arc driven at `speed`, oldest first, the last is the current pose
    kappa = g.normal(0.0, 0.01)
    t = -0.5 * np.arange(cfg.n_history - 1, -1, -1)
    s_arc = speed * t
    if abs(kappa) < 1e-9:
        x, y = s_arc, np.zeros_like(s_arc)
    else:
        x, y = np.sin(kappa * s_arc) / kappa, (1 - np.cos(kappa * s_arc)) / kappa
    history = np.stack([x, y, kappa * s_arc], -1).astype(np.float32)
    # post-ReLU backbone output: non-negative, sparse-ish
    image = np.maximum(g.normal(0.0, 1.0, size=(cfg.n_image_tokens, cfg.d_image)), 0.0).astype(np.float32)
    return ego, history, image


N_SCENES = {"tiny": 3, "paper": 3, "stepped": 3, "gathered": 3}


def make_cases(cfg: Config):
    """[(scene, K, M, preference float32 [5], seed)] covering K = 1..4, presets, random w, M."""
    g = _rng(cfg.name, "cases")
    presets = [np.array(v, dtype=np.float32) for v in PRESETS.values()]
    if cfg.name in ("tiny", "stepped", "gathered"):
        guidance = [4, 1, 16, 4, 2, 7, 4, 16, 1, 3, 4, 5]
    else:
        guidance = [8, 1, 64, 8, 3, 8, 16, 8]
    cases = []
    for c, m in enumerate(guidance):
        k = c % 4 + 1
        if c % 3 == 0:
            w = presets[(c // 3) % len(presets)]
        elif c % 3 == 1:
            w = g.dirichlet(np.ones(5)).astype(np.float32)
        else:
            w = np.zeros(5, dtype=np.float32)
            w[g.integers(5)] = 1.0                      # a single objective
        seed = int(g.integers(0, 2 ** 63)) * 2 + (c % 2)  # full 64-bit seeds (key high word used)
        if c == 0:
            seed = 0
        cases.append((c % N_SCENES[cfg.name], k, m, w, seed))
    return cases


def compute(name: str, model_dir: Path = ROOT):
    """-> ({tensor name: array}, metadata) of README §12."""
    import torch
    from evadrive.contract.export import load
    from evadrive.contract.planner import Request, plan
    # one thread: multi-threaded gemm may split reductions differently from run to run, and the
    # committed bytes must not depend on that
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _compute(name, model_dir)
    finally:
        torch.set_num_threads(threads)


def _compute(name: str, model_dir: Path):
    import torch
    from evadrive.contract.export import load
    from evadrive.contract.planner import Request, plan
    actor, critic, cfg = load(model_dir / name, dtype=torch.float64)
    scenes = [make_scene(cfg, s) for s in range(N_SCENES[name])]
    cases = make_cases(cfg)
    out = {}
    for s, (ego, hist, img) in enumerate(scenes):
        out[f"scene.{s}.ego_status"], out[f"scene.{s}.history"], out[f"scene.{s}.image_features"] = ego, hist, img
    requests = [Request(*scenes[s], preference=w, iterations=k, guidance=m, seed=seed)
                for s, k, m, w, seed in cases]
    results = plan(actor, critic, requests, dtype=torch.float64)
    for c, ((s, k, m, w, seed), res) in enumerate(zip(cases, results)):
        p = f"case.{c}."
        out[p + "scene"] = np.array([s], dtype=np.int64)
        out[p + "iterations"] = np.array([k], dtype=np.int64)
        out[p + "guidance"] = np.array([m], dtype=np.int64)
        out[p + "seed"] = np.array([seed], dtype=np.uint64)
        out[p + "preference"] = w.astype(np.float32)
        for t, r in enumerate(res.rounds):
            q = f"{p}round.{t}."
            for key in ("anchors", "noise", "stage1_poses", "candidates", "rewards", "crowding"):
                out[q + key] = np.asarray(getattr(r, key), dtype=np.float64)
            out[q + "ranks"] = r.ranks.astype(np.int64)
            out[q + "front"] = r.front.astype(np.int64)
            if r.guidance is not None:
                out[q + "guidance"] = r.guidance.astype(np.int64)
            if r.elites is not None:
                out[q + "elites"] = r.elites.astype(np.int64)
            out[q + "tie"] = np.array([r.tie], dtype=np.int64)
        out[p + "final_index"] = np.array([res.final_index], dtype=np.int64)
        out[p + "trajectory"] = res.trajectory.astype(np.float64)
    meta = {"config": name, "format_version": "2", "loop": cfg.loop, "n_cases": str(len(cases)), "n_scenes": str(len(scenes))}
    return out, meta


def write(name: str, folder: Path = GOLDEN_DIR) -> Path:
    from evadrive.contract import st_io
    tensors, meta = compute(name)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.safetensors"
    st_io.save(tensors, path, metadata=meta)
    return path


def read(path):
    from safetensors import safe_open
    with safe_open(str(path), framework="numpy") as f:
        return {k: f.get_tensor(k) for k in f.keys()}, f.metadata()


def compare(fresh: dict, committed: dict, cases=None) -> list:
    """Differences between two golden dicts (restricted to `cases` if given); [] when they match."""
    def keep(k):
        return cases is None or not k.startswith("case.") or int(k.split(".")[1]) in cases
    problems = []
    a_keys = {k for k in fresh if keep(k)}
    b_keys = {k for k in committed if keep(k)}
    for k in sorted(a_keys ^ b_keys):
        problems.append(f"{k}: present in only one of fresh/committed")
    for k in sorted(a_keys & b_keys):
        a, b = fresh[k], committed[k]
        if a.dtype != b.dtype or a.shape != b.shape:
            problems.append(f"{k}: {a.dtype}{list(a.shape)} vs committed {b.dtype}{list(b.shape)}")
        elif a.dtype.kind == "f":
            if not np.array_equal(np.isinf(a), np.isinf(b)) or not np.array_equal(a[np.isinf(a)], b[np.isinf(b)]):
                problems.append(f"{k}: infinities differ")
                continue
            fin = np.isfinite(b)
            if fin.any():
                err = np.max(np.abs(a[fin] - b[fin])) / max(np.max(np.abs(b[fin])), 1.0)
                if not err <= FLOAT_RTOL:
                    problems.append(f"{k}: relative error {err:.3g} > {FLOAT_RTOL}")
        elif not np.array_equal(a, b):
            problems.append(f"{k}: values differ")
    return problems


def check(name: str, folder: Path = GOLDEN_DIR) -> list:
    fresh, meta = compute(name)
    committed, cmeta = read(folder / f"{name}.safetensors")
    problems = compare(fresh, committed)
    if cmeta != meta:
        problems.append(f"metadata {cmeta} != {meta}")
    return problems


def tie_summary(tensors: dict):
    """(flagged rounds, rounds, rounds compared under README §9) of one golden file."""
    flagged = total = compared = 0
    n_cases = 1 + max(int(k.split(".")[1]) for k in tensors if k.startswith("case."))
    for c in range(n_cases):
        stop = False
        for t in range(int(tensors[f"case.{c}.iterations"][0])):
            tie = int(tensors[f"case.{c}.round.{t}.tie"][0])
            total += 1
            flagged += tie != 0
            if not stop:
                compared += 1
                stop = tie != 0
    return flagged, total, compared


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--check", action="store_true")
    ap.add_argument("configs", nargs="*", default=list(RANDOM_CONFIGS))
    args = ap.parse_args(argv)
    ok = True
    for name in args.configs:
        if args.check:
            problems = check(name)
            print(f"{name}: {'OK' if not problems else 'MISMATCH'}")
            for p in problems[:20]:
                print("  " + p)
            ok &= not problems
        else:
            path = write(name)
            flagged, total, compared = tie_summary(read(path)[0])
            print(f"{path}: {total} rounds, {flagged} flagged as near-ties, {compared} compared")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
