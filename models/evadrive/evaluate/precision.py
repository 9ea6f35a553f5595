"""The CPU backend's bf16 mode against its f32 mode on held-out scenes, through two servers.

    python -m evadrive.precision_eval [--model models/demo] [--n-scenes 1000] [--seeds 1,2,3]

Starts `target/release/evadrive-server --precision f32` and `--precision bf16` on the same model
(loopback), sends every (scene, seed) of the balanced preset at the model's default K to both
over gRPC, and reports (README §18, issue #15):
- PDMS and each sub-score in both modes, with the paired bf16 - f32 difference and its 95%
  bootstrap interval over scenes (evaluate.paired_ci);
- how often the final index agrees, and how often every round's Pareto front (as a set) agrees;
- the worst absolute difference of the final trajectories (m) and of the final rewards.
Writes `PRECISION.md` and `precision.json` into `--out` (default models/eval).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from evadrive.evaluate import serving as eval_serving
from evadrive.evaluate import run as ev

ROOT = ev.ROOT


class PrecisionServer(eval_serving.Server):
    """eval_serving.Server with `--precision`."""

    def __init__(self, model: Path, log: Path, precision: str):
        binary = ROOT / "target" / "release" / "evadrive-server"
        if not binary.exists():
            raise SystemExit(f"{binary} is missing: run `cargo build --release -p evadrive-server` first")
        self.addr = f"127.0.0.1:{eval_serving._free_port()}"
        self.log = open(log, "w")
        self.proc = subprocess.Popen(
            [str(binary), "--model", str(model), "--addr", self.addr, "--precision", precision,
             "--metrics-addr", f"127.0.0.1:{eval_serving._free_port()}"],
            stdout=self.log, stderr=subprocess.STDOUT)


def compare(model: Path, n_scenes: int, seeds, workers: int, log_dir: Path) -> dict:
    items = ev.held_out(n_scenes)
    worlds = [sc for sc, _ in items]
    out = {"model": str(model.relative_to(ROOT)) if model.is_relative_to(ROOT) else str(model), "n_scenes": n_scenes, "seeds": list(seeds), "machine": platform.machine(),
           "cpu": _cpu_name()}
    plans, info = {}, {}
    for precision in ("f32", "bf16"):
        srv = PrecisionServer(model, log_dir / f"precision_{precision}.log", precision)
        try:
            srv.wait_serving()
            probe, _, inf = ev.plan_all(srv.addr, items, [(0, seeds[0], "balanced", 0)], 1)
            k = probe[(0, seeds[0], "balanced", 0)].iterations
            jobs = [(i, s, "balanced", k) for i in range(n_scenes) for s in seeds]
            t0 = time.time()
            p, secs, inf = ev.plan_all(srv.addr, items, jobs, workers)
            plans[precision], info[precision] = p, {"seconds": secs, "backend": getattr(inf, "backend", ""),
                                                    "iterations": k, "wall": time.time() - t0}
        finally:
            srv.close()
    k = info["f32"]["iterations"]
    jobs = [(i, s, "balanced", k) for i in range(n_scenes) for s in seeds]
    scores = {p: ev._scores(worlds, plans[p], {"x": ("balanced", k)}, seeds)["x"] for p in plans}
    out["info"] = info
    out["mean"] = {p: {key: float(scores[p][key].mean()) for key in ev.KEYS} for p in scores}
    out["diff"] = {key: ev.paired_ci(scores["bf16"][key], scores["f32"][key]) for key in ev.KEYS}
    same_final = [plans["bf16"][j].final_index == plans["f32"][j].final_index for j in jobs]
    same_fronts = [all(set(a.front.tolist()) == set(b.front.tolist())
                       for a, b in zip(plans["bf16"][j].rounds, plans["f32"][j].rounds)) for j in jobs]
    out["final_index_agreement"] = float(np.mean(same_final))
    out["front_agreement"] = float(np.mean(same_fronts))
    agree = [j for j, s in zip(jobs, same_final) if s]
    out["max_traj_diff_m_when_same_index"] = float(max(
        np.abs(plans["bf16"][j].trajectory[:, :2] - plans["f32"][j].trajectory[:, :2]).max() for j in agree))
    out["max_reward_diff_when_same_index"] = float(max(
        np.abs(plans["bf16"][j].final_rewards - plans["f32"][j].final_rewards).max() for j in agree))
    return out


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def report(res: dict, out: Path, command: str) -> None:
    f = lambda v: f"{v[0]:+.4f} [{v[1]:+.4f}, {v[2]:+.4f}]"  # noqa: E731
    lines = [
        "# bf16 against f32, CPU backend, through the server",
        "",
        f"{res['n_scenes']} held-out scenes x seeds {res['seeds']}, balanced preset, K = "
        f"{res['info']['f32']['iterations']}; model `{res['model']}`; {res['cpu']} ({res['machine']}). "
        "Differences are paired (same scene and seed), 95% bootstrap intervals over scenes. Made with:",
        "",
        f"    {command}",
        "",
        "| | " + " | ".join(ev.KEYS) + " |",
        "|---|" + "---|" * len(ev.KEYS),
        "| f32 | " + " | ".join(f"{res['mean']['f32'][k]:.4f}" for k in ev.KEYS) + " |",
        "| bf16 | " + " | ".join(f"{res['mean']['bf16'][k]:.4f}" for k in ev.KEYS) + " |",
        "| bf16 - f32 | " + " | ".join(f(res["diff"][k]) for k in ev.KEYS) + " |",
        "",
        f"- kernels: f32 `{res['info']['f32']['backend']}`, bf16 `{res['info']['bf16']['backend']}` (ModelInfo's backend)",
        f"- final index agrees with f32: {100 * res['final_index_agreement']:.1f}% of plans",
        f"- every round's Pareto front agrees (as a set): {100 * res['front_agreement']:.1f}%",
        f"- where the final index agrees: worst trajectory difference "
        f"{res['max_traj_diff_m_when_same_index']:.4f} m, worst final-reward difference "
        f"{res['max_reward_diff_when_same_index']:.5f}",
        f"- plans took {res['info']['f32']['seconds']:.1f} s (f32) and {res['info']['bf16']['seconds']:.1f} s "
        "(bf16) from a Python client with 8 callers on the same machine (not a benchmark)",
        "",
    ]
    out.mkdir(parents=True, exist_ok=True)
    (out / "PRECISION.md").write_text("\n".join(lines))
    (out / "precision.json").write_text(json.dumps(res, indent=1) + "\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=ROOT / "models" / "demo")
    ap.add_argument("--n-scenes", type=int, default=1000)
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--workers", type=int, default=8)
    ap.add_argument("--out", type=Path, default=ROOT / "models" / "eval")
    a = ap.parse_args(argv)
    seeds = [int(s) for s in a.seeds.split(",")]
    with tempfile.TemporaryDirectory() as logs:
        res = compare(a.model, a.n_scenes, seeds, a.workers, Path(logs))
    isa = os.environ.get("EVADRIVE_CPU_ISA", "")
    cmd = ((f"EVADRIVE_CPU_ISA={isa} " if isa else "") + f".venv/bin/python -m evadrive.precision_eval --model {a.model.relative_to(ROOT) if a.model.is_relative_to(ROOT) else a.model}"
           f" --n-scenes {a.n_scenes} --seeds {a.seeds}")
    report(res, a.out, cmd)
    print((a.out / "PRECISION.md").read_text())


if __name__ == "__main__":
    main()
