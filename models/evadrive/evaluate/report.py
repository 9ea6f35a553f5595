"""The evaluation's outputs (evadrive/evaluate/run.py): EVAL.md and results.json, the PDMS/latency trade-off
against K (k_tradeoff.png) and the BEV picture of a few scenes (bev.png).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from evadrive.world import scorer
from evadrive.world import world
from evadrive.evaluate.scores import KEYS, _score1
from evadrive.evaluate.serving import custom_weights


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
    ("v2 model (demo-v2), elitist loop (stop 23), 1000 scenes x 3 seeds", "0.806", "0.805", "0.805", "0.805",
     "conservative 0.790 / aggressive 0.940"),
    ("v3 model (demo-v3), elitist loop without steps (stop 24), 1000 scenes x 3 seeds", "0.850", "0.850",
     "0.850", "0.850", "conservative 0.792 / aggressive 0.939"),
    ("v4 model (demo-v4), pooled critic with format 3's steps (stops 34-37), 1000 scenes x 3 seeds", "0.850",
     "0.854", "0.855", "0.855", "conservative 0.792 / aggressive 0.942"),
    ("v5 model (demo-v5), gather critic (stops 38-39, EVAL_demo_v5.md), 1000 scenes x 3 seeds", "0.931",
     "0.935", "0.935", "0.934", "conservative 0.932 / aggressive 0.956"),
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
        *_refinement_rows(res),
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


def _refinement_rows(res) -> list:
    """The refinement table: what a round adds over the front members it starts from."""
    ref = res.get("refinement")
    if not ref:
        return []
    ci = lambda c: f"{c[0]:+.3f} [{c[1]:+.3f}, {c[2]:+.3f}]"  # noqa: E731
    share = ", ".join(f"K = {k}: {100 * v:.1f}%" for k, v in ref["new_answer"].items())
    return [
        "## What a round adds (K = %d, balanced)" % max(int(x) for x in res["by_k"]),
        "",
        "True score of each slot of round t refined from a guidance draw minus that of the front",
        "member it was refined from (its anchor), averaged per scene, with 95% intervals over scenes",
        "x seeds (after the manifest's steps, README §6 step 2). The answer is such a slot of the last",
        f"round, not an elite's, in {share} of the plans.",
        "",
        "| round | " + " | ".join(KEYS) + " |",
        "|" + "---|" * (1 + len(KEYS)),
        *[f"| {t} | " + " | ".join(ci(g[key]) for key in KEYS) + " |" for t, g in ref["gain"].items()],
        "",
    ]
