"""Closed loop in highway-env through the real server (issue 18): two short highway episodes,
every policy step one Plan over gRPC to the binary serving the highway model (models/highway,
the closed-loop evaluation's model), followed by the tracking controller. Checks that the loop ran, its metrics are finite and that on the idle
server no trajectory arrived later than the 200 ms step period.

The episodes run in a child process: the harness's generated gRPC stubs are a package named
`evadrive` too, which shadows the model package in this one."""
import json
import math
import os
import subprocess
import sys

import pytest

from harness import ROOT, Server

try:
    import highway_env  # noqa: F401
except ImportError:
    if os.environ.get("EVADRIVE_REQUIRE_SIM"):
        raise
    pytest.skip("highway-env is not installed (tests/requirements.txt pins highway-env==1.12.2; "
                "set EVADRIVE_REQUIRE_SIM=1 to make its absence a failure)", allow_module_level=True)

STEPS = 10
EPISODES = """
import json, sys
from evadrive.highway import closed_loop
from evadrive.highway import env as highway
from evadrive_client import Planner
planner, env = Planner(sys.argv[1], timeout=30.0), highway.make_env("highway")
out = [closed_loop.run_episode("highway", closed_loop.EVAL_SEED0 + i, "model", planner=planner, k=2,
                               preset="balanced", deadline=0.2, max_steps=int(sys.argv[2]), env=env)
       for i in range(2)]
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def highway_server():
    s = Server(model=ROOT / "models" / "highway")     # as `python -m evadrive.closed_loop` serves it
    yield s
    assert s.stop() == 0, s.logs()


def test_two_short_episodes_through_the_server(highway_server):
    r = subprocess.run([sys.executable, "-c", EPISODES, highway_server.addr, str(STEPS)], cwd=ROOT / "models",
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    episodes = json.loads(r.stdout.strip().splitlines()[-1])
    assert [e["seed"] for e in episodes] == [5_000_000, 5_000_001]
    for e in episodes:
        # the loop ran: one Plan per policy step until the end (or a crash, which ends it early)
        assert 1 <= e["steps"] <= STEPS and len(e["plan_ms"]) == e["steps"], e
        assert e["steps"] == STEPS or e["collision"] == 1.0, e
        for key in ("collision", "offroad", "route_completion", "mean_speed", "mean_abs_jerk", "progress_m",
                    "step_ms"):
            assert math.isfinite(e[key]), (key, e[key])
        assert 0.0 <= e["route_completion"] <= 1.0 and e["mean_speed"] >= 0.0
        assert e["progress_m"] > 0.0, e                 # the car moved along its route
        assert e["misses"] == 0, e["plan_ms"]           # every trajectory within the 200 ms period
