"""The highway model in one seeded command (issue 18; README §16a): highway-env training scenes
(evadrive/highway/data.py) generated and the demo model fine-tuned on them (stage 1); then DAgger's
aggregation step (stage 2: scenes of episodes the stage-1 model drives itself, labelled by the
expert, added to the training scenes, and a fine-tune on both) and the refinements' shape term
for one epoch (stage 3, as the demo model's, README §17).

    python -m evadrive.train_highway [--out models/highway]      # 82 min cold on 2 cores, the search included (stop 33)
    python -m evadrive.train_highway --from-v4 models/previous/highway-v4  # stages 4-7 only
    python -m evadrive.train_highway --recipe fast                # the short chain: 87 min, not served (§16a)

Stages 1-3 give v4 (constant-velocity inputs); stages 4-6 gave v5 and stage 7 v6, on the lane
roll-out's inputs (highway.adapter.lane_rollout, README §16a). Since v8 the chain branches after stage
4: stage 5's epoch (the shape term and the near-speed term, losses.near_speed_l1) gives the
served actor, stages 6-7 train the critic on from stage 4, and the served model is stage 5's
actor with stage 7's critic. Stage 7 is searched in the closed loop: its safety weight is
doubled or halved on tuning episodes (highway.select; --no-select trains it once). Runs
differed until stop 31, even on one machine, because highway-env's intersection env leaked
its IDM parameters into the other scenarios' episodes (highway.env._idm_shipped); the command
re-runs itself with every numeric library capped at AVX2 (evadrive.train.reproducible) so the CPU
does not decide either.
`highway_run.json` in --log-dir records the stage times, the libraries, the pins and the CPU.

Why a fine-tune of the demo model on highway-env scenes only, and not a model trained from
scratch on both worlds: the demo model already holds the synthetic world (its features, its
loop); starting from it, a few APO cycles on highway-env's states (faster roads, other lane
widths, simulated traffic) fit the 2-core budget, where a mixed run from scratch would not
(the demo recipe alone is 55 minutes). The served default stays the demo model (the open-loop
evaluation, the golden vectors and the service tests are about it); the closed loop serves this
folder with `--model`.
"""
from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import platform
import shutil
import tempfile
import time
from multiprocessing import get_context
from pathlib import Path

from evadrive.contract import export
from evadrive.highway import select as highway_select
from evadrive.train import reproducible
from evadrive.train import apo as train
from evadrive.train import data

ROOT = Path(__file__).resolve().parents[2]
RECIPE = ["--config", "highway", "--data", "highway", "--train", "6000", "--val", "200",
          "--steps", "150", "--batch", "32", "--threads", "1", "--workers", "2",
          "--epochs", "20", "--cycle", "5", "--lr", "1e-3", "--seed", "2", "--refit-vocabulary",
          "--refine-step", "0.5", "--refine-weight", "1.0"]
COMMON = ["--config", "highway", "--data", "highway", "--train", "6000", "--val", "200",
          "--steps", "150", "--batch", "32", "--threads", "1", "--workers", "2", "--lr", "5e-4",
          "--seed", "3", "--refine-step", "0.5", "--caution-floor", "0.25", "--dagger-scenes", "1500"]
STAGE2 = ["--epochs", "10", "--cycle", "5", "--refine-weight", "1.0"]
STAGE3 = ["--epochs", "10", "--stop-after", "1", "--refine-weight", "3.0", "--refine-smooth", "2.0"]
# v5: the inputs roll the others out along their lanes (highway.env.prediction() "lane"); the
# training scenes are made again with it, and DAgger's scenes are those v4 drives with it (its
# rear-end crashes: README §16a), 2 000 of them; then the shape term again for one epoch
LANE = ["--dagger-scenes", "2000"]
STAGE4 = LANE + ["--epochs", "6", "--cycle", "3", "--refine-weight", "1.0", "--seed", "4"]
STAGE5 = LANE + STAGE3 + ["--seed", "4"]
# v8: stage 5's epoch also matches the plans' first-second velocities to the expert's
# (losses.near_speed_l1): the closed loop's tracker follows those, and v7 braked by them
# everywhere (80% of IDM/MOBIL's highway speed); its critic changes nothing in that epoch
NEAR = ["--near-speed-weight", "8"]
# and a last critic cycle whose BCE weighs the rare NC and TTC failures 4x (`--safety-weight`)
SAFETY = LANE + ["--critic-only", "--epochs", "3"]
STAGE6 = SAFETY + ["--safety-weight", "4", "--seed", "5"]


