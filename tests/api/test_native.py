"""The native Planner API over loopback: answers, golden parity, batching, streaming."""
import concurrent.futures as cf

import grpc
import numpy as np
import pytest

from harness import planner_pb2
from harness.scenes import demo_scenes, golden, request, scene_arrays, trajectory

PRESETS = ["conservative", "balanced", "aggressive", "comfort"]


def dims(server):
    info = server.planner.ModelInfo(planner_pb2.ModelInfoRequest())
    return {"d_ego": info.d_ego, "n_history": info.n_history, "n_image_tokens": info.n_image_tokens,
            "d_image": info.d_image, "n_candidates": info.n_candidates, "n_poses": info.n_poses}


def test_model_info(server):
    info = server.planner.ModelInfo(planner_pb2.ModelInfoRequest())
    assert info.name == "tiny" and info.objectives == ["NC", "DAC", "EP", "TTC", "C"]
    assert {p.name for p in info.presets} == set(PRESETS)
    assert info.backend.startswith("cpu") and info.max_iterations == 4
    assert (info.format_version, info.elite_step, info.offspring_step) == (2, 0.0, 1.0)


def test_embedded_default_model_needs_no_files():
    """No --model: the model compiled into the binary (the trained demo model), loaded from
    memory (no temp files)."""
    from harness import Server
    s = Server(model=None, env={"TMPDIR": "/nonexistent"})
    try:
        info = s.planner.ModelInfo(planner_pb2.ModelInfoRequest())
        assert info.name == "demo" and info.n_poses == 8 and info.n_candidates == 20
        # a format-4 manifest (the gather critic): its version covers the weights, the loop's
        # steps and the critic's declaration, computed alike by the server and the Python
        # package (models/README.md §8)
        from evadrive.contract.export import content_version
        from harness import ROOT
        assert info.model_version == content_version(ROOT / "models" / "demo")
        assert info.model_version != content_version(ROOT / "models" / "previous" / "demo-v4")
        assert (info.format_version, info.elite_step, info.offspring_step) == (4, 0.0, 1.0)
        assert (info.n_image_tokens, info.d_image) == (32, 800)
        ego, hist, img = scene_arrays(demo_scenes(), 0)
        assert len(s.planner.Plan(request(ego, hist, img)).trajectory.poses) == 8
    finally:
        assert s.stop() == 0, s.logs()


def golden_cases(g):
    n = int(max(int(k.split(".")[1]) for k in g if k.startswith("case."))) + 1
    for c in range(n):
        yield c, {k[len(f"case.{c}."):]: v for k, v in g.items() if k.startswith(f"case.{c}.")}


def rel_err(x, ref):
    return np.max(np.abs(x - ref)) / max(np.max(np.abs(ref)), 1.0)


def test_golden_scenes_through_the_server(server):
    """The server's answers meet the contract against the float64 golden vectors."""
    g = golden("tiny")
    compared = 0
    for c, case in golden_cases(g):
        ego, hist, img = scene_arrays(g, int(case["scene"][0]))
        k = int(case["iterations"][0])
        resp = server.planner.Plan(request(ego, hist, img, weights=case["preference"], k=k,
                                           m=int(case["guidance"][0]), seed=int(case["seed"][0]),
                                           return_candidates=True))
        assert len(resp.rounds) == k
        for t, r in enumerate(resp.rounds):
            pre = f"round.{t}."
            cands = np.array([[[p.x, p.y, p.heading] for p in cd.trajectory.poses] for cd in r.candidates])
            assert rel_err(cands, case[pre + "candidates"]) <= 1e-4, (c, t)
            rewards = np.array([list(cd.rewards) for cd in r.candidates])
            assert rel_err(rewards, case[pre + "rewards"]) <= 1e-4, (c, t)
            if int(case[pre + "tie"][0]) != 0:
                break
            assert [cd.rank for cd in r.candidates] == list(case[pre + "ranks"]), (c, t)
            assert [f.index for f in r.front] == list(case[pre + "front"]), (c, t)
            if t < k - 1:
                assert list(r.guidance) == list(case[pre + "guidance"]), (c, t)
            compared += 1
        else:
            assert resp.final_index == int(case["final_index"][0]), c
            assert rel_err(trajectory(resp), case["trajectory"]) <= 1e-4, c
    assert compared >= 10


def test_same_request_same_answer_and_seed_matters(server):
    g = golden("tiny")
    ego, hist, img = scene_arrays(g, 0)
    a = server.planner.Plan(request(ego, hist, img, k=3, seed=7))
    b = server.planner.Plan(request(ego, hist, img, k=3, seed=7))
    c = server.planner.Plan(request(ego, hist, img, k=3, seed=8))
    assert trajectory(a).tobytes() == trajectory(b).tobytes()
    assert [list(r.guidance) for r in a.rounds] != [list(r.guidance) for r in c.rounds] or \
        trajectory(a).tobytes() != trajectory(c).tobytes()


def test_f16_features_halve_the_payload(server):
    g = golden("tiny")
    ego, hist, img = scene_arrays(g, 1)
    img16 = img.astype(np.float16).astype(np.float32)
    a = server.planner.Plan(request(ego, hist, img16, k=2, seed=3, f16=True))
    b = server.planner.Plan(request(ego, hist, img16, k=2, seed=3))
    assert trajectory(a).tobytes() == trajectory(b).tobytes()


def test_concurrent_callers_are_batched_and_answered_as_alone():
    from harness import Server
    s = Server("--max-batch", "16", "--max-queue-delay-us", "20000")
    try:
        g = golden("tiny")
        reqs = []
        for i in range(48):
            ego, hist, img = scene_arrays(g, i % 3)
            reqs.append(request(ego, hist, img, k=1 + i % 4, m=1 + i % 5, seed=100 + i, preset=1 + i % 4,
                                request_id=f"r{i}"))
        alone = [s.planner.Plan(r) for r in reqs]
        before = s.metric("evadrive_batch_size_count")
        with cf.ThreadPoolExecutor(24) as ex:
            together = list(ex.map(s.planner.Plan, reqs))
        batches = s.metric("evadrive_batch_size_count") - before
        assert batches < len(reqs), "no batch held more than one scene"
        for a, b in zip(alone, together):
            assert a.request_id == b.request_id
            assert trajectory(a).tobytes() == trajectory(b).tobytes()
            assert a.final_index == b.final_index
        assert max(b.timing.batch_size for b in together) > 1
    finally:
        assert s.stop() == 0, s.logs()


def test_plan_stream_answers_every_scene(server):
    g = golden("tiny")
    reqs = []
    for i in range(12):
        ego, hist, img = scene_arrays(g, i % 3)
        reqs.append(request(ego, hist, img, k=1 + i % 4, seed=i, request_id=f"s{i}"))
    bad = planner_pb2.PlanRequest(request_id="bad")
    got = list(server.planner.PlanStream(iter(reqs + [bad])))
    by_id = {}
    for item in got:
        if item.HasField("response"):
            by_id[item.response.request_id] = item.response
        else:
            by_id[item.error.request_id] = item.error
    assert set(by_id) == {r.request_id for r in reqs} | {"bad"}
    assert by_id["bad"].code == grpc.StatusCode.INVALID_ARGUMENT.value[0]
    for r in reqs:
        alone = server.planner.Plan(r)
        assert trajectory(alone).tobytes() == trajectory(by_id[r.request_id]).tobytes()
