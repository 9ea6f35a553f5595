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
import shutil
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
        """`model` None: the binary's embedded default model. The binary is
        target/release/evadrive-server, or $EVADRIVE_SERVER_BIN (as the tests' harness)."""
        binary = Path(os.environ.get("EVADRIVE_SERVER_BIN", ROOT / "target" / "release" / "evadrive-server"))
        if not binary.exists():
            sys.exit(f"{binary} is missing: run `cargo build --release -p evadrive-server` first")
        self.addr = f"127.0.0.1:{_free_port()}"
        self.log = open(log, "w")
        self.proc = subprocess.Popen(
            [str(binary), *(["--model", str(model)] if model is not None else []), "--addr", self.addr,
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


CUSTOM = "custom"     # halfway between conservative and aggressive (README §17)


def custom_weights() -> list:
    from .config import PRESETS as W
    return [(a + b) / 2 for a, b in zip(W["conservative"], W["aggressive"])]


def _make_world(args):
    split, i = args
    from . import features
    sc = world.generate(split, i)
    return sc, features.encode(sc)


def held_out(n: int, split: str = "test", workers: int = 2, cache: Path = ROOT / "models" / ".cache"):
    """World scenes 0..n-1 of `split` with their features (the first 100 of `test` are exactly
    models/scenes/demo.safetensors), cached as a pickle."""
    import pickle
    path = cache / f"eval_{split}_{n}.pkl"
    if path.is_file():
        return pickle.loads(path.read_bytes())
    from multiprocessing import Pool
    with Pool(workers) as pool:
        out = pool.map(_make_world, [(split, i) for i in range(n)], chunksize=8)
    cache.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(out))
    return out


def plan_all(addr: str, items, jobs, workers: int):
    """{job: Plan} for jobs (i, seed, preference, K); the preference is a preset name or CUSTOM."""
    from evadrive_client import Planner
    planner = Planner(addr, timeout=120.0)

    def call(job):
        i, seed, pref, k = job
        f = items[i][1]
        kw = {"weights": custom_weights()} if pref == CUSTOM else {"preset": pref}
        return job, planner.plan(f["ego_status"], f["history"], f["image_features"], iterations=k,
                                 seed=seed, candidates=True, **kw)

    t0 = time.time()
    with ThreadPoolExecutor(workers) as pool:
        plans = dict(pool.map(call, jobs))
    return plans, time.time() - t0, planner.info()


def latency(addr: str, items, ks, n: int) -> dict:
    """Per-scene latency against K: n sequential single-scene calls per K (batch size 1), ms."""
    from evadrive_client import Planner
    planner = Planner(addr, timeout=120.0)
    out = {}
    for k in ks:
        ms = []
        for i in range(n):
            f = items[i % len(items)][1]
            t0 = time.perf_counter()
            planner.plan(f["ego_status"], f["history"], f["image_features"], preset="balanced",
                         iterations=k, seed=i)
            ms.append(1e3 * (time.perf_counter() - t0))
        out[k] = {"p50_ms": float(np.percentile(ms, 50)), "p90_ms": float(np.percentile(ms, 90)),
                  "mean_ms": float(np.mean(ms))}
    return out


def paired_ci(a: np.ndarray, b: np.ndarray, n_boot: int = 2000, seed: int = 0):
    """Mean of a - b over [scenes, seeds] and its 95% paired bootstrap interval, resampling
    scenes (the seeds of a scene stay together: they share its world)."""
    d = (np.asarray(a) - np.asarray(b)).mean(1)                     # per scene
    g = np.random.default_rng(seed)
    boots = d[g.integers(0, len(d), (n_boot, len(d)))].mean(1)
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return float(d.mean()), float(lo), float(hi)


def _scores(worlds, plans, settings, seeds):
    """{setting: {key: [scenes, seeds] array}} of the chosen plans' true scores."""
    out = {}
    for name, (pref, k) in settings.items():
        arr = {key: np.zeros((len(worlds), len(seeds))) for key in KEYS}
        for i, sc in enumerate(worlds):
            for j, s in enumerate(seeds):
                sco = _score1(sc, plans[(i, s, pref, k)].trajectory)
                for key in KEYS:
                    arr[key][i, j] = sco[key]
        out[name] = arr
    return out


def evaluate(model: Path, n_scenes: int, seeds, workers: int, previous: Path = None,
             latency_plans: int = 100, addr: str = None) -> dict:
    items = held_out(n_scenes)
    worlds = [sc for sc, _ in items]
    from safetensors.numpy import load_file
    anchors = load_file(str(model / "actor.safetensors"))["anchors"].astype(np.float64)
    manifest = json.loads((model / "manifest.json").read_text())
    ks = list(range(1, int(manifest["max_iterations"]) + 1))
    k_default = int(manifest["default_iterations"])
    prefs = [p for p in PRESETS if p != "balanced"] + [CUSTOM]
    jobs = [(i, s, "balanced", k) for i in range(len(items)) for s in seeds for k in ks]
    jobs += [(i, s, p, k_default) for i in range(len(items)) for s in seeds for p in prefs]
    with serving(model, addr) as a:
        plans, wall, info = plan_all(a, items, jobs, workers)
        lat = latency(a, items, ks, latency_plans) if latency_plans else {}
    settings = {f"K = {k}": ("balanced", k) for k in ks}
    settings.update({p: (p, k_default) for p in prefs})
    scores = _scores(worlds, plans, settings, seeds)
    scores["balanced"] = scores[f"K = {k_default}"]

    # the same weights under the paper's literal loop (README §6), and the previous default model
    other = {}
    if manifest.get("loop") == "elitist":
        with tempfile.TemporaryDirectory() as tmp:
            paper = Path(tmp) / model.name
            shutil.copytree(model, paper)
            m = dict(manifest, loop="paper", n_elite=0)
            (paper / "manifest.json").write_text(json.dumps(m, indent=2) + "\n")
            pj = [(i, s, "balanced", k) for i in range(len(items)) for s in seeds for k in ks if k > 1]
            with serving(paper, None) as a:
                pp, _, _ = plan_all(a, items, pj, workers)
            other.update({f"paper loop, K = {k}": v for k, v in _scores(
                worlds, pp, {k: ("balanced", k) for k in ks if k > 1}, seeds).items()})
    if previous is not None:
        pj = [(i, s, "balanced", k) for i in range(len(items)) for s in seeds for k in (1, 2)]
        with serving(previous, None) as a:
            pp, _, _ = plan_all(a, items, pj, workers)
        other.update({f"previous model, K = {k}": v for k, v in _scores(
            worlds, pp, {k: ("balanced", k) for k in (1, 2)}, seeds).items()})
    scores.update(other)

    # Oracle per K: the best candidate by the true PDMS among every candidate the K rounds made
    oracle = {k: [] for k in ks}
    fronts = {k: [] for k in ks}
    calib = {t: {o: [] for o in scorer.SUBSCORES} for t in range(ks[-1])}
    truth_mean = {t: {key: [] for key in KEYS} for t in range(ks[-1])}
    for i, sc in enumerate(worlds):
        for s in seeds:
            for k in ks:
                p = plans[(i, s, "balanced", k)]
                fronts[k].append([len(r.front) for r in p.rounds])
                best = None
                for t, r in enumerate(p.rounds):
                    true = scorer.score(sc, r.candidates.astype(np.float64), sc.progress_bound)
                    j = int(np.argmax(true["PDMS"]))
                    if best is None or true["PDMS"][j] > best["PDMS"]:
                        best = {key: float(true[key][j]) for key in KEYS}
                    if k == ks[-1]:
                        for o, name in enumerate(scorer.SUBSCORES):
                            calib[t][name].append((r.candidate_rewards[:, o], true[name] >= 1.0 - 1e-9))
                        for key in KEYS:
                            truth_mean[t][key].append(float(np.mean(true[key])))
                oracle[k].append(best)
    critic = {t: {**{o: _auc(calib[t][o]) for o in scorer.SUBSCORES},
                  **{f"mean {key}": float(np.mean(truth_mean[t][key])) for key in KEYS}} for t in calib}

    base = {name: [] for name in ("constant velocity", "nearest anchor to constant velocity",
                                  "nearest anchor to the expert (oracle)", "expert")}
    for sc in worlds:
        cv = constant_velocity(sc)
        base["constant velocity"].append(_score1(sc, cv))
        base["nearest anchor to constant velocity"].append(_score1(sc, anchors[nearest(anchors, cv)]))
        base["nearest anchor to the expert (oracle)"].append(_score1(sc, anchors[nearest(anchors, sc.expert)]))
        base["expert"].append(_score1(sc, sc.expert))

    def diff(a, b):
        return {key: paired_ci(scores[a][key], scores[b][key]) for key in KEYS}

    comparisons = {}
    for k in ks[1:]:
        comparisons[f"K = {k} - K = {k - 1}"] = diff(f"K = {k}", f"K = {k - 1}")
    for k in ks:
        if k > k_default + 1:
            comparisons[f"K = {k} - K = {k_default}"] = diff(f"K = {k}", f"K = {k_default}")
    for p in prefs:
        comparisons[f"{p} - balanced"] = diff(p, "balanced")
    comparisons["aggressive - conservative"] = diff("aggressive", "conservative")
    comparisons[f"{CUSTOM} - conservative"] = diff(CUSTOM, "conservative")
    comparisons[f"aggressive - {CUSTOM}"] = diff("aggressive", CUSTOM)
    for name in other:
        k = int(name.rsplit("= ", 1)[1])
        comparisons[f"elitist K = {k_default} - {name}"] = diff(f"K = {k_default}", name)
        if name.startswith("paper loop") and k != k_default:
            comparisons[f"elitist K = {k} - {name}"] = diff(f"K = {k}", name)

    mean = lambda arr: {key: float(arr[key].mean()) for key in KEYS}  # noqa: E731
    rel = lambda p: os.path.relpath(p, ROOT)  # noqa: E731
    return {
        "model": rel(model), "previous": rel(previous) if previous else None, "split": "test",
        "n_scenes": len(items), "seeds": list(seeds), "default_iterations": k_default,
        "loop": manifest.get("loop"), "backend": info.backend, "n_candidates": info.n_candidates,
        "plans": len(jobs), "plan_wall_s": wall,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.processor() or ''}".strip(", "),
        "by_k": {str(k): {**mean(scores[f"K = {k}"]), "front_sizes":
                          [float(np.mean([f[t] for f in fronts[k]])) for t in range(k)],
                          "oracle": _row(oracle[k]), **({"latency": lat[k]} if k in lat else {})}
                 for k in ks},
        "by_preset": {p: mean(scores[p]) for p in ("conservative", "balanced", "aggressive", "comfort", CUSTOM)},
        "others": {n: mean(v) for n, v in other.items()},
        "baselines": _baseline_rows(base, scores, k_default),
        "comparisons": comparisons,
        # the 95% interval of each K's mean PDMS (the plot's band): the bootstrap of the
        # per-scene means, as paired_ci against 0
        "pdms_ci": {str(k): list(paired_ci(scores[f"K = {k}"]["PDMS"], 0.0)[1:]) for k in ks},
        "critic": critic,
        "_plans": plans, "_worlds": worlds,
    }