def stage7(safety_weight: float = 4.0) -> list:
    """v6: one more such cycle whose TTC label also fails on a time headway under 1 s
    (--headway-ttc); the served v6 weighed the failures 4x, highway.select searches the weight."""
    return SAFETY + ["--safety-weight", f"{safety_weight:g}", "--headway-ttc", "--seed", "6"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "highway")
    ap.add_argument("--init", type=Path, default=ROOT / "previous" / "demo-v2", help="the model stage 1 fine-tunes")
    ap.add_argument("--log-dir", type=Path, default=ROOT / "train")
    ap.add_argument("--cache", type=Path, default=ROOT / ".cache", help="where the generated scenes are kept")
    ap.add_argument("--recipe", choices=("fast", "v6"), default="v6",
                    help="fast: the short chain (87 min before stop 29, highway collisions 20%%); v6: stages 1-7 (75 min cold; the served v6 is an earlier run, §16a)")
    ap.add_argument("--no-select", action="store_true",
                    help="v6 recipe: train the last stage once (safety weight 4, as the served v6) instead of searching "
                         "its safety weight in the closed loop (highway.select)")
    ap.add_argument("--tune-episodes", type=int, default=30,
                    help="tuning episodes per scenario (highway, merge) of each candidate and of IDM/MOBIL")
    ap.add_argument("--keep-stages", type=Path, help="copy every stage's model (and each candidate) into this folder")
    ap.add_argument("--max-candidates", type=int, default=2, help="last-stage candidates the search may train")
    ap.add_argument("--from-v4", type=Path,
                    help="v6 recipe: skip stages 1-3 and start stage 4 from this v4 model (models/previous/highway-v4)")
    a = ap.parse_args(argv)
    if a.recipe == "v6" and not a.no_select:
        from evadrive.evaluate.serving import server_binary
        server_binary()            # the search serves its candidates: fail now, not after the training
    t0 = time.time()
    seconds = []
    with tempfile.TemporaryDirectory() as tmp:
        def stage(args, init, dagger, out, log=None, curve=False):
            t = time.time()
            train.main(args + ["--init", str(init), "--out", str(out), "--cache", str(a.cache),
                               "--log-dir", tmp] + (["--dagger", str(dagger)] if dagger else []))
            seconds.append(round(time.time() - t, 1))
            if a.keep_stages:
                shutil.copytree(out, a.keep_stages / Path(out).name, dirs_exist_ok=True)
            if log:
                shutil.copy(Path(tmp) / "highway_log.csv", a.log_dir / log)
            if curve:
                shutil.copy(Path(tmp) / "highway_curve.png", a.log_dir / log.replace("_log.csv", "_curve.png"))
        selection = fast(stage, a, Path(tmp)) if a.recipe == "fast" else v6(stage, a, Path(tmp))
    total = time.time() - t0
    (a.log_dir / "highway_run.json").write_text(json.dumps(run_record(a.recipe, total, seconds, selection), indent=1) + "\n")
    print(f"train_highway ({a.recipe}): {total:.0f} s")


def run_record(recipe: str, total: float, seconds: list, selection: dict = None) -> dict:
    """What a rerun elsewhere needs to compare against: the chain is deterministic on one machine
    but not across machines (README §16a, Faster training), so the libraries and the CPU are kept."""
    def version(dist):
        try:
            return importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            return None
    from evadrive.highway.closed_loop import machine
    try:   # the SIMD kernels numpy and torch pick differ by these
        flags = next(line.split(":", 1)[1].split() for line in open("/proc/cpuinfo") if line.startswith("flags"))
    except (OSError, StopIteration):
        flags = []
    return {"recipe": recipe, "seconds": round(total, 1), "stage_seconds": seconds,
            "select_seconds": selection["seconds"] if selection else None, "pins": reproducible.pinned(), "machine": machine(),
            "cpu_count": os.cpu_count(), "simd": sorted(f for f in flags if f.startswith(("avx", "amx", "fma", "sse4"))),
            "python": platform.python_version(),
            "versions": {d: version(d) for d in ("torch", "numpy", "scipy", "highway-env", "gymnasium")}}


def fast(stage, a, tmp: Path):
    """The short chain: stage 1 as v3's, then on the lane roll-out's inputs stages 4, 5 and 7
    with the DAgger scenes the stage-1 model drives (v4's stages 2-3 and stage 6 left out)."""
    # the DAgger scenes' cache is named by the driving model's weights (data.cache_path)
    s1 = tmp / f"highway-fast1-{os.getpid()}"
    os.environ["EVADRIVE_HIGHWAY_PREDICTION"] = "cv"
    stage(RECIPE, a.init, None, s1, "highway_fast1_log.csv", curve=True)
    os.environ["EVADRIVE_HIGHWAY_PREDICTION"] = "lane"
    stage(COMMON + STAGE4, s1, s1, tmp / "fast2", "highway_fast2_log.csv")
    stage(COMMON + STAGE5, tmp / "fast2", s1, tmp / "fast3")
    stage(COMMON + stage7(), tmp / "fast3", s1, a.out, "highway_fast4_log.csv")


