"""Metrics scraped and checked by promtool; health transitions; the bearer token."""
import shutil
import signal
import subprocess
import time

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from harness import Server
from harness.scenes import golden, request, scene_arrays


def test_metrics_pass_promtool_and_count_requests(server):
    g = golden("tiny")
    ego, hist, img = scene_arrays(g, 0)
    for k in (1, 2, 3):
        server.planner.Plan(request(ego, hist, img, k=k))
    text = server.metrics()
    promtool = shutil.which("promtool")
    assert promtool, "promtool missing (Debian package prometheus)"
    out = subprocess.run([promtool, "check", "metrics"], input=text, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
    for name in ["evadrive_request_duration_seconds_bucket", "evadrive_queue_duration_seconds_count",
                 "evadrive_compute_duration_seconds_count", "evadrive_batch_size_bucket",
                 "evadrive_pareto_front_size_count", "evadrive_requests_total", "evadrive_queue_depth",
                 "evadrive_model_info", "evadrive_build_info"]:
        assert name in text, name
    assert server.metric("evadrive_request_duration_seconds_count", api="native", iterations="3") >= 1
    assert server.metric("evadrive_requests_total", api="native", code="OK") >= 3


def test_health_goes_serving_after_warmup_and_not_serving_on_shutdown():
    s = Server(model=Server.paper_model(), wait_ready=False)
    stub = health_pb2_grpc.HealthStub(s.channel)
    seen = []
    deadline = time.time() + 60
    while time.time() < deadline:
        try:
            st = stub.Check(health_pb2.HealthCheckRequest(service=""), timeout=1).status
        except grpc.RpcError:
            time.sleep(0.01)
            continue
        if not seen or seen[-1] != st:
            seen.append(st)
        if st == health_pb2.HealthCheckResponse.SERVING:
            break
    assert seen[-1] == health_pb2.HealthCheckResponse.SERVING, seen
    watch = stub.Watch(health_pb2.HealthCheckRequest(service="evadrive.v1.Planner"))
    assert next(watch).status == health_pb2.HealthCheckResponse.SERVING
    s.proc.send_signal(signal.SIGTERM)
    assert next(watch).status == health_pb2.HealthCheckResponse.NOT_SERVING
    assert s.proc.wait(timeout=60) == 0
    # The warm-up batch (32 paper scenes at K = 4, seconds here) is long enough to be seen.
    assert seen[0] == health_pb2.HealthCheckResponse.NOT_SERVING, seen


def _readyz(s):
    import urllib.error
    import urllib.request
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{s.metrics_port}/readyz", timeout=2) as r:
            return r.status, r.read().decode().strip()
    except urllib.error.HTTPError as e:
        return e.code, e.read().decode().strip()


def _probe(s):
    from harness import BINARY
    return subprocess.run([str(BINARY), "probe"], capture_output=True, text=True,
                          env={"EVADRIVE_METRICS_ADDR": f"0.0.0.0:{s.metrics_port}"})


def test_readyz_and_the_probe_follow_grpc_health():
    # The container's HEALTHCHECK (`evadrive-server probe`) reads /readyz on the metrics port.
    s = Server(model=Server.paper_model(), wait_ready=False)
    try:
        deadline, first = time.time() + 30, None
        while time.time() < deadline and first is None:
            try:
                first = _readyz(s)
            except OSError:
                time.sleep(0.01)
        # During the paper model's warm-up batch: not ready, and the probe fails.
        assert first == (503, "NOT_SERVING"), first
        p = _probe(s)
        assert p.returncode == 1 and "503" in p.stdout, p
        s.wait_ready()
        assert _readyz(s) == (200, "SERVING")
        p = _probe(s)
        assert p.returncode == 0 and "200" in p.stdout, p
    finally:
        assert s.stop() == 0
    p = _probe(s)
    assert p.returncode == 1 and "refused" in p.stdout, p


def test_bearer_token_guards_the_planning_apis():
    s = Server("--auth-token", "s3cret")
    try:
        g = golden("tiny")
        ego, hist, img = scene_arrays(g, 0)
        with pytest.raises(grpc.RpcError) as e:
            s.planner.Plan(request(ego, hist, img))
        assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
        ok = s.planner.Plan(request(ego, hist, img), metadata=[("authorization", "Bearer s3cret")])
        assert len(ok.trajectory.poses) > 0
        assert health_pb2_grpc.HealthStub(s.channel).Check(health_pb2.HealthCheckRequest()).status == 1
    finally:
        s.stop()


def test_tls(tmp_path):
    key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key),
                    "-out", str(cert), "-days", "1", "-subj", "/CN=localhost",
                    "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"], check=True, capture_output=True)
    s = Server("--tls-cert", str(cert), "--tls-key", str(key), wait_ready=False)
    try:
        creds = grpc.ssl_channel_credentials(root_certificates=cert.read_bytes())
        channel = grpc.secure_channel(s.addr, creds, options=[("grpc.ssl_target_name_override", "localhost")])
        health = health_pb2_grpc.HealthStub(channel)
        deadline = time.time() + 30
        while True:
            try:
                if health.Check(health_pb2.HealthCheckRequest(), timeout=1).status == 1:
                    break
            except grpc.RpcError:
                assert time.time() < deadline, s.logs()
                time.sleep(0.05)
        from harness import planner_pb2_grpc
        g = golden("tiny")
        ego, hist, img = scene_arrays(g, 0)
        assert len(planner_pb2_grpc.PlannerStub(channel).Plan(request(ego, hist, img)).trajectory.poses) > 0
        # A plaintext client cannot talk to it.
        with pytest.raises(grpc.RpcError):
            s.planner.Plan(request(ego, hist, img), timeout=2)
        channel.close()
    finally:
        s.stop()
