"""Closed-book evaluation of a served model on the held-out scenes, through the running server.

    python -m evadrive.evaluate [--model models/demo] [--scenes models/scenes/demo.safetensors]
                                [--addr HOST:PORT] [--out models/eval]

Every plan comes from the gRPC server (started here on loopback from `target/release/
evadrive-server --model MODEL` unless `--addr` names a running one); Python only rebuilds each
world scene (`world.generate`) and scores trajectories (`scorer.score`). Reported, per setting,
the mean PDMS and every sub-score over scenes x seeds:
- K = 1..4 at the balanced preset, with the mean Pareto-front size of each round (Table 6);
- the four presets at the model's default K (Table 7);
- baselines: constant velocity, the anchor nearest it (and, as an oracle, the anchor nearest the
  expert), the actor's first round without the
  critic (a uniformly random candidate, i.e. the candidates' mean, and the refinement of the
  anchor nearest constant velocity), the best first-round candidate by the true score (an
  oracle bound on what the critic could pick), and the expert.
Writes `EVAL.md`, `results.json` and `bev.png` (a few scenes: road, agents, all candidates,
the front, the chosen plan, the expert).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from . import scenes as scene_sets
from . import scorer, world
from .expert import constant_velocity

ROOT = Path(__file__).resolve().parent.parent.parent
PRESETS = ("conservative", "balanced", "aggressive", "comfort")
KEYS = ("PDMS",) + scorer.SUBSCORES


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """The release server binary on loopback, until close()."""

    def __init__(self, model: Path, log: Path):
        binary = ROOT / "target" / "release" / "evadrive-server"
        if not binary.exists():
            sys.exit(f"{binary} is missing: run `cargo build --release -p evadrive-server` first")
        self.addr = f"127.0.0.1:{_free_port()}"
        self.log = open(log, "w")
        self.proc = subprocess.Popen(
            [str(binary), "--model", str(model), "--addr", self.addr,
             "--metrics-addr", f"127.0.0.1:{_free_port()}"],
            stdout=self.log, stderr=subprocess.STDOUT)

    def wait_serving(self, timeout: float = 120.0):
        import grpc
        from grpc_health.v1 import health_pb2, health_pb2_grpc
        ch = grpc.insecure_channel(self.addr)
        stub = health_pb2_grpc.HealthStub(ch)
        end = time.time() + timeout
        while time.time() < end:
            if self.proc.poll() is not None:
                sys.exit(f"the server exited ({self.proc.returncode}); see {self.log.name}")
            try:
                if stub.Check(health_pb2.HealthCheckRequest(service=""), timeout=1).status == 1:
                    ch.close()
                    return
            except grpc.RpcError:
                pass
            time.sleep(0.2)
        sys.exit(f"the server did not become SERVING in {timeout} s; see {self.log.name}")

    def close(self):
        self.proc.terminate()
        self.proc.wait(timeout=30)
        self.log.close()


def nearest(candidates: np.ndarray, target: np.ndarray) -> int:
    """Index of the candidate [N, P, 3] closest to target [P, 3] by mean position error."""
    return int(np.argmin(np.linalg.norm(candidates[:, :, :2] - target[None, :, :2], axis=-1).mean(1)))


def _row(scores: list) -> dict:
    """Mean of each key over a list of score dicts (one float per key)."""
    return {k: float(np.mean([s[k] for s in scores])) for k in KEYS}


def _auc(pairs) -> float:
    """Pooled ROC AUC of scores vs binary labels over [(scores [N], labels [N]), ...]; NaN if one class."""
    x = np.concatenate([p[0] for p in pairs]).astype(np.float64)
    y = np.concatenate([p[1] for p in pairs])
    pos, neg = x[y], x[~y]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    order = np.argsort(np.concatenate([pos, neg]), kind="mergesort")
    ranks = np.empty(len(order))
    ranks[order] = np.arange(1, len(order) + 1)
    allv = np.concatenate([pos, neg])
    for v in np.unique(allv):          # average ranks over ties
        m = allv == v
        ranks[m] = ranks[m].mean()
    return float((ranks[:len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def _score1(sc, traj) -> dict:
    s = scorer.score(sc, np.asarray(traj, dtype=np.float64)[None], sc.progress_bound)
    return {k: float(s[k][0]) for k in KEYS}


def evaluate(addr: str, model: Path, scene_file: Path, n_scenes: int, seeds, workers: int):
    from evadrive_client import Planner

    meta, items = scene_sets.read(scene_file)
    items = items[:n_scenes]
    split = meta.get("split", "test")
    worlds = [world.generate(split, int(np.asarray(it["world_index"]).reshape(-1)[0])) for it in items]
    from safetensors.numpy import load_file
    anchors = load_file(str(model / "actor.safetensors"))["anchors"].astype(np.float64)

    planner = Planner(addr, timeout=120.0)
    info = planner.info()
    k_default = info.default_iterations

    def call(job):
        i, seed, preset, k = job
        it = items[i]
        return job, planner.plan(it["ego_status"], it["history"], it["image_features"], preset=preset,
                                 iterations=k, seed=seed, candidates=True)

    jobs = [(i, s, "balanced", k) for i in range(len(items)) for s in seeds for k in (1, 2, 3, 4)]
    jobs += [(i, s, p, k_default) for i in range(len(items)) for s in seeds for p in PRESETS
             if p != "balanced"]
    t0 = time.time()
    with ThreadPoolExecutor(workers) as pool:
        plans = dict(pool.map(call, jobs))
    wall = time.time() - t0

    by_k = {k: [] for k in (1, 2, 3, 4)}
    fronts = {k: [] for k in (1, 2, 3, 4)}
    by_preset = {p: [] for p in PRESETS}
    base = {name: [] for name in ("constant velocity", "nearest anchor to constant velocity",
                                  "nearest anchor to the expert (oracle)",
                                  "actor round 1, random candidate (no critic)",
                                  "actor round 1, refined nearest anchor (no critic)",
                                  "actor + critic, K = 1", "actor round 1, best candidate (oracle)",
                                  "expert")}
    for i, sc in enumerate(worlds):
        cv = constant_velocity(sc)
        a_cv = nearest(anchors, cv)
        base["constant velocity"].append(_score1(sc, cv))
        base["nearest anchor to constant velocity"].append(_score1(sc, anchors[a_cv]))
        base["nearest anchor to the expert (oracle)"].append(_score1(sc, anchors[nearest(anchors, sc.expert)]))
        base["expert"].append(_score1(sc, sc.expert))
        for s in seeds:
            for k in (1, 2, 3, 4):
                p = plans[(i, s, "balanced", k)]
                by_k[k].append(_score1(sc, p.trajectory))
                fronts[k].append([len(r.front) for r in p.rounds])
            for pr in PRESETS:
                key = (i, s, pr, k_default) if pr != "balanced" else (i, s, "balanced", k_default)
                by_preset[pr].append(_score1(sc, plans[key].trajectory))
            r1 = plans[(i, s, "balanced", 1)].rounds[0]
            all1 = scorer.score(sc, r1.candidates.astype(np.float64), sc.progress_bound)
            base["actor round 1, random candidate (no critic)"].append(
                {k: float(np.mean(all1[k])) for k in KEYS})
            base["actor round 1, refined nearest anchor (no critic)"].append(
                {k: float(all1[k][a_cv]) for k in KEYS})
            base["actor + critic, K = 1"].append(by_k[1][-1])
            best = int(np.argmax(all1["PDMS"]))
            base["actor round 1, best candidate (oracle)"].append({k: float(all1[k][best]) for k in KEYS})

    # Why rounds help or hurt: how well the critic ranks candidates per objective, per round
    # (K = 4 plans): AUC of its r_i for the candidates whose true sub-score is 1 vs below 1.
    calib = {t: {k: [] for k in scorer.SUBSCORES} for t in range(4)}
    truth_mean = {t: {k: [] for k in KEYS} for t in range(4)}
    for i, sc in enumerate(worlds):
        for s in seeds:
            for t, r in enumerate(plans[(i, s, "balanced", 4)].rounds):
                true = scorer.score(sc, r.candidates.astype(np.float64), sc.progress_bound)
                for j, k in enumerate(scorer.SUBSCORES):
                    calib[t][k].append((r.candidate_rewards[:, j], true[k] >= 1.0 - 1e-9))
                for k in KEYS:
                    truth_mean[t][k].append(float(np.mean(true[k])))
    critic = {t: {**{k: _auc(calib[t][k]) for k in scorer.SUBSCORES},
                  **{f"mean {k}": float(np.mean(truth_mean[t][k])) for k in KEYS}} for t in range(4)}

    def front_means(k):
        return [float(np.mean([f[t] for f in fronts[k]])) for t in range(k)]

    rel = lambda p: os.path.relpath(p, ROOT)  # noqa: E731
    return {
        "model": rel(model), "scenes": rel(scene_file), "split": split, "n_scenes": len(items),
        "seeds": list(seeds), "default_iterations": k_default, "backend": info.backend,
        "n_candidates": info.n_candidates, "plans": len(jobs), "plan_wall_s": wall,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.processor() or ''}".strip(", "),
        "by_k": {k: {**_row(v), "front_sizes": front_means(k)} for k, v in by_k.items()},
        "by_preset": {p: _row(v) for p, v in by_preset.items()},
        "baselines": {n: _row(v) for n, v in base.items()},
        "critic": critic,
        "_plans": plans, "_worlds": worlds,
    }


def _table(rows: dict, first: str, extra=None) -> str:
    head = f"| {first} | " + " | ".join(KEYS) + (f" | {extra} |" if extra else " |")
    out = [head, "|" + "---|" * (len(KEYS) + 1 + bool(extra))]
    for name, r in rows.items():
        cells = " | ".join(f"{r[k]:.3f}" for k in KEYS)
        tail = f" | {', '.join(f'{x:.1f}' for x in r['front_sizes'])} |" if extra else " |"
        out.append(f"| {name} | {cells}{tail}")
    return "\n".join(out)


def pick_scenes(res: dict) -> list:
    """A turn left, a turn right, a static obstacle ahead, and the worst plan (a failure)."""
    k, seed = res["default_iterations"], res["seeds"][0]
    ws = res["_worlds"]
    picks = []
    for want in ("left", "right"):
        picks += [i for i, sc in enumerate(ws) if world.COMMANDS[sc.command] == want][:1]
    ahead = [i for i, sc in enumerate(ws)
             if any(st and 0 < a[0] < 40 and abs(a[1]) < 6 for st, a in zip(sc.agent_static, sc.agents_at(0.0)))]
    picks += [i for i in ahead if i not in picks][:1]
    pdms = [_score1(sc, res["_plans"][(i, seed, "balanced", k)].trajectory)["PDMS"] for i, sc in enumerate(ws)]
    picks += [i for i in np.argsort(pdms, kind="stable") if i not in picks][:1]
    return [int(i) for i in picks] + [i for i in range(len(ws)) if i not in picks][:4 - len(picks)]


def picture(res: dict, path: Path, picks=None):
    """BEV of a few scenes at the default K, balanced: forward is up, left is left."""
    picks = pick_scenes(res) if picks is None else picks
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    k = res["default_iterations"]
    seed = res["seeds"][0]
    fig, axes = plt.subplots(1, len(picks), figsize=(4.2 * len(picks), 7.5))
    for ax, i in zip(np.atleast_1d(axes), picks):
        sc = res["_worlds"][i]
        p = res["_plans"][(i, seed, "balanced", k)]
        xy = lambda a: (-a[..., 1], a[..., 0])   # noqa: E731 (plot axes: -y right, x up)
        ax.fill(*xy(sc.drivable), color="0.92", zorder=0)
        for lane, d in zip(sc.lanes, sc.lane_dirs):
            ax.plot(*xy(lane), ls="--", lw=0.6, color="0.6" if d > 0 else "tab:purple", zorder=1)
        ax.plot(*xy(sc.route), lw=3, color="tab:green", alpha=0.15, zorder=1)
        a0 = sc.agents_at(0.0)
        for j in range(len(a0)):
            c = world.box_corners(a0[j], *sc.agent_size[j])
            ax.fill(*xy(c), color="0.2" if sc.agent_static[j] else "tab:orange", alpha=0.8, zorder=3)
            if not sc.agent_static[j]:
                a1 = sc.agents_at(1.0)[j]
                ax.annotate("", xy=xy(a1[:2]), xytext=xy(a0[j, :2]),
                            arrowprops=dict(arrowstyle="->", color="tab:orange", lw=0.8), zorder=3)
        ego = world.box_corners(np.zeros(3), world.EGO_LENGTH, world.EGO_WIDTH)
        ax.fill(*xy(ego), color="tab:blue", alpha=0.6, zorder=3)
        last = p.rounds[-1]
        for c in last.candidates:
            ax.plot(*xy(c), color="0.55", lw=0.5, alpha=0.6, zorder=2)
        for c in last.front_trajectories:
            ax.plot(*xy(c), color="tab:blue", lw=1.0, zorder=4)
        ax.plot(*xy(sc.expert), color="tab:green", lw=2, ls="--", zorder=5, label="expert")
        ax.plot(*xy(p.trajectory), color="tab:red", lw=2, marker=".", zorder=6, label="chosen")
        s = _score1(sc, p.trajectory)
        subs = " ".join(f"{kk} {s[kk]:.1f}" for kk in scorer.SUBSCORES)
        ax.set_title(f"scene {i} ({world.COMMANDS[sc.command]}), K={k}, front {len(last.front)}\n"
                     f"PDMS {s['PDMS']:.2f} (expert {_score1(sc, sc.expert)['PDMS']:.2f})\n{subs}",
                     fontsize=9)
        near = [a[0] for a, st in zip(a0, sc.agent_static) if st and 0 < a[0] < 40 and abs(a[1]) < 6]
        top = max([20.0, float(np.max(last.candidates[..., 0])), float(np.max(sc.expert[:, 0]))] + near) + 6
        ax.set_ylim(-6, top)
        ax.set_xlim(-(top + 6) / 4, (top + 6) / 4)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    np.atleast_1d(axes)[0].legend(loc="lower left", fontsize=8)
    fig.suptitle("grey: all last-round candidates, blue: Pareto front, red: chosen, green: expert",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report(res: dict, out: Path, command: str):
    k = res["default_iterations"]
    md = [
        f"# Evaluation of `{res['model']}` on held-out scenes, through the server",
        "",
        f"{res['n_scenes']} scenes of the `{res['split']}` split ({res['scenes']}) x seeds "
        f"{res['seeds']}; {res['plans']} plans from the server (backend `{res['backend']}`, "
        f"N = {res['n_candidates']} candidates, M = default) in {res['plan_wall_s']:.1f} s on "
        f"{res['machine']}. Scores: `evadrive.scorer` (PDM-style, README §16). Made with:",
        "",
        f"    {command}",
        "",
        "## Iterations K (balanced preset), Table 6",
        "",
        _table({f"K = {kk}": r for kk, r in res["by_k"].items()}, "K", "mean front size per round"),
        "",
        f"## Preference presets (K = {k}), Table 7",
        "",
        _table(res["by_preset"], "preset"),
        "",
        "## Baselines",
        "",
        _table(res["baselines"], "planner"),
        "",
        "## The critic per round (K = 4, balanced)",
        "",
        "AUC of the critic's predicted reward r_i at telling candidates whose true sub-score is 1",
        "from the rest (0.5 = chance), and the true mean score of all N candidates of the round.",
        "",
        "| round | " + " | ".join(f"AUC {k}" for k in scorer.SUBSCORES) + " | "
        + " | ".join(f"mean {k}" for k in KEYS) + " |",
        "|" + "---|" * (1 + len(scorer.SUBSCORES) + len(KEYS)),
        *[f"| {t + 1} | " + " | ".join(f"{c[k]:.3f}" for k in scorer.SUBSCORES) + " | "
          + " | ".join(f"{c['mean ' + k]:.3f}" for k in KEYS) + " |" for t, c in res["critic"].items()],
        "",
        "![BEV of four held-out scenes](bev.png)",
        "",
    ]
    (out / "EVAL.md").write_text("\n".join(md) + "\n")
    public = {k2: v for k2, v in res.items() if not k2.startswith("_")}
    (out / "results.json").write_text(json.dumps(public, indent=1) + "\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=ROOT / "models" / "demo")
    ap.add_argument("--scenes", type=Path, default=ROOT / "models" / "scenes" / "demo.safetensors")
    ap.add_argument("--addr", help="a running server (default: start target/release/evadrive-server)")
    ap.add_argument("--n-scenes", type=int, default=100)
    ap.add_argument("--seeds", default="1,2")
    ap.add_argument("--workers", type=int, default=8, help="concurrent calls (the server batches them)")
    ap.add_argument("--out", type=Path, default=ROOT / "models" / "eval")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    server = None
    addr = a.addr
    if addr is None:
        server = Server(a.model, Path(tempfile.gettempdir()) / "evadrive-evaluate-server.log")
        server.wait_serving()
        addr = server.addr
    try:
        seeds = [int(s) for s in a.seeds.split(",")]
        res = evaluate(addr, a.model, a.scenes, a.n_scenes, seeds, a.workers)
    finally:
        if server is not None:
            server.close()
    rel = lambda p: os.path.relpath(p, ROOT)  # noqa: E731
    command = (f".venv/bin/python -m evadrive.evaluate --model {rel(a.model)} --scenes {rel(a.scenes)} "
               f"--n-scenes {a.n_scenes} --seeds {a.seeds} --out {rel(a.out)}")
    report(res, a.out, command)
    picture(res, a.out / "bev.png")
    print((a.out / "EVAL.md").read_text())


if __name__ == "__main__":
    main()
