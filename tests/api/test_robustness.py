"""Overload, deadlines, and shutdown: clear codes, no crash, nothing admitted lost or wrong."""
import concurrent.futures as cf
import signal
import time

import grpc
import numpy as np

from harness import Server
from harness.scenes import golden, request, scene_arrays, trajectory


def paper_requests(n, k=4):
    rng = np.random.default_rng(0)
    g = golden("paper")
    ego, hist, img = scene_arrays(g, 0)
    return [request(ego, hist, img, k=k, seed=int(rng.integers(1 << 62)), request_id=f"p{i}") for i in range(n)]


def test_overload_burst_is_shed_with_resource_exhausted():
    s = Server("--max-queue", "2", "--max-batch", "1", model=Server.paper_model())
    try:
        reqs = paper_requests(24)
        def call(r):
            try:
                return s.planner.Plan(r, timeout=120)
            except grpc.RpcError as e:
                return e
        with cf.ThreadPoolExecutor(24) as ex:
            results = list(ex.map(call, reqs))
        shed = [r for r in results if isinstance(r, grpc.RpcError)]
        served = [(q, r) for q, r in zip(reqs, results) if not isinstance(r, grpc.RpcError)]
        assert shed and served
        assert {e.code() for e in shed} == {grpc.StatusCode.RESOURCE_EXHAUSTED}, [e.details() for e in shed]
        assert "queue full" in shed[0].details()
        for q, r in served[:3]:
            assert trajectory(s.planner.Plan(q)).tobytes() == trajectory(r).tobytes()
        assert s.metric("evadrive_requests_total", code="RESOURCE_EXHAUSTED") == len(shed)
    finally:
        assert s.stop() == 0, s.logs()


def test_deadline_shorter_than_the_queue_wait_is_dropped_before_compute():
    s = Server("--max-batch", "1", model=Server.paper_model())
    try:
        # About a second of queued work (batches of one, K = 4), then a 0.2 s deadline.
        reqs = paper_requests(11)
        with cf.ThreadPoolExecutor(10) as ex:
            slow = [ex.submit(s.planner.Plan, r, timeout=120) for r in reqs[:10]]
            time.sleep(0.1)
            try:
                s.planner.Plan(reqs[10], timeout=0.2)
                raise AssertionError("expected DEADLINE_EXCEEDED")
            except grpc.RpcError as e:
                # grpcio's client may end its own expired call as CANCELLED "Timeout expired"
                # before the DEADLINE_EXCEEDED status lands (seen once in a fresh-clone run)
                assert e.code() == grpc.StatusCode.DEADLINE_EXCEEDED or (
                    e.code() == grpc.StatusCode.CANCELLED and e.details() == "Timeout expired"), e
            for f in slow:
                f.result()
        deadline = time.time() + 10
        while s.metric("evadrive_dropped_requests_total", reason="deadline") < 1 and time.time() < deadline:
            time.sleep(0.1)
        assert s.metric("evadrive_dropped_requests_total", reason="deadline") == 1
        assert s.metric("evadrive_dropped_requests_total", reason="cancelled") == 0
    finally:
        assert s.stop() == 0, s.logs()


def test_a_caller_that_goes_away_is_dropped_before_compute():
    s = Server("--max-batch", "1", model=Server.paper_model())
    try:
        reqs = paper_requests(11)
        with cf.ThreadPoolExecutor(10) as ex:
            slow = [ex.submit(s.planner.Plan, r, timeout=120) for r in reqs[:10]]
            time.sleep(0.1)
            gone = s.planner.Plan.future(reqs[10])
            time.sleep(0.1)
            assert gone.cancel()
            for f in slow:
                f.result()
        deadline = time.time() + 10
        while s.metric("evadrive_dropped_requests_total", reason="cancelled") < 1 and time.time() < deadline:
            time.sleep(0.1)
        assert s.metric("evadrive_dropped_requests_total", reason="cancelled") == 1
        # Ten computed batches of one, plus the warm-up: the cancelled scene never ran.
        assert s.metric("evadrive_batch_size_count") == 11
    finally:
        assert s.stop() == 0, s.logs()


def test_sigterm_while_busy_answers_every_admitted_request():
    s = Server("--max-batch", "2", model=Server.paper_model())
    reqs = paper_requests(8, k=2)
    with cf.ThreadPoolExecutor(8) as ex:
        futs = [ex.submit(s.planner.Plan, r, timeout=120) for r in reqs]
        time.sleep(0.5)
        s.proc.send_signal(signal.SIGTERM)
        results = []
        for f in futs:
            try:
                results.append(f.result())
            except grpc.RpcError as e:
                results.append(e)
    assert s.proc.wait(timeout=120) == 0, s.logs()
    answered = [r for r in results if not isinstance(r, grpc.RpcError)]
    refused = [r for r in results if isinstance(r, grpc.RpcError)]
    # Admitted requests are answered; any refused one was refused at the door, never dropped.
    assert answered, s.logs()
    for e in refused:
        assert e.code() == grpc.StatusCode.UNAVAILABLE, e
    s.channel.close()
