"""The highway-env adapter (README §16a): frames, the contract's shapes, and a raster that puts
the road where the simulator has it. Skipped where highway-env is not installed."""
import json
import os
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("highway_env")

from evadrive.highway import closed_loop  # noqa: E402
from evadrive.world import features
from evadrive.highway import adapter, episode
from evadrive.highway import env as highway
from evadrive.train import reproducible
from evadrive.world.world import TIME_GRID


def test_frame_round_trip_and_mirror():
    fr = highway.Frame(10.0, 4.0, 0.3)
    pts = np.array([[12.0, 5.0, 0.1], [-3.0, 8.0, -2.0]])
    back = fr.to_world(fr.poses(pts))
    assert np.allclose(back[:, :2], pts[:, :2])
    assert np.allclose(np.angle(np.exp(1j * (back[:, 2] - pts[:, 2]))), 0.0)
    # highway-env's +y is the driver's right: a point there is at negative ego-frame y
    assert highway.Frame(0.0, 0.0, 0.0).points(np.array([0.0, 3.0]))[1] == pytest.approx(-3.0)


@pytest.mark.parametrize("name", list(highway.SCENARIOS))
def test_scene_shapes(name):
    env = highway.make_env(name)
    env.reset(seed=closed_loop.EVAL_SEED0)
    ad = adapter.Adapter(env, name)
    ad.reset()
    f = features.encode(ad.scene())
    assert f["ego_status"].shape == (8,) and f["history"].shape == (4, 3) and f["image_features"].shape == (32, 32)
    assert all(v.dtype == np.float32 and np.isfinite(v).all() for v in f.values())
    assert f["ego_status"][:4].sum() == 1.0 and np.allclose(f["history"][-1], 0.0)
    assert 0.0 <= f["image_features"].min() and f["image_features"].max() <= 1.0


@pytest.mark.parametrize("name", list(highway.SCENARIOS))
def test_skipping_the_observation_changes_nothing_in_the_simulation(name, monkeypatch):
    """make_env's envs do not build highway-env's observation (highway._Unobserved); with it
    built as highway-env would, 12 steps of the same seed and actions leave every vehicle
    where it is without it."""
    def run():
        env = highway.make_env(name)
        obs, _ = env.reset(seed=closed_loop.EVAL_SEED0 + 3)
        seen = [obs]
        for k in range(12):
            seen.append(env.step(np.array([0.3 * np.sin(k), 0.1 * np.cos(k)], np.float32))[0])
        road = env.unwrapped.road
        return seen, [(v.position.tolist(), v.heading, v.speed, v.crashed) for v in road.vehicles]
    seen, state = run()
    assert all(o is None for o in seen)
    monkeypatch.setattr(highway._Unobserved, "observe", lambda self: self.inner.observe())
    seen_obs, state_obs = run()
    assert all(isinstance(o, np.ndarray) for o in seen_obs)
    assert state == state_obs and len(state) > 1


def test_highway_raster_puts_the_road_where_the_simulator_has_it():
    env = highway.make_env("highway")
    env.reset(seed=closed_loop.EVAL_SEED0)
    lane = env.unwrapped.vehicle.lane_index[2]    # 0 is the leftmost of the 4 lanes (4 m wide)
    ad = adapter.Adapter(env, "highway")
    ad.reset()
    raster = features.bev(ad.scene())            # [C, x, y], y from the right (-16 m) to the left
    drivable = raster[0].mean(0)
    ys = np.arange(-16, 16, features.RES) + features.RES / 2
    left, right = 4.0 * lane + 2.0 + 0.5, -(4.0 * (3 - lane) + 2.0 + 0.5)   # road edges + shoulder
    assert drivable[(ys > right + 0.5) & (ys < left - 0.5)].min() == 1.0
    assert drivable[(ys < right - 0.5) | (ys > left + 0.5)].max() == 0.0
    # the route channel covers the ego's own lane ahead
    assert raster[1][40:, np.abs(ys) < 1].mean() > 0.9


