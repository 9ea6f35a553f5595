"""The closed-loop report (`models/eval/CLOSED_LOOP.md`) from `closed_loop.json` alone (written
by `python -m evadrive.closed_loop`, README §16a): the settings' names, seeds and step period
are in the JSON, so this module needs nothing from the loop."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from evadrive.evaluate.scores import paired_ci

REFERENCE = "model K = 2, balanced"
LABELS = {"collision": "collision", "offroad": "off-road", "route_completion": "route compl.",
          "mean_speed": "speed m/s", "mean_abs_jerk": "abs. jerk m/s^3"}
METRICS = tuple(LABELS)   # per-episode values every episode record carries
# how closed_loop.json's "prediction" rolled the other vehicles out in the model's inputs
_ROLLOUT = {"cv": "at constant velocity", "lane": "along the lane each heads for (`highway.lane_rollout`)"}


def _tracker(version: str) -> str:
    """closed_loop.json's "tracker" (episode.Tracker.VERSION) in words."""
    if version.startswith("preview-speed"):
        ahead = version.split()[1] if " " in version else "1.0"
        return f"a speed controller that reaches the plan's speed {ahead} s ahead in {ahead} s"
    return "a speed controller on the plan's mean speed over the next second"


def row(eps: list) -> dict:
    r = {m: float(np.mean([e[m] for e in eps])) for m in METRICS}
    plan = np.concatenate([e["plan_ms"] for e in eps]) if any(e["plan_ms"] for e in eps) else np.array([])
    enc = np.concatenate([e["encode_ms"] for e in eps]) if any(e["encode_ms"] for e in eps) else np.array([])
    r.update(episodes=len(eps), steps=int(sum(e["steps"] for e in eps)),
             misses=int(sum(e["misses"] for e in eps)),
             plan_p50=float(np.percentile(plan, 50)) if len(plan) else None,
             plan_p99=float(np.percentile(plan, 99)) if len(plan) else None,
             encode_p50=float(np.percentile(enc, 50)) if len(enc) else None,
             step_ms=float(np.mean([e["step_ms"] for e in eps])),
             episode_s=float(np.mean([e["episode_s"] for e in eps])))
    return r


def diff(a: list, b: list) -> dict:
    """Paired difference a - b over the shared seeds: {metric: (mean, lo, hi)}."""
    sa, sb = {e["seed"]: e for e in a}, {e["seed"]: e for e in b}
    seeds = sorted(set(sa) & set(sb))
    return {m: paired_ci(np.array([[sa[s][m]] for s in seeds]), np.array([[sb[s][m]] for s in seeds]))
            for m in METRICS} | {"n": len(seeds)}


def comparisons(eps: dict, settings: dict) -> dict:
    pairs = [(REFERENCE, "IDM/MOBIL"), (REFERENCE, "constant velocity"), (REFERENCE, settings["previous"])]
    pairs += [(v, REFERENCE) for v in settings["variations"]]
    pairs += [("model K = 2, aggressive", "model K = 2, conservative")]
    return {f"{a} - {b}": diff(eps[a], eps[b]) for a, b in pairs if a in eps and b in eps}


def _in_order(eps_all: dict) -> list:
    """(scenario, episodes) in highway.SCENARIOS' order (the settings finish in any order)."""
    from evadrive.highway.env import SCENARIOS
    return [(s, eps_all[s]) for s in SCENARIOS if s in eps_all]


def _fmt(x, pct=False):
    return "-" if x is None else f"{100 * x:.0f}%" if pct else f"{x:.2f}"


def table(eps: dict, settings: dict) -> str:
    head = ("| driver | episodes | collision | off-road | route compl. | speed m/s | abs. jerk m/s^3 | "
            "Plan p50 / p99 ms | misses / plans | encode p50 ms | step ms | episode s |")
    lines = [head, "|" + "---|" * 12]
    for name in settings["main"] + settings["variations"]:
        if name not in eps:
            continue
        r = row(eps[name])
        lat = "-" if r["plan_p50"] is None else f"{r['plan_p50']:.1f} / {r['plan_p99']:.1f}"
        miss = f"{r['misses']} / {r['steps']}" if r["plan_p50"] is not None else "-"
        enc = "-" if r["encode_p50"] is None else f"{r['encode_p50']:.1f}"
        lines.append(f"| {name} | {r['episodes']} | {_fmt(r['collision'], 1)} | {_fmt(r['offroad'], 1)} | "
                     f"{_fmt(r['route_completion'])} | {_fmt(r['mean_speed'])} | {_fmt(r['mean_abs_jerk'])} | "
                     f"{lat} | {miss} | {enc} | {r['step_ms']:.0f} | {r['episode_s']:.1f} |")
    return "\n".join(lines)


