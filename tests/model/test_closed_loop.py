"""Closed loop in highway-env through the real server (issue 18): two short highway episodes,
every policy step one Plan over gRPC to the binary's embedded default model, followed by the
tracking controller. Checks that the loop ran, its metrics are finite and that on the idle
server no trajectory arrived later than the 200 ms step period."""
import math
import os

import pytest

from harness import Server

try:
    import highway_env  # noqa: F401
except ImportError:
    if os.environ.get("EVADRIVE_REQUIRE_SIM"):
        raise
    pytest.skip("highway-env is not installed (tests/requirements.txt pins highway-env==1.12.2; "
                "set EVADRIVE_REQUIRE_SIM=1 to make its absence a failure)", allow_module_level=True)

STEPS = 10


@pytest.fixture(scope="module")
def demo_server():
    s = Server(model=None)          # the binary's embedded default model, as served
    yield s
    assert s.stop() == 0, s.logs()


def test_two_short_episodes_through_the_server(demo_server):
    from evadrive import closed_loop
    from evadrive_client import Planner

    planner = Planner(demo_server.addr, timeout=30.0)
    env = closed_loop.highway.make_env("highway")
    for seed in (closed_loop.EVAL_SEED0, closed_loop.EVAL_SEED0 + 1):
        r = closed_loop.run_episode("highway", seed, "model", planner=planner, k=2, preset="balanced",
                                    deadline=0.2, max_steps=STEPS, env=env)
        # the loop ran: one Plan per policy step until the end (or a crash, which ends it early)
        assert 1 <= r["steps"] <= STEPS and len(r["plan_ms"]) == r["steps"], r
        assert r["steps"] == STEPS or r["collision"] == 1.0, r
        for key in closed_loop.METRICS + ("progress_m", "step_ms"):
            assert math.isfinite(r[key]), (key, r[key])
        assert 0.0 <= r["route_completion"] <= 1.0 and r["mean_speed"] >= 0.0
        assert r["progress_m"] > 0.0, r                 # the car moved along its route
        assert r["misses"] == 0, r["plan_ms"]
    env.close()
