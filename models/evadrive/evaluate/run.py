"""Closed-book evaluation of a served model on the held-out scenes, through the running server.

    python -m evadrive.evaluate [--model models/demo] [--scenes models/scenes/demo.safetensors]
                                [--addr HOST:PORT] [--out models/eval]

Every plan comes from the gRPC server (started here on loopback from `target/release/
evadrive-server --model MODEL` unless `--addr` names a running one); Python only rebuilds each
world scene (`labelled.generate`) and scores trajectories (`scorer.score`). Reported, per setting,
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

The parts: evadrive/evaluate/serving.py (the server and the plans asked of it), evadrive/evaluate/scores.py (true scores,
paired intervals), evadrive/evaluate/report.py (EVAL.md, the pictures); here, the held-out scenes, the
settings compared and the command line.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
from pathlib import Path

import numpy as np

from evadrive.world import scenes as scene_sets
from evadrive.contract.config import paper_loop
from evadrive.world import labelled
from evadrive.world import scorer
from evadrive.evaluate.report import picture, report, tradeoff_plot
from evadrive.evaluate.scores import KEYS, _auc, _row, _score1, _scores, nearest, paired_ci
from evadrive.evaluate.serving import CUSTOM, ROOT, latency, plan_all, serving
from evadrive.world.expert import constant_velocity

PRESETS = ("conservative", "balanced", "aggressive", "comfort")

__all__ = ["evaluate", "held_out", "main", "KEYS", "ROOT", "CUSTOM", "PRESETS", "plan_all", "paired_ci",
           "nearest", "picture", "report", "tradeoff_plot"]


def _make_world(args):
    split, i = args
    from evadrive.world import features
    sc = labelled.generate(split, i)
    return sc, features.encode(sc, fine=True)


def held_out(n: int, split: str = "test", workers: int = 2, cache: Path = ROOT / "models" / ".cache"):
    """World scenes 0..n-1 of `split` with their fine features (features.encode(fine=True); a
    coarse model reads their first 32, `features.for_model`; the first 100 of `test` are exactly
    models/scenes/demo.safetensors), cached as a pickle."""
    import pickle
    path = cache / f"eval_fine_{split}_{n}.pkl"
    if path.is_file():
        from evadrive.world import cache as cache_file
        return cache_file.load(path)
    from multiprocessing import Pool
    with Pool(workers) as pool:
        out = pool.map(_make_world, [(split, i) for i in range(n)], chunksize=8)
    cache.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(out))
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
            m = paper_loop(manifest)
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
    truth = {}                           # (scene, seed) -> true scores of each round at K = max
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
                        truth.setdefault((i, s), []).append(true)
                        for o, name in enumerate(scorer.SUBSCORES):
                            calib[t][name].append((r.candidate_rewards[:, o], true[name] >= 1.0 - 1e-9))
                        for key in KEYS:
                            truth_mean[t][key].append(float(np.mean(true[key])))
                oracle[k].append(best)
    critic = {t: {**{o: _auc(calib[t][o]) for o in scorer.SUBSCORES},
                  **{f"mean {key}": float(np.mean(truth_mean[t][key])) for key in KEYS}} for t in calib}
    refinement = refinement_gains(worlds, plans, seeds, ks, truth)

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
        "refinement": refinement,
        "_plans": plans, "_worlds": worlds,
    }


def refined_slots(prev, n: int):
    """(slots, sources): the slots of the round after `prev` that the network refined, and the
    candidate of `prev` each started from (README §6 step 7; no elites in the paper loop)."""
    e = 0 if prev.elites is None else len(prev.elites)
    slots = np.arange(e, n)
    return slots, np.asarray(prev.guidance)[(slots - e) % len(prev.guidance)]


def refinement_gains(worlds, plans, seeds, ks, truth) -> dict:
    """Why more rounds do or do not pay, per round t >= 1 of the K = max balanced plans: the true
    score of each refined slot minus that of its anchor (slot n >= E' starts from round t-1's
    candidate g[(n - E') mod M], README §6 step 7), as paired intervals over scenes, and per K the
    share of answers that are a candidate the last round refined rather than a carried elite.
    `truth[(scene, seed)]`: the true scores of every round's candidates of the K = max plan."""
    k_max = ks[-1]
    gain = {t: {key: [] for key in KEYS} for t in range(1, k_max)}
    for i in range(len(worlds)):
        for s in seeds:
            rs = plans[(i, s, "balanced", k_max)].rounds
            for t in range(1, k_max):
                prev, cur = rs[t - 1], rs[t]
                slots, src = refined_slots(prev, len(cur.candidates))
                a, b = truth[(i, s)][t - 1], truth[(i, s)][t]
                for key in KEYS:
                    gain[t][key].append(float(np.mean(b[key][slots] - a[key][src])))
    new_answer = {}
    for k in ks[1:]:
        got = [plans[(i, s, "balanced", k)] for i in range(len(worlds)) for s in seeds]
        new_answer[str(k)] = float(np.mean([p.final_index >= len(p.rounds[-2].elites) for p in got]))
    shape = (len(worlds), len(seeds))
    return {"gain": {str(t + 1): {key: list(paired_ci(np.reshape(v, shape), 0.0)) for key, v in g.items()}
                     for t, g in gain.items()},
            "new_answer": new_answer}


def _baseline_rows(base, scores, k_default):
    rows = {n: _row(v) for n, v in base.items()}
    rows["actor + critic, K = 1"] = {key: float(scores["K = 1"][key].mean()) for key in KEYS}
    rows[f"actor + critic, K = {k_default} (default)"] = {key: float(scores[f"K = {k_default}"][key].mean())
                                                         for key in KEYS}
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=ROOT / "models" / "demo")
    ap.add_argument("--previous", type=Path, default=ROOT / "models" / "previous" / "demo-v5",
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