def ci_table(comp: dict) -> str:
    lines = ["| difference | n | " + " | ".join(LABELS[m] for m in METRICS) + " |", "|" + "---|" * (2 + len(METRICS))]
    for name, c in comp.items():
        cells = [f"{c[m][0]:+.3f} [{c[m][1]:+.3f}, {c[m][2]:+.3f}]" for m in METRICS]
        lines.append(f"| {name} | {c['n']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write(res: dict, path: Path):
    eps_all = res["episodes"]
    load = (f", load average {res['load_avg'][0]:.1f} at the start and {res['load_avg'][1]:.1f} at the end"
            if None not in res.get("load_avg", [None]) else "")
    served = f"`{res['model']}`" + (f" version `{res['model_version']}`" if res.get("model_version") else "")
    trained = (f"{served}, backend `{res['backend']}`, the demo model fine-tuned on highway-env "
               "training scenes by `python -m evadrive.train_highway` (README §16a; training seeds below the "
               "evaluation's)" if res["model"] == "highway" else
               f"{served}, backend `{res['backend']}`")
    version = res.get("previous_model_version")
    previous = (f"; the previous default model is `{res['previous_model']}`"
                + (f" version `{version}`" if version else "")
                + (f" ({res['previous_note']})" if res.get("previous_note") else "")
                + ", trained on the synthetic world only, served by a second server"
                if res.get("previous_model") else "")
    note = f" {res['note']}" if res.get("note") else ""    # how a report was assembled, when it was
    out = [f"""# Closed loop in highway-env (issue 18)

Generated by `{res.get('command', 'python -m evadrive.closed_loop')}` (README §16a).{note} The served
model is {trained}{previous}.
Every model step is one gRPC Plan to the real server binary on loopback through the Python client;
the other vehicles in its inputs are rolled out {_ROLLOUT[res.get('prediction', 'cv')]};
pure pursuit and {_tracker(res.get('tracker', 'preview-mean'))} follow each plan;
5 Hz policy steps (step period {res['step_period_ms']:.0f} ms), {res['sim_hz']} Hz simulation.
Seeds: `{res['eval_seed0']} + i` (episode i); the K and preset variations run the first episodes'
seeds, so every difference below is paired by seed. Machine: {res['machine']}{load}; the timings
are of that loaded machine. Episode counts are in the tables (the issue asks for 100 per scenario).

Columns: collision and off-road are the share of episodes; route completion is 1 for a reached
goal (merge's end line, an intersection exit), else the distance along the route over the
distance at the initial speed for the whole episode (capped at 1); speed and abs. jerk are
per-episode means (abs. jerk: the mean absolute longitudinal jerk, from the speeds at the
policy steps); Plan latency is the gRPC call
(request to trajectory), a miss is a trajectory later than the step period; encode is the
client's adapter + feature encoding; step is the whole policy step (adapter, plan, control, the
simulator's 3 frames).
"""]
    for scenario, eps in _in_order(eps_all):
        out.append(f"## {scenario}\n\n{table(eps, res['settings'])}\n\nPaired differences (mean [95% bootstrap CI over "
                   f"episodes]):\n\n{ci_table(comparisons(eps, res['settings']))}\n")
    out.append(verdict(eps_all, res["step_period_ms"]))
    out.append("![frames](closed_loop.png)\n\n`closed_loop.png`: one row per scenario (highway, merge, "
               f"roundabout, intersection), frames 1, 3 and 5 s into the episode of seed {res['eval_seed0']} "
               "(the served model, K = 2, balanced), the plan in red; an episode that ends sooner (a crash) "
               "has fewer frames.\n")
    path.write_text("\n".join(out))


def verdict(eps_all: dict, period_ms: float) -> str:
    """The issue's 'done when' figures, as measured (no target is claimed that was not met)."""
    lines = ["## Against the issue's targets\n",
             "As measured in this run; 'met' and 'missed' compare the means (the intervals are in the tables).\n"]
    for s, eps in _in_order(eps_all):
        if not {REFERENCE, "IDM/MOBIL", "constant velocity"} <= set(eps):
            continue
        m, idm, cv = row(eps[REFERENCE]), row(eps["IDM/MOBIL"]), row(eps["constant velocity"])
        ok_c = m["collision"] <= idm["collision"] + 0.02
        ok_cv = m["collision"] <= 0.5 * cv["collision"]
        ok_v = m["mean_speed"] >= 0.9 * idm["mean_speed"]
        lines.append(f"- **{s}**: collisions {100 * m['collision']:.0f}% vs IDM/MOBIL "
                     f"{100 * idm['collision']:.0f}% ({'met' if ok_c else 'missed'}: within 2 points), vs "
                     f"constant velocity {100 * cv['collision']:.0f}% ({'met' if ok_cv else 'missed'}: at most "
                     f"half); speed {m['mean_speed']:.1f} vs {idm['mean_speed']:.1f} m/s = "
                     f"{100 * m['mean_speed'] / max(idm['mean_speed'], 1e-9):.0f}% of IDM/MOBIL's "
                     f"({'met' if ok_v else 'missed'}: at least 90%); Plan p99 {m['plan_p99']:.1f} ms vs the "
                     f"{period_ms:.0f} ms period, {m['misses']} misses in {m['steps']} plans.")
        a, c = eps.get("model K = 2, aggressive"), eps.get("model K = 2, conservative")
        if a and c:
            d = diff(a, c)
            sp, co = d["mean_speed"], d["collision"]
            lines.append(f"  Presets ({d['n']} paired episodes): aggressive - conservative speed {sp[0]:+.2f} "
                         f"[{sp[1]:+.2f}, {sp[2]:+.2f}] m/s ({'faster' if sp[1] > 0 else 'not shown faster'}), "
                         f"collision {co[0]:+.2f} [{co[1]:+.2f}, {co[2]:+.2f}] (conservative "
                         f"{'collides less often' if co[1] > 0 else 'collides no more often on the mean, the interval includes 0' if co[0] >= 0 else 'collides more often'}).")
    return "\n".join(lines) + "\n"