def _world(scene, poses):
    x, y, h = scene.ego_world
    return highway.Frame(x, y, h).to_world(poses)


def test_training_scenes_carry_the_simulators_own_future():
    """highway.data: an agent's recorded future 1 s after one scene is where the next scene (1 s
    later, same episode) finds some agent now, to float precision; and the futures are not
    constant-velocity lines (some agents accelerate or turn: second differences are not 0)."""
    from evadrive.highway import data as highway_data
    from evadrive.world import scorer
    scenes = highway_data.episode("train", 0)            # a highway episode, IDM/MOBIL ego
    assert len(scenes) >= 10 and highway_data.EVERY == 5 and highway.POLICY_HZ == 5
    i1 = int(np.searchsorted(TIME_GRID, 1.0))
    matched, moved, total = 0, 0, 0
    for a, b in zip(scenes[:-1], scenes[1:]):
        fut = _world(a, a.agents[:, i1])                  # [A, 3] at +1 s, highway-env frame
        now = _world(b, b.agents[:, 0])
        d = np.linalg.norm(fut[:, None, :2] - now[None, :, :2], axis=-1).min(1)
        matched += int((d < 1e-6).sum())
        total += len(d)
        moved += int((np.abs(np.diff(a.agents[..., :2], 2, axis=1)).max((1, 2)) > 1e-3).sum())
    # agents that leave the 90 m view in that second have no match
    assert total > 2 * len(scenes) and matched >= 0.8 * total and moved > 0, (matched, total, moved)
    for sc in scenes:
        assert sc.expert.shape == (8, 3) and sc.progress_bound > 0
        s = scorer.score(sc, sc.expert)
        assert s["DAC"] == 1.0 and s["NC"] == 1.0, s
        off = sc.expert.copy()
        off[:, 1] += 25.0                                 # 25 m to the left: off the 4-lane road
        assert scorer.score(sc, off)["DAC"] == 0.0


def test_fine_training_scenes_extend_the_coarse_inputs(tmp_path):
    """highway.data.fine_worlds (train_critic --data highway): the first n scenes of the split's
    episodes in order, their inputs the fine layer encoded while the episode ran, whose first
    32 features per token are exactly the coarse inputs of the same scenes (features.for_model)."""
    from evadrive.highway import data as highway_data
    from evadrive.world import features
    items = highway_data.fine_worlds("train", 12, 1, tmp_path)
    coarse = highway_data.episode("train", 0)
    assert len(items) == 12 and len(coarse) >= 12
    for (sc, f), c in zip(items, coarse):
        assert f["image_features"].shape == (features.N_TOKENS, features.D_FINE)
        assert np.array_equal(features.for_model(f["image_features"], features.D_FEATURE), c.inputs["image_features"])
        assert np.array_equal(sc.expert, c.expert)
    assert highway_data.fine_worlds("train", 12, 1, tmp_path)[3][0].expert.tolist() == items[3][0].expert.tolist()


def test_dagger_scenes_are_the_models_own_states():
    """highway.data with a model (DAgger): the model drives, so the ego's states are not the
    IDM/MOBIL ego's of the same seed; each scene still carries the expert's label and the inputs
    inference would see, and the model's own plan from the first scene is what drove it."""
    from evadrive.highway import data as highway_data
    from evadrive.world import scorer
    from conftest import MODELS
    j = 1                                                 # a merge episode, seed 2 000 001
    own = highway_data.episode("dagger", j, str(MODELS / "highway"))
    assert len(own) >= 5
    ego_speed = [sc.ego_speed for sc in own]
    idm = highway_data.episode("dagger", j)               # the same seed, IDM/MOBIL driving
    assert len(idm) >= 5
    assert max(abs(a.ego_speed - b.ego_speed) for a, b in zip(own[1:], idm[1:])) > 0.1, ego_speed
    assert abs(own[0].ego_speed - idm[0].ego_speed) < 1e-9   # both start from the env's reset
    for sc in own:
        assert sc.expert.shape == (8, 3) and sc.inputs["image_features"].ndim == 2
        assert scorer.score(sc, sc.expert)["PDMS"] >= 0.0


