"""Closed-loop driving in highway-env through the running gRPC server (issue 18; README §16a).

    python -m evadrive.closed_loop [--episodes 20] [--variation-episodes 8] [--out models/eval]
                                   [--addr HOST:PORT] [--scenarios highway,merge,roundabout,intersection]

At each 5 Hz policy step the env's state goes through the adapter (`highway.adapter.Adapter`) and the
feature encoder, one Plan goes over gRPC to the server (the real binary, through the Python
client; started here on loopback with its embedded default model unless `--addr` names a running
one), and a tracking controller (pure pursuit for steering, a PI speed controller that reaches the
plan's speed 0.6 s ahead in 0.6 s) turns the returned trajectory into highway-env's continuous action
(acceleration, steering). A trajectory that arrives later than the step period (200 ms) after its
Plan request is a deadline miss: it is counted and dropped, and the car keeps following its
previous plan. The client's own encoding time is reported beside it (in a car it is the
perception stack's, not the service's).

Drivers: the served model (K, preset; `--model`, by default the highway model, models/highway,
trained on highway-env scenes by `python -m evadrive.train_highway`); the previous default model
(the binary's embedded demo model, trained on the synthetic world only, on a second server);
highway-env's own IDM/MOBIL ego (the ego is replaced by an
`IDMVehicle` with the scenario's destination; it drives itself); constant velocity (the current
speed along the route, through the same controller).

Metrics per episode (`run_episode`): collision (the ego crashed), off-road (the ego's centre left
its closest lane at some step, highway-env's `on_road`), route completion (1 if the scenario's
goal was reached, merge's end line or an intersection exit, else the distance travelled along the
route over the distance at the ego's initial speed for the whole episode, capped at 1), mean
speed, mean absolute longitudinal jerk (from the speeds at the policy steps), Plan latency and
deadline misses. Evaluation seeds are `EVAL_SEED0 + i`; the training episodes' seeds are below
it (highway.data.SEED0: train from 0, validation from 1 000 000).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from evadrive.highway import env as highway
from evadrive.highway.report import METRICS

from evadrive.highway.episode import EVAL_SEED0, PERIOD, Tracker, picture, run_episode

# --- the evaluation ---------------------------------------------------------------------------

PREVIOUS = "previous default (demo) K = 2"
MAIN = {"model K = 2, balanced": ("model", 2, "balanced"), PREVIOUS: ("demo", 2, "balanced"),
        "IDM/MOBIL": ("idm", 2, "balanced"), "constant velocity": ("cv", 2, "balanced")}
VARIATIONS = {f"model K = {k}, balanced": ("model", k, "balanced") for k in (1, 3, 4)}
VARIATIONS.update({f"model K = 2, {p}": ("model", 2, p) for p in ("conservative", "aggressive")})


def _run_setting(job) -> tuple:
    """One (scenario, setting) over its seeds (`seed0` + i: EVAL_SEED0, or highway.select's
    tuning seeds), in a worker process with its own env and channel."""
    scenario, name, n, addrs, seed0 = job
    from evadrive_client import Planner
    driver, k, preset = {**MAIN, **VARIATIONS}[name]
    planner = Planner(addrs[driver], timeout=30.0) if driver in addrs else None
    env, eps, t0 = highway.make_env(scenario), [], time.time()
    for i in range(n):
        e = run_episode(scenario, seed0 + i, driver, planner=planner, k=k, preset=preset, env=env)
        for key in ("plan_ms", "encode_ms"):          # 0.1 ms is plenty, and keeps the JSON small
            e[key] = [round(x, 1) for x in e[key]]
        eps.append(e)
    env.close()
    return scenario, name, eps, time.time() - t0


def evaluate(addr: str, scenarios, n_main: int, n_var: int, out_json: Path, log=print,
             previous_addr: str = None, n_previous: int = None, jobs: int = 1, only=None,
             resume: bool = False) -> dict:
    """Every (scenario, setting) over seeded episodes, `jobs` settings at a time (worker
    processes); the JSON is rewritten after each setting, so an interrupted run keeps what it
    finished, and `resume` keeps what a previous JSON holds with as many episodes of the settings
    that do not depend on the model (the baselines, the previous default: they may run first,
    beside training). The previous
    default model's episodes (`n_previous`, default n_main) run where `previous_addr` serves it;
    variations use the first n_var seeds; `only` names the settings to run (default: all)."""
    from multiprocessing import get_context

    from evadrive_client import Planner
    addrs = {"model": addr, **({"demo": previous_addr} if previous_addr else {})}
    info = Planner(addr, timeout=30.0).info()
    prev = Planner(previous_addr, timeout=30.0).info() if previous_addr else None
    res = {"model": info.name, "model_version": info.model_version, "backend": info.backend,
           "eval_seed0": EVAL_SEED0, "prediction": highway.prediction(),
           "tracker": Tracker.VERSION,
           "previous_model": prev.name if prev else None,
           "previous_model_version": prev.model_version if prev else None,
           "step_period_ms": 1e3 * PERIOD, "policy_hz": highway.POLICY_HZ, "sim_hz": highway.SIM_HZ,
           "machine": machine(), "jobs": jobs,
           "settings": {"main": list(MAIN), "variations": list(VARIATIONS), "previous": PREVIOUS}, "load_avg": [os.getloadavg()[0], None], "episodes": {}}
    count = {"model": n_main, "idm": n_main, "cv": n_main, "demo": n_main if n_previous is None else n_previous}
    settings = [(s, name, count[MAIN[name][0]], addrs, EVAL_SEED0) for s in scenarios for name in MAIN
                if MAIN[name][0] in addrs or MAIN[name][0] in ("idm", "cv")]
    settings += [(s, name, n_var, addrs, EVAL_SEED0) for s in scenarios for name in VARIATIONS if n_var > 0]
    settings = [j for j in settings if j[2] > 0 and (only is None or j[1] in only)]
    if resume and out_json.is_file():
        old = json.loads(out_json.read_text())
        keep = resumable(old, res)
        for scenario, names in old.get("episodes", {}).items():
            for name, eps in names.items():
                if old.get("eval_seed0") == EVAL_SEED0 and name in keep:
                    res["episodes"].setdefault(scenario, {})[name] = eps
        have = {(s, name): len(eps) for s, names in res["episodes"].items() for name, eps in names.items()}
        settings = [j for j in settings if have.get((j[0], j[1])) != j[2]]
    with get_context("spawn").Pool(jobs) as pool:
        for scenario, name, eps, secs in pool.imap_unordered(_run_setting, settings):
            res["episodes"].setdefault(scenario, {})[name] = eps
            log(f"{scenario:12s} {name:32s} {len(eps):3d} episodes in {secs:6.1f} s: "
                + " ".join(f"{m}={np.mean([e[m] for e in eps]):.3f}" for m in METRICS), flush=True)
            res["load_avg"][1] = os.getloadavg()[0]
            out_json.write_text(json.dumps(res))
    return res


def settings_named(arg: str) -> list:
    """`--only`'s comma-separated setting names; the names hold commas themselves ("model K = 2,
    balanced"), so the list is read by matching the known names, and anything left is an error."""
    known = [*MAIN, *VARIATIONS]
    names = [n for n in known if n in arg]
    rest = arg
    for n in names:
        rest = rest.replace(n, "")
    if rest.replace(",", "").strip():
        raise SystemExit(f"--only: unknown setting in {arg!r}; known: {', '.join(map(repr, known))}")
    return names


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        cpu = next(l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{cpu}, {os.cpu_count()} cores, {platform.system()} (shared with other jobs)"


def resumable(old: dict, res: dict) -> set:
    """The main settings whose episodes an earlier run (`old`, its closed_loop.json) may lend this
    one (`res`): those that do not depend on --model, i.e. the baselines (constant velocity only
    through the same tracking controller, `Tracker.VERSION`; runs before it was recorded:
    "preview-mean"), and the previous default when the same weights served it (every demo model
    is named "demo": its version tells) on the same inputs (the others' roll-out,
    highway.prediction; runs before it was recorded: "cv") through the same tracker."""
    same_tracker = old.get("tracker", "preview-mean") == res.get("tracker", "preview-mean")
    same_previous = res["previous_model"] is not None and all(
        old.get(k) == res[k] for k in ("previous_model", "previous_model_version")) and \
        old.get("prediction", "cv") == res.get("prediction", "cv")
    return {n for n, (driver, _, _) in MAIN.items()
            if driver == "idm" or (same_tracker and (driver == "cv" or (driver == "demo" and same_previous)))}


def main(argv=None):
    from evadrive.evaluate.serving import ROOT, Server
    from evadrive.highway import report
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=20, help="per scenario, model K = 2 and the baselines")
    ap.add_argument("--variation-episodes", type=int, default=8, help="per scenario, K = 1, 3, 4 and the presets")
    ap.add_argument("--previous-episodes", type=int, help="per scenario, the previous default model (default: --episodes)")
    ap.add_argument("--jobs", type=int, default=1, help="settings run at once (worker processes)")
    ap.add_argument("--only", help="comma-separated settings to run (e.g. 'IDM/MOBIL,constant velocity')")
    ap.add_argument("--resume", action="store_true",
                    help="keep an earlier closed_loop.json's episodes of the settings that do not depend on --model "
                         "(IDM/MOBIL, constant velocity, and the previous default if the same one serves)")
    ap.add_argument("--scenarios", default=",".join(highway.SCENARIOS))
    ap.add_argument("--model", default=str(ROOT / "models" / "highway"),
                    help="the model folder to serve ('default': the binary's embedded model)")
    ap.add_argument("--addr", help="a running server of the model (default: start the binary here on --model)")
    ap.add_argument("--no-previous", action="store_true", help="skip the previous default model's episodes")
    ap.add_argument("--out", type=Path, default=ROOT / "models" / "eval")
    ap.add_argument("--report-only", action="store_true", help="rewrite the report from closed_loop.json")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    out_json = args.out / "closed_loop.json"
    command = "python -m evadrive.closed_loop " + " ".join(argv if argv is not None else sys.argv[1:])
    servers = []
    if not args.report_only:
        addr, previous = args.addr, None
        try:
            if addr is None:
                model = None if args.model == "default" else Path(args.model)
                servers.append(Server(model, args.out / "closed_loop_server.log"))
                addr = servers[-1].addr
            if not args.no_previous:             # the embedded default: the previous default model
                servers.append(Server(None, args.out / "closed_loop_previous.log"))
                previous = servers[-1].addr
            for s in servers:
                s.wait_serving()
            res = evaluate(addr, args.scenarios.split(","), args.episodes, args.variation_episodes, out_json,
                           previous_addr=previous, n_previous=args.previous_episodes, jobs=args.jobs,
                           only=settings_named(args.only) if args.only else None, resume=args.resume)
            res["command"] = command
            out_json.write_text(json.dumps(res))
            picture(addr, args.out / "closed_loop.png")
        finally:
            for s in servers:
                s.close()
            for log in ("closed_loop_server.log", "closed_loop_previous.log"):
                (args.out / log).unlink(missing_ok=True)
    report.write(json.loads(out_json.read_text()), args.out / "CLOSED_LOOP.md")


if __name__ == "__main__":
    main()
