"""The Python client package (client/python): numpy in, numpy out, against the real server."""
import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT
from harness import Server
import record_helpers as rh
from scenes import golden, scene_arrays

from evadrive_client import Planner, PlannerError  # noqa: E402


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