def _plan(speeds):
    """Ego-frame poses at 0, 0.5, .., 4 s straight ahead with these speeds per half second."""
    x = np.concatenate([[0.0], np.cumsum(np.asarray(speeds) * 0.5)])
    return np.stack([x, 0 * x, 0 * x], -1)


def test_tracker_follows_the_plans_speed_previewed():
    fr = highway.Frame(0.0, 0.0, 0.0)
    tr = episode.Tracker()
    tr.set_plan(fr.to_world(_plan([20.0] * 8)), 0.0)
    assert tr.action(fr, 10.0, 0.0)[0] > 0.5                  # too slow: accelerate
    tr = episode.Tracker()
    tr.set_plan(fr.to_world(_plan([10.0] * 8)), 0.0)
    assert tr.action(fr, 20.0, 0.0)[0] < -0.5                 # too fast: brake
    # a plan that starts above the current speed but slows down within its first second:
    # the preview brakes (following the first half second alone would accelerate, and again
    # at the next plan: the closed loop's runaway)
    tr = episode.Tracker()
    tr.set_plan(fr.to_world(_plan([31.0, 24.0] + [20.0] * 6)), 0.0)
    assert tr.action(fr, 30.0, 0.0)[0] < 0.0
    # a plan that brakes at 4 m/s^2 from the current speed is executed at that rate, not at half
    # of it (the previous reference, the mean speed over the next second, rear-ended slower leads)
    tr = episode.Tracker()
    tr.set_plan(fr.to_world(_plan([29.0 - 2.0 * i for i in range(8)])), 0.0)
    assert abs(tr.action(fr, 30.0, 0.0)[0] * episode.A_MAX + 4.0) < 0.2
    tr.set_plan(fr.to_world(_plan([20.0] * 8)), 0.0)
    assert abs(tr.action(fr, 20.0, 0.0)[1]) < 1e-9            # straight plan: no steering


def test_report_is_written_from_the_json_alone(tmp_path):
    """highway.report needs only closed_loop.json: settings, seeds and step period are in it;
    a paired difference of identical episodes is exactly zero."""
    from evadrive.highway import report

    def ep(seed, speed, crash, plan=True):
        return {"seed": seed, "collision": crash, "offroad": 0.0, "route_completion": 0.5, "mean_speed": speed,
                "mean_abs_jerk": 1.0, "steps": 10, "misses": 0, "plan_ms": [5.0, 7.0] if plan else [],
                "encode_ms": [1.0] if plan else [], "step_ms": 50.0, "episode_s": 1.0}
    model = [ep(s, 20.0, 0.0) for s in range(4)]
    eps = {"model K = 2, balanced": model, "IDM/MOBIL": [ep(s, 20.0, 0.0, False) for s in range(4)],
           "constant velocity": [ep(s, 25.0, float(s % 2), False) for s in range(4)]}
    res = {"model": "highway", "model_version": "sha256-0123456789abcdef", "backend": "cpu-faer", "eval_seed0": closed_loop.EVAL_SEED0,
           "step_period_ms": 200.0, "sim_hz": 15, "machine": "test", "episodes": {"highway": eps},
           "settings": {"main": list(closed_loop.MAIN), "variations": list(closed_loop.VARIATIONS),
                        "previous": closed_loop.PREVIOUS}}
    report.write(res, tmp_path / "CLOSED_LOOP.md")
    text = (tmp_path / "CLOSED_LOOP.md").read_text()
    assert "| model K = 2, balanced - IDM/MOBIL | 4 | +0.000 [+0.000, +0.000]" in text
    assert "collisions 0% vs IDM/MOBIL 0% (met" in text and "constant velocity 50% (met" in text
    assert "served\nmodel is `highway` version `sha256-0123456789abcdef`, backend" in text   # which weights