def scenes(cache: Path, prediction: str, workers: int, args: list):
    """The IDM/MOBIL-driven training and validation scenes (highway.data) of a stage run with
    `args`, on `prediction`'s inputs (highway.prediction), made into the cache as train.main would."""
    os.environ["EVADRIVE_HIGHWAY_PREDICTION"] = prediction
    for split, flag in (("train", "--train"), ("val", "--val")):
        n = int(args[args.index(flag) + 1])
        if not data.cache_path(split, n, cache, "highway").is_file():   # cached: the stage reads it
            data.dataset(split, n, workers, cache, "highway")


def prefetch_lane_scenes(cache: Path):
    """Stage 4's scenes (the lane roll-out's inputs) made in a second process while stages 1-3
    train: they need no model (IDM/MOBIL drives), and training runs on one thread, so the second
    core is otherwise idle then. Episodes are made in seed order with any number of workers, so
    the cache holds what stage 4 would have made itself. -> the process, to join before stage 4."""
    proc = get_context("spawn").Process(target=scenes, args=(cache, "lane", 1, COMMON), name="lane-scenes")
    proc.start()
    return proc


def v6(stage, a, tmp: Path):
    v4 = tmp / f"highway-v4-{os.getpid()}"
    if a.from_v4 is None:
        s1 = tmp / f"highway-stage1-{os.getpid()}"
        scenes(a.cache, "cv", 2, RECIPE)   # stage 1's scenes first, on both cores (v3 and v4 saw
        lane = prefetch_lane_scenes(a.cache)   # constant velocity), then stage 4's beside training
        try:
            stage(RECIPE, a.init, None, s1, "highway_log.csv", curve=True)
            stage(COMMON + STAGE2, s1, s1, tmp / "stage2", "highway_dagger_log.csv")
            stage(COMMON + STAGE3, tmp / "stage2", s1, v4)
        except BaseException:
            lane.terminate()       # it leaves no partial cache file: dataset writes by rename
            raise
        lane.join()
        if lane.exitcode != 0:
            raise SystemExit(f"train_highway: making stage 4's scenes failed (exit code {lane.exitcode})")
    else:
        shutil.copytree(a.from_v4, v4)
    os.environ["EVADRIVE_HIGHWAY_PREDICTION"] = "lane"
    stage(COMMON + STAGE4, v4, v4, tmp / "stage4", "highway_lane_log.csv")
    # v8 branches after stage 4: stage 5 (the shape and near-speed epoch, actor only) gives the
    # served actor, and the critic cycles 6-7 go on from stage 4's model, on its candidates; the
    # served model is stage 5's actor with stage 7's critic (merge). Why: with the critic cycles
    # on stage 5's model instead, 3-5 of 30 highway tuning episodes ended in a rear-end collision
    # at 102-108% of IDM/MOBIL's speed (safety weights 2-8, and with the DAgger scenes stage 5
    # drives); with stage 5 trained against the stage-7 critic, the actor slowed to 69% (§16a)
    stage(COMMON + STAGE5 + NEAR, tmp / "stage4", v4, tmp / "stage5")
    stage(COMMON + STAGE6, tmp / "stage4", v4, tmp / "stage6", "highway_safety_log.csv")

    def merge(critic_from: Path, out: Path) -> Path:
        shutil.copytree(critic_from, out, dirs_exist_ok=True)
        shutil.copy(tmp / "stage5" / export.ACTOR_FILE, out / export.ACTOR_FILE)
        return out

    if a.no_select:
        stage(COMMON + stage7(), tmp / "stage6", v4, tmp / "stage7", "highway_headway_log.csv")
        merge(tmp / "stage7", a.out)
        return
    # the last stage as a dial: its safety weight is searched in the closed loop on tuning seeds
    def candidate(w):
        log = "highway_headway_log.csv" if w == highway_select.START else f"highway_headway_w{w:g}_log.csv"
        stage(COMMON + stage7(w), tmp / "stage6", v4, tmp / f"stage7-w{w:g}", log)
        return merge(tmp / f"stage7-w{w:g}", tmp / f"served-w{w:g}")
    best, record = highway_select.search(candidate, a.tune_episodes, a.log_dir, a.max_candidates)
    highway_select.write(record, a.log_dir / "highway_selection.json")
    shutil.copytree(best, a.out, dirs_exist_ok=True)
    print(f"served: {record['chosen']} ({a.out})")
    return record


if __name__ == "__main__":
    reproducible.ensure("evadrive.train_highway")       # before anything heavy runs: re-exec pinned
    main()