def _baseline_rows(base, scores, k_default):
    rows = {n: _row(v) for n, v in base.items()}
    rows["actor + critic, K = 1"] = {key: float(scores["K = 1"][key].mean()) for key in KEYS}
    rows[f"actor + critic, K = {k_default} (default)"] = {key: float(scores[f"K = {k_default}"][key].mean())
                                                         for key in KEYS}
    return rows


class serving:
    """`with serving(model, addr) as a`: a running server's address, or the release binary on
    loopback for `model` while the block runs."""

    def __init__(self, model: Path, addr):
        self.model, self.addr, self.server = model, addr, None

    def __enter__(self):
        if self.addr:
            return self.addr
        self.server = Server(self.model, Path(tempfile.gettempdir()) / f"evadrive-evaluate-{self.model.name}.log")
        self.server.wait_serving()
        return self.server.addr

    def __exit__(self, *exc):
        if self.server is not None:
            self.server.close()


def _table(rows: dict, first: str, extra=None) -> str:
    """Mean scores per row; `extra`: {column: fn(row) -> str}."""
    extra = extra or {}
    out = [f"| {first} | " + " | ".join(KEYS) + "".join(f" | {c}" for c in extra) + " |",
           "|" + "---|" * (len(KEYS) + 1 + len(extra))]
    for name, r in rows.items():
        cells = " | ".join(f"{r[k]:.3f}" for k in KEYS)
        out.append(f"| {name} | {cells}" + "".join(f" | {fn(r)}" for fn in extra.values()) + " |")
    return "\n".join(out)