def test_resume_keeps_the_previous_default_only_for_the_same_weights():
    # Every demo model is named "demo"; only its version tells v2's episodes from v3's.
    prev = [n for n, (driver, _, _) in closed_loop.MAIN.items() if driver == "demo"]
    base = [n for n, (driver, _, _) in closed_loop.MAIN.items() if driver in ("idm", "cv")]
    assert prev and base
    old = {"previous_model": "demo", "previous_model_version": "sha256-aaaa"}
    same = dict(old)
    other = {"previous_model": "demo", "previous_model_version": "sha256-bbbb"}
    unversioned = {"previous_model": "demo"}
    assert closed_loop.resumable(old, same) == set(base) | set(prev)
    assert closed_loop.resumable(old, other) == set(base)
    assert closed_loop.resumable(unversioned, other) == set(base)
    assert closed_loop.resumable(old, {"previous_model": None, "previous_model_version": None}) == set(base)
    # the same weights on other inputs (the others' roll-out) drive differently
    assert closed_loop.resumable(old, {**same, "prediction": "lane"}) == set(base)
    assert closed_loop.resumable({**old, "prediction": "lane"}, {**same, "prediction": "lane"}) == set(base) | set(prev)
    # another tracking controller drives constant velocity and the previous default differently;
    # IDM/MOBIL drives itself
    idm = [n for n, (driver, _, _) in closed_loop.MAIN.items() if driver == "idm"]
    now = {**same, "tracker": closed_loop.Tracker.VERSION}
    assert closed_loop.resumable(old, now) == set(idm)
    assert closed_loop.resumable({**old, "tracker": closed_loop.Tracker.VERSION}, now) == set(base) | set(prev)


def _straight_env():
    env = highway.make_env("highway")
    env.reset(seed=closed_loop.EVAL_SEED0)
    return env.unwrapped.road.network, env.unwrapped.road.network.get_lane(("0", "1", 1))


def test_lane_rollout_keeps_a_lane_follower_on_its_constant_velocity_line():
    net, lane = _straight_env()
    p, h, v = lane.position(100.0, 0.0), lane.heading_at(100.0), 22.0
    out = adapter.lane_rollout(net, p, h, v, TIME_GRID)
    cv = p[None] + TIME_GRID[:, None] * v * np.array([np.cos(h), np.sin(h)])
    assert np.allclose(out[:, :2], cv, atol=1e-6) and np.allclose(out[:, 2], h)


def test_lane_rollout_brings_an_aborted_lane_change_back_into_its_lane():
    """A car 1.5 m off its lane's centre steering back (MOBIL's abort) stays in that lane; a
    constant-velocity roll-out carries it across the lane's far edge within 2 s."""
    net, lane = _straight_env()
    back = 0.1                                             # rad towards the lane's centre
    p, h, v = lane.position(100.0, -1.5), lane.heading_at(100.0) + back, 18.0
    out = adapter.lane_rollout(net, p, h, v, TIME_GRID)
    assert np.allclose(out[0], [p[0], p[1], h])
    lat = np.array([lane.local_coordinates(q)[1] for q in out[:, :2]])
    assert np.all(np.abs(lat[1:]) < 1.5) and abs(lat[-1]) < 0.05 and np.all(np.diff(lat) > 0)
    i2 = int(np.argmin(np.abs(TIME_GRID - 2.0)))
    cv_lat = -1.5 + v * np.sin(back) * TIME_GRID[i2]
    assert cv_lat > lane.width_at(0.0) / 2


def test_lane_rollout_takes_the_lane_a_car_heads_for_and_follows_the_ring():
    net, lane = _straight_env()
    # heading firmly into the next lane: predicted there (a lane change it has begun)
    p, h = lane.position(100.0, 1.0), lane.heading_at(100.0) + 0.25
    out = adapter.lane_rollout(net, p, h, 20.0, TIME_GRID)
    side = net.get_lane(("0", "1", 2))
    assert abs(side.local_coordinates(out[-1, :2])[1]) < 0.1
    # on the roundabout's ring the roll-out stays on some lane of the ring (constant velocity
    # leaves the circle tangentially)
    env = highway.make_env("roundabout")
    env.reset(seed=closed_loop.EVAL_SEED0)
    net = env.unwrapped.road.network
    ring = net.get_lane(("se", "ex", 0))
    q = ring.position(5.0, 0.0)
    out = adapter.lane_rollout(net, q, ring.heading_at(5.0), 8.0, TIME_GRID)
    dist = [min(net.get_lane(net.get_closest_lane_index(x)).distance(x), 9.9) for x in out[:, :2]]
    assert max(dist) < 0.6


