"""The Python client package (client/python): numpy in, numpy out, against the real server."""
import asyncio
import json
import subprocess
import sys

import numpy as np
import pytest

from harness.paths import ROOT
from harness import Server
from harness import recording as rh
from harness.scenes import golden, scene_arrays

from evadrive_client import AsyncPlanner, Plan, Planner, PlannerError  # noqa: E402


@pytest.fixture(scope="module")
def srv():
    s = Server()
    yield s
    s.stop()


def test_plan_numpy_in_numpy_out_matches_the_cli(srv):
    ego, hist, img = scene_arrays(golden("tiny"), 1)
    with Planner(srv.addr) as p:
        info = p.info()
        assert info.name == "tiny" and info.n_poses == 6
        plan = p.plan(ego, hist, img, preset="aggressive", iterations=3, seed=5, candidates=True)
    assert plan.trajectory.dtype == np.float32 and plan.trajectory.shape == (6, 3)
    assert plan.final_rewards.shape == (5,) and len(plan.rounds) == 3
    assert plan.rounds[0].candidates.shape == (16, 6, 3)
    assert plan.rounds[-1].front_trajectories.shape[1:] == (6, 3)
    cli = json.loads(rh.client("--addr", srv.addr, "plan", "--index", "1", "-k", "3", "--preset", "aggressive",
                               "--seed", "5", "--json").stdout)
    assert np.array(cli["trajectory"], np.float32).tobytes() == plan.trajectory.tobytes()
    assert cli["final_index"] == plan.final_index
    # The model version, in the model's info and in the answer it made.
    assert info.model_version.startswith("sha256-") and plan.model_version == info.model_version


def test_f16_features_and_errors(srv):
    ego, hist, img = scene_arrays(golden("tiny"), 0)
    with Planner(srv.addr) as p:
        a = p.plan(ego, hist, img.astype(np.float16), seed=1)
        b = p.plan(ego, hist, img.astype(np.float16).astype(np.float32), seed=1)
        assert a.trajectory.tobytes() == b.trajectory.tobytes()
        with pytest.raises(ValueError, match="history has shape"):
            p.plan(ego, hist[:2], img)
        with pytest.raises(PlannerError) as e:
            p.plan(ego, hist, img, weights=[0, 0, 0, 0, 0])
        assert e.value.code.name == "INVALID_ARGUMENT" and "weights" in e.value.details


def test_example_runs(srv):
    r = subprocess.run([sys.executable, str(ROOT / "client/python/examples/plan_golden.py"), "--addr", srv.addr],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "final candidate #" in r.stdout and "front sizes per round: [" in r.stdout


def test_plan_many_and_stream_match_plan_and_name_refusals(srv):
    g = golden("tiny")
    scenes = [scene_arrays(g, i) for i in range(3)]
    with Planner(srv.addr) as p:
        one = [p.plan(*s, preset="comfort", iterations=2, seed=9) for s in scenes]
        many = p.plan_many(scenes, preset="comfort", iterations=2, seed=9)
        assert [m.request_id for m in many] == ["0", "1", "2"]
        assert all(a.trajectory.tobytes() == b.trajectory.tobytes() for a, b in zip(one, many))
        good = p.request(*scenes[0], seed=1, request_id="good")
        bad = p.request(*scenes[1], weights=[0, 0, 0, 0, 0], request_id="bad")
        got = {r.request_id: r for r in p.plan_stream([good, bad])}
        assert isinstance(got["good"], Plan)
        assert isinstance(got["bad"], PlannerError) and got["bad"].code.name == "INVALID_ARGUMENT"
        with pytest.raises(PlannerError) as e:
            p.plan_many(scenes[:2], weights=[0, 0, 0, 0, 0])
        assert e.value.code.name == "INVALID_ARGUMENT" and e.value.request_id in ("0", "1")
        mixed = p.plan_many(scenes[:1], weights=[0, 0, 0, 0, 0], return_exceptions=True)
        assert isinstance(mixed[0], PlannerError)


def test_async_planner_answers_as_planner(srv):
    ego, hist, img = scene_arrays(golden("tiny"), 2)
    with Planner(srv.addr) as p:
        want = p.plan(ego, hist, img, weights=[0.3, 0.1, 0.2, 0.3, 0.1], seed=4)
        info = p.info()

    async def run():
        async with AsyncPlanner(srv.addr) as p:
            assert await p.info() == info and await p.health() == "SERVING"
            got = await asyncio.gather(*(p.plan(ego, hist, img, weights=[0.3, 0.1, 0.2, 0.3, 0.1], seed=4)
                                         for _ in range(4)))
            with pytest.raises(PlannerError) as e:
                await p.plan(ego, hist, img, weights=[0, 0, 0, 0, 0])
            assert e.value.code.name == "INVALID_ARGUMENT"
            with pytest.raises(ValueError, match="unknown preset"):
                await p.plan(ego, hist, img, preset="reckless")
            return got

    for g in asyncio.run(run()):
        assert g.trajectory.tobytes() == want.trajectory.tobytes() and g.final_index == want.final_index


def test_unreachable_server_is_a_planner_error():
    with Planner("127.0.0.1:1", timeout=2) as p:
        with pytest.raises(PlannerError) as e:
            p.health()
    assert e.value.code.name == "UNAVAILABLE"