def _ci_table(comparisons: dict) -> str:
    out = ["| difference | " + " | ".join(KEYS) + " |", "|" + "---|" * (len(KEYS) + 1)]
    for name, c in comparisons.items():
        cells = []
        for k in KEYS:
            m, lo, hi = c[k]
            mark = "**" if lo > 0 or hi < 0 else ""
            cells.append(f"{mark}{m:+.3f} [{lo:+.3f}, {hi:+.3f}]{mark}")
        out.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(out)


HISTORY = [  # earlier versions of this report (README §17), for comparison
    ("v1 model, paper loop (stop 10), 100 scenes x 2 seeds", "0.788", "0.768", "0.718", "0.739",
     "conservative 0.900 / aggressive 0.914"),
]


def tradeoff_plot(res: dict, path: Path):
    """PDMS (with the 95% interval of each K's mean) and per-scene latency against K."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    ks = sorted(int(k) for k in res["by_k"])
    pdms = [res["by_k"][str(k)]["PDMS"] for k in ks]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(ks, pdms, "o-", color="tab:blue", label="PDMS (elitist loop, balanced)")
    err = [res["pdms_ci"][str(k)] for k in ks]
    ax.fill_between(ks, [e[0] for e in err], [e[1] for e in err], color="tab:blue", alpha=0.2)
    paper = [res["others"].get(f"paper loop, K = {k}", {}).get("PDMS") for k in ks]
    if any(p is not None for p in paper):
        ax.plot([k for k, p in zip(ks, paper) if p is not None] or [1],
                [p for p in paper if p is not None] or [pdms[0]], "s--", color="tab:gray", label="PDMS (paper loop)")
    ax.set_xlabel("rounds K"), ax.set_ylabel("PDMS"), ax.set_xticks(ks), ax.grid(alpha=0.3)
    if all("latency" in res["by_k"][str(k)] for k in ks):
        ax2 = ax.twinx()
        ax2.plot(ks, [res["by_k"][str(k)]["latency"]["p50_ms"] for k in ks], "^-", color="tab:red",
                 label="latency p50, batch 1 (ms)")
        ax2.set_ylabel("per-scene latency, ms", color="tab:red")
        ax2.legend(loc="lower right", fontsize=8)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(f"PDMS and latency against K ({res['n_scenes']} scenes x {len(res['seeds'])} seeds)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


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
    lat = lambda r: f"{r['latency']['p50_ms']:.1f}" if "latency" in r else ""  # noqa: E731
    md = [
        f"# Evaluation of `{res['model']}` on held-out scenes, through the server",
        "",
        f"{res['n_scenes']} scenes of the `{res['split']}` split (world seeds 2 000 000..) x seeds "
        f"{res['seeds']}; {res['plans']} plans of the model from the server (backend `{res['backend']}`, "
        f"{res['loop']} loop, N = {res['n_candidates']}, M = default) in {res['plan_wall_s']:.1f} s, plus "
        f"the paper-loop and previous-model runs, on {res['machine']}. Scores: `evadrive.scorer` "
        "(PDM-style, README §16). Differences are paired (same scene, seed and world) with 95% "
        "bootstrap intervals over scenes (2000 resamples); **bold** intervals exclude 0. Made with:",
        "",
        f"    {command}",
        "",
        "## Iterations K (balanced preset), Table 6",
        "",
        "Oracle: the best candidate by the true PDMS among every candidate the K rounds produced. "
        "Latency: median of sequential single-scene Plan calls (batch 1) from a Python client on the same machine.",
        "",
        _table({f"K = {kk}": r for kk, r in res["by_k"].items()}, "K", {
            "oracle PDMS": lambda r: f"{r['oracle']['PDMS']:.3f}",
            "front size per round": lambda r: ", ".join(f"{x:.1f}" for x in r["front_sizes"]),
            "latency p50 (ms)": lat}),
        "",
        "![PDMS and latency against K](k_tradeoff.png)",
        "",
        f"## Preference presets (K = {k}), Table 7",
        "",
        f"`custom` = {custom_weights()} (halfway between conservative and aggressive).",
        "",
        _table(res["by_preset"], "preset"),
        "",
        "## Same weights, other loops; the previous model",
        "",
        _table(res["others"], "planner (balanced)"),
        "",
        "## Paired differences (95% CI)",
        "",
        _ci_table(res["comparisons"]),
        "",
        "## Baselines",
        "",
        _table(res["baselines"], "planner"),
        "",
        f"## The critic per round (K = {max(int(x) for x in res['by_k'])}, balanced)",
        "",
        "AUC of the critic's predicted reward r_i at telling candidates whose true sub-score is 1",
        "from the rest (0.5 = chance), and the true mean score of all N slots of the round (elites included).",
        "",
        "| round | " + " | ".join(f"AUC {o}" for o in scorer.SUBSCORES) + " | "
        + " | ".join(f"mean {o}" for o in KEYS) + " |",
        "|" + "---|" * (1 + len(scorer.SUBSCORES) + len(KEYS)),
        *[f"| {int(t) + 1} | " + " | ".join(f"{c[o]:.3f}" for o in scorer.SUBSCORES) + " | "
          + " | ".join(f"{c['mean ' + o]:.3f}" for o in KEYS) + " |" for t, c in res["critic"].items()],
        "",
        "## History (PDMS at K = 1..4, balanced; preset EP at the default K)",
        "",
        "| version | K = 1 | K = 2 | K = 3 | K = 4 | presets (EP) |",
        "|---|---|---|---|---|---|",
        *[f"| {' | '.join(h)} |" for h in HISTORY],
        f"| this report | " + " | ".join(f"{res['by_k'][str(kk)]['PDMS']:.3f}" for kk in range(1, 5)
                                        if str(kk) in res["by_k"])
        + f" | conservative {res['by_preset']['conservative']['EP']:.3f} / aggressive "
          f"{res['by_preset']['aggressive']['EP']:.3f} |",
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
    ap.add_argument("--previous", type=Path, default=ROOT / "models" / "demo-v1",
                    help="the previous default model, compared at K = 1, 2 ('' to skip)")
    ap.add_argument("--addr", help="a running server for --model (default: start target/release/evadrive-server)")
    ap.add_argument("--n-scenes", type=int, default=1000)
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--workers", type=int, default=8, help="concurrent calls (the server batches them)")
    ap.add_argument("--latency-plans", type=int, default=100, help="sequential calls per K for the latency column")
    ap.add_argument("--out", type=Path, default=ROOT / "models" / "eval")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    seeds = [int(s) for s in a.seeds.split(",")]
    previous = a.previous if a.previous and str(a.previous) not in ("", ".") else None
    res = evaluate(a.model, a.n_scenes, seeds, a.workers, previous, a.latency_plans, a.addr)
    rel = lambda p: os.path.relpath(p, ROOT)  # noqa: E731
    command = (f".venv/bin/python -m evadrive.evaluate --model {rel(a.model)} --n-scenes {a.n_scenes} "
               f"--seeds {a.seeds} --out {rel(a.out)}")
    report(res, a.out, command)
    picture(res, a.out / "bev.png")
    tradeoff_plot(res, a.out / "k_tradeoff.png")
    print((a.out / "EVAL.md").read_text())


if __name__ == "__main__":
    main()