def test_only_reads_setting_names_that_hold_commas():
    assert closed_loop.settings_named("model K = 2, balanced") == ["model K = 2, balanced"]
    assert closed_loop.settings_named("IDM/MOBIL,constant velocity") == ["IDM/MOBIL", "constant velocity"]
    with pytest.raises(SystemExit):
        closed_loop.settings_named("model K = 2, balanced,model K = 9")


@pytest.mark.parametrize("recipe,n_stages,select", [("fast", 4, False), ("v6", 7, False), ("v6", 9, True)])
def test_train_highway_chains_its_stages(monkeypatch, tmp_path, recipe, n_stages, select):
    """Each stage fine-tunes the one before it; the DAgger scenes are driven by the first
    stage's model (v6: by v4); every stage reads the same scene cache; the logs land in --log-dir.
    v6 recipe (v8's branch): stages 6-7 go on from stage 4, and --out is stage 5's actor with
    the last stage's critic. With the selection, the last stage runs once per safety weight from
    the same stage-6 model, and --out holds the critic of the candidate highway.select chose."""
    from evadrive.highway import select as highway_select
    from evadrive.train import apo as train
    from evadrive.train import data
    from evadrive.train import highway_chain as train_highway

    calls, tuned = [], []

    def fake_search(train_candidate, n, log_dir, max_candidates, log=print):
        folders = [train_candidate(w) for w in (4.0, 2.0, 8.0)[:max_candidates]]
        tuned.append((folders, n))
        return folders[1], {"chosen": "safety weight 2", "seconds": 1.5}

    monkeypatch.setattr(highway_select, "search", fake_search)
    monkeypatch.setenv("EVADRIVE_SERVER_BIN", __file__)        # the search's server is checked up front

    def fake_main(argv):
        calls.append((argv, os.environ.get("EVADRIVE_HIGHWAY_PREDICTION")))
        out = Path(argv[argv.index("--out") + 1])
        out.mkdir(parents=True)
        tmp = Path(argv[argv.index("--log-dir") + 1])
        (tmp / "highway_log.csv").write_text(f"{len(calls)}\n")
        (tmp / "highway_curve.png").write_bytes(b"png")
        (out / "manifest.json").write_text(json.dumps({"stage": len(calls)}))
        for f in ("actor.safetensors", "critic.safetensors"):
            (out / f).write_bytes(f"{f[0]}{len(calls)}".encode())

    monkeypatch.setattr(train, "main", fake_main)
    made, lane = [], []       # v6: stage 1's scenes made up front, stage 4's beside stages 1-3

    def fake_dataset(split, n, workers, cache, data="world", model=None):
        made.append((split, n, workers, cache, data, model, os.environ.get("EVADRIVE_HIGHWAY_PREDICTION")))

    class Prefetch:
        exitcode = 0

        def join(self):
            lane.append(("joined", len(calls)))

    monkeypatch.setattr(data, "dataset", fake_dataset)
    monkeypatch.setattr(train_highway, "prefetch_lane_scenes", lambda cache: lane.append((cache, len(calls))) or Prefetch())
    monkeypatch.delenv("EVADRIVE_HIGHWAY_PREDICTION", raising=False)
    logs, out = tmp_path / "logs", tmp_path / "out"
    logs.mkdir()
    train_highway.main(["--recipe", recipe, "--out", str(out), "--cache", str(tmp_path / "c"),
                        "--log-dir", str(logs), "--init", "demo-init"]
                       + (["--no-select"] if recipe == "v6" and not select else []) + ["--tune-episodes", "7", "--max-candidates", "3", "--keep-stages", str(tmp_path / "kept")])
    assert len(calls) == n_stages
    assert sorted(f.name for f in (tmp_path / "kept").iterdir()) == sorted(Path(c[c.index("--out") + 1]).name for c, _ in calls)
    value = lambda argv, flag: argv[argv.index(flag) + 1]  # noqa: E731
    assert all(c.count("--safety-weight") <= 1 for c, _ in calls)
    assert value(calls[0][0], "--init") == "demo-init"
    chain = calls[:7] if select else calls
    # v8: stages 6-7 go on from stage 4 (the 4th call), stage 5 is a branch (module doc)
    parent = [i - 1 for i in range(len(chain))] if recipe == "fast" else [-1, 0, 1, 2, 3, 3, 5][:len(chain)]
    for i in range(1, len(chain)):
        assert value(chain[i][0], "--init") == value(chain[parent[i]][0], "--out")

    def served(critic: bytes) -> bool:      # stage 5's actor (the 5th call) with this critic
        return (out / "actor.safetensors").read_bytes() == b"a5" and (out / "critic.safetensors").read_bytes() == critic
    if select:
        stage6 = value(calls[5][0], "--out")
        last = calls[6:]
        assert [value(c, "--safety-weight") for c, _ in last] == ["4", "2", "8"]
        assert all(value(c, "--init") == stage6 and c[len(c) - c[::-1].index("--seed")] == "6" and "--headway-ttc" in c
                   for c, _ in last)   # the last --seed wins (COMMON names one too)
        [(folders, n)] = tuned
        assert n == 7 and [p.name for p in folders] == [f"served-w{w}" for w in (4, 2, 8)]   # merged
        assert json.loads((out / "manifest.json").read_text()) == {"stage": 8}     # weight 2's
        assert served(b"c8")                    # stage 5's actor with weight 2's critic
        assert "--near-speed-weight" in calls[4][0] and "--critic-only" not in calls[4][0]
        assert json.loads((logs / "highway_selection.json").read_text())["chosen"] == "safety weight 2"
        assert json.loads((logs / "highway_run.json").read_text())["select_seconds"] == 1.5
        assert (logs / "highway_headway_w2_log.csv").read_text() == "8\n"
        assert (logs / "highway_headway_w8_log.csv").read_text() == "9\n"
        calls = calls[:7]
    else:
        assert not tuned
        assert value(calls[-1][0], "--out") == str(out) if recipe == "fast" else served(b"c7")
    assert all(value(c, "--cache") == str(tmp_path / "c") for c, _ in calls)
    assert all(value(c, "--log-dir") != str(logs) for c, _ in calls)   # a stage's log is copied
    last = calls[-1][0]
    assert "--headway-ttc" in last and "--critic-only" in last and value(last, "--safety-weight") == "4"
    run = json.loads((logs / "highway_run.json").read_text())
    assert run["recipe"] == recipe and len(run["stage_seconds"]) == n_stages
    assert run["seconds"] >= sum(run["stage_seconds"]) - 0.1 * n_stages
    assert run["versions"]["torch"] and run["versions"]["numpy"] and run["cpu_count"] >= 1
    assert set(run["pins"]) == set(reproducible.PINS)
    if recipe == "fast":
        driver = value(calls[0][0], "--out")
        assert all(value(c, "--dagger") == driver for c, _ in calls[1:])
        assert "--dagger" not in calls[0][0]
        assert [p for _, p in calls] == ["cv"] + ["lane"] * 3
        assert value(calls[0][0], "--epochs") == "20" and value(calls[1][0], "--caution-floor") == "0.25"
        assert sorted(f.name for f in logs.iterdir()) == [
            "highway_fast1_curve.png", "highway_fast1_log.csv", "highway_fast2_log.csv",
            "highway_fast4_log.csv", "highway_run.json"]
    else:
        assert [p for _, p in calls] == ["cv"] * 3 + ["lane"] * 4
        v4 = value(calls[2][0], "--out")
        assert all(value(c, "--dagger") == v4 for c, _ in calls[3:])
        cache = tmp_path / "c"
        assert made == [("train", 6000, 2, cache, "highway", None, "cv"), ("val", 200, 2, cache, "highway", None, "cv")]
        assert lane == [(cache, 0), ("joined", 3)]          # started before stage 1, joined before stage 4
        assert (logs / "highway_log.csv").read_text() == "1\n"
        assert (logs / "highway_headway_log.csv").read_text() == "7\n"


def test_stage_4s_scenes_made_ahead_are_those_stage_4_makes(monkeypatch, tmp_path):
    """train_highway's prefetch (a spawned process running `scenes` with one worker, on the lane
    roll-out's inputs) gives stage 4 the cache file that stage 4's own train.data.dataset call (two
    workers) reads, with the same scenes: episodes are made in seed order whatever the workers."""
    from evadrive.train import apo as train
    from evadrive.train import data
    from evadrive.train import highway_chain as train_highway
    n = 12
    monkeypatch.setattr(train_highway, "COMMON", ["--train", str(n), "--val", "3"])   # passed to the child
    monkeypatch.setenv("EVADRIVE_HIGHWAY_PREDICTION", "cv")        # the parent's, as during stage 1
    proc = train_highway.prefetch_lane_scenes(tmp_path / "one")
    proc.join(timeout=240)
    assert proc.exitcode == 0
    monkeypatch.setenv("EVADRIVE_HIGHWAY_PREDICTION", "lane")      # as stage 4 runs
    assert sorted(f.name for f in (tmp_path / "one").iterdir()) == [
        data.cache_path("train", n, tmp_path, "highway").name, data.cache_path("val", 3, tmp_path, "highway").name]
    (_, one), (_, two) = (data.dataset("train", n, w, tmp_path / d, "highway") for w, d in ((1, "one"), (2, "two")))
    assert sorted(one) == sorted(two)
    for k in one:
        np.testing.assert_array_equal(one[k], two[k], err_msg=k)


def test_an_intersection_episode_leaves_the_other_scenarios_traffic_as_highway_env_ships_it():
    """highway-env's intersection env sets three IDM parameters on the class of its traffic;
    make_env's envs reset them first, so a highway episode is the same after an intersection
    episode as before it (they were not: training and DAgger scenes depended on the order in
    which a worker process ran its episodes)."""
    from highway_env.vehicle.behavior import IDMVehicle

    # highway-env 1.12.2's own values (IDMVehicle: 5 m + the 5 m vehicle length, +3, -5 m/s^2)
    assert highway._idm_shipped() == {"DISTANCE_WANTED": 10.0, "COMFORT_ACC_MAX": 3.0, "COMFORT_ACC_MIN": -5.0}

    def highway_positions():
        env = highway.make_env("highway")
        env.reset(seed=closed_loop.EVAL_SEED0)
        for _ in range(10):
            env.step(np.zeros(2))
        return np.array([v.position for v in env.unwrapped.road.vehicles])

    before = highway_positions()
    highway.make_env("intersection").reset(seed=closed_loop.EVAL_SEED0)
    assert (IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MIN) == (7, -3)    # inside its own episode
    after = highway_positions()
    assert {k: getattr(IDMVehicle, k) for k in highway.IDM_PARAMETERS} == highway._idm_shipped()
    assert np.array_equal(before, after)


def test_train_highway_without_the_server_fails_before_training(monkeypatch, tmp_path):
    """The search serves its candidates with the release binary: a missing binary stops the
    command at once, not after an hour of training."""
    from evadrive.train import apo as train
    from evadrive.train import data
    from evadrive.train import highway_chain as train_highway

    calls = []
    monkeypatch.setattr(train, "main", lambda argv: calls.append(argv))
    monkeypatch.setenv("EVADRIVE_SERVER_BIN", str(tmp_path / "no-server"))
    with pytest.raises(SystemExit, match="cargo build --release"):
        train_highway.main(["--out", str(tmp_path / "out"), "--log-dir", str(tmp_path)])
    assert calls == []
