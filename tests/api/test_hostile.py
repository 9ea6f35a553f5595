"""Hostile callers and engine faults against the real binary: every one gets a clear gRPC status
(or, for an engine fault, a crash-only exit), the answer is never larger than asked for, and the
server keeps serving the others."""
import glob
import os
import socket
import struct
import time
from pathlib import Path
from urllib.parse import unquote

import grpc
import h2.config
import h2.connection
import h2.events
import numpy as np
import pytest
from grpc_health.v1 import health_pb2

from harness import Server, planner_pb2
from harness.scenes import golden, request, scene_arrays


def tiny_request(**kw):
    return request(*scene_arrays(golden("tiny"), 0), **kw)


def open_stream(addr, path, messages, headers=(), end=True):
    """A gRPC call on a bare HTTP/2 connection (so any header value can be sent) with
    `messages` (bytes, framed here) -> (socket, connection, stream id)."""
    host, port = addr.rsplit(":", 1)
    sock = socket.create_connection((host, int(port)), timeout=30)
    conn = h2.connection.H2Connection(h2.config.H2Configuration(client_side=True, header_encoding="utf-8"))
    conn.initiate_connection()
    sid = conn.get_next_available_stream_id()
    conn.send_headers(sid, [(":method", "POST"), (":scheme", "http"), (":authority", addr), (":path", path),
                            ("content-type", "application/grpc"), ("te", "trailers"), *headers])
    for i, m in enumerate(messages):
        conn.send_data(sid, b"\x00" + struct.pack(">I", len(m)) + m, end_stream=end and i == len(messages) - 1)
    sock.sendall(conn.data_to_send())
    return sock, conn, sid


def read_call(sock, conn, timeout=30):
    """Reads until the call's status -> (headers and trailers as a dict, body bytes, reset?)."""
    got, body, reset, end = {}, b"", False, time.time() + timeout
    while "grpc-status" not in got and not reset and time.time() < end:
        data = sock.recv(65536)
        if not data:
            break
        for ev in conn.receive_data(data):
            if isinstance(ev, (h2.events.ResponseReceived, h2.events.TrailersReceived)):
                got.update(dict(ev.headers))
            elif isinstance(ev, h2.events.DataReceived):
                body += ev.data
                conn.acknowledge_received_data(ev.flow_controlled_length, ev.stream_id)
            elif isinstance(ev, h2.events.StreamReset):
                reset = True
        sock.sendall(conn.data_to_send())
    sock.close()
    return got, body, reset


@pytest.mark.parametrize("timeout", ["18446744073709551615S", "99999999H", "123456789m", "-1S", "1.5S", "S"])
def test_any_grpc_timeout_header_gets_a_status_not_a_reset(server, timeout):
    msg = tiny_request(seed=1).SerializeToString()
    got, _, reset = read_call(*open_stream(server.addr, "/evadrive.v1.Planner/Plan", [msg],
                                           [("grpc-timeout", timeout)])[:2])
    assert not reset and got.get("grpc-status") == "0", got
    # the server is still there for everyone else
    assert server.planner.Plan(tiny_request(seed=2), timeout=30).trajectory.poses


def test_duplicate_kserve_outputs_are_refused_not_amplified(server):
    import tritonclient.grpc as tc
    from tritonclient.utils import InferenceServerException

    client = tc.InferenceServerClient(server.addr)
    g = golden("tiny")
    inputs = []
    for name, arr in zip(["ego_status", "history", "image_features"], scene_arrays(g, 0)):
        t = tc.InferInput(name, [1, *arr.shape], "FP32")
        t.set_data_from_numpy(arr[None].astype(np.float32))
        inputs.append(t)
    outputs = [tc.InferRequestedOutput("candidates") for _ in range(400)]
    with pytest.raises(InferenceServerException) as e:
        client.infer("evadrive", inputs, outputs=outputs)
    assert "INVALID_ARGUMENT" in str(e.value) and "more than once" in str(e.value)
    one = client.infer("evadrive", inputs, outputs=[tc.InferRequestedOutput("candidates"),
                                                    tc.InferRequestedOutput("trajectory")])
    assert one.as_numpy("candidates").shape[0] == 1 and one.as_numpy("trajectory").shape[0] == 1


def test_huge_ids_and_names_are_refused_and_not_echoed(server):
    import tritonclient.grpc as tc
    from tritonclient.utils import InferenceServerException

    client = tc.InferenceServerClient(server.addr)
    t = tc.InferInput("ego_status", [1, 8], "FP32")
    t.set_data_from_numpy(np.zeros((1, 8), np.float32))
    with pytest.raises(InferenceServerException) as e:     # past the message limit
        client.infer("evadrive", [t], request_id="x" * (4 << 20))
    assert "message length too large" in str(e.value) and len(str(e.value)) < 1000
    with pytest.raises(InferenceServerException) as e:     # inside it, past the id cap
        client.infer("evadrive", [t], request_id="x" * 100_000)
    assert "INVALID_ARGUMENT" in str(e.value) and "at most 256" in str(e.value) and len(str(e.value)) < 1000
    with pytest.raises(InferenceServerException) as e:
        client.infer("m" * 100_000, [t])
    assert "INVALID_ARGUMENT" in str(e.value) and len(str(e.value)) < 1000
    with pytest.raises(InferenceServerException) as e:     # an unknown name is echoed shortened
        client.infer("m" * 250, [t])
    assert "NOT_FOUND" in str(e.value) and "(250 bytes)" in str(e.value) and len(str(e.value)) < 400
    with pytest.raises(grpc.RpcError) as e:
        server.planner.Plan(tiny_request(request_id="r" * 100_000), timeout=30)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and len(e.value.details()) < 1000
    assert server.planner.Plan(tiny_request(request_id="r" * 256), timeout=30).request_id == "r" * 256


def test_a_broken_plan_stream_is_told_why(server):
    """A message that does not decode ends the stream with a status that says so, after the
    answers to what was admitted before it."""
    good = tiny_request(seed=3, request_id="good").SerializeToString()
    bad = b"\xff\xff\xff"                                  # not a PlanRequest
    sock, conn, _ = open_stream(server.addr, "/evadrive.v1.Planner/PlanStream", [good, bad], end=False)
    trailers, body, _ = read_call(sock, conn)
    assert trailers.get("grpc-status") not in (None, "0"), trailers
    assert "request stream ended" in unquote(trailers.get("grpc-message", "")), trailers
    first = planner_pb2.PlanStreamResponse.FromString(body[5:5 + struct.unpack(">I", body[1:5])[0]])
    assert first.WhichOneof("result") == "response" and first.response.request_id == "good"


def test_engine_fault_is_crash_only():
    """An engine panic answers its batch INTERNAL, what is queued UNAVAILABLE, turns health
    NOT_SERVING and exits non-zero, so an orchestrator restarts the replica."""
    s = Server("--inject-engine-panic-at-batch", "2", "--max-batch", "1")
    try:
        with pytest.raises(grpc.RpcError) as e:
            s.planner.Plan(tiny_request(seed=1), timeout=30)
        assert e.value.code() == grpc.StatusCode.INTERNAL and "panicked" in e.value.details()
        rc = s.proc.wait(timeout=30)
        assert rc != 0, s.logs()
        log = Path(s.log.name).read_text()
        assert "the engine panicked" in log and "the engine failed" in log, log[-3000:]
    finally:
        if s.proc.poll() is None:
            s.stop()


def test_engine_fault_reports_not_serving_before_exit():
    s = Server("--inject-engine-panic-at-batch", "2", "--max-batch", "1", model=Server.paper_model())
    try:
        watch = s.health.Watch(health_pb2.HealthCheckRequest(service=""), timeout=60)
        assert next(watch).status == health_pb2.HealthCheckResponse.SERVING
        futures = [s.planner.Plan.future(tiny_paper(i), timeout=60) for i in range(4)]
        codes = []
        for f in futures:
            try:
                f.result()
                codes.append(grpc.StatusCode.OK)
            except grpc.RpcError as err:
                codes.append(err.code())
        # the scene that met the fault: INTERNAL; the rest were queued (or came after): UNAVAILABLE
        assert codes.count(grpc.StatusCode.INTERNAL) == 1, codes
        assert set(codes) <= {grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.INTERNAL}, codes
        assert next(watch).status == health_pb2.HealthCheckResponse.NOT_SERVING
        assert s.proc.wait(timeout=30) != 0
    finally:
        if s.proc.poll() is None:
            s.stop()


def test_device_fault_is_crash_only():
    """A lost device on the wgpu backend (injected: the device is destroyed before batch 2) is a
    fatal engine fault, not a hang or a panic inside wgpu: its batch gets INTERNAL naming the
    device fault, the rest UNAVAILABLE, health turns NOT_SERVING and the server exits non-zero."""
    if not glob.glob("/usr/share/vulkan/icd.d/*.json"):
        assert os.environ.get("EVADRIVE_REQUIRE_WGPU") != "1", "EVADRIVE_REQUIRE_WGPU=1 but no Vulkan driver"
        pytest.skip("*** no Vulkan driver (install mesa-vulkan-drivers): device fault test SKIPPED ***")
    s = Server("--backend", "wgpu", "--allow-software", "--inject-device-fault-at-batch", "2", "--max-batch", "1")
    try:
        watch = s.health.Watch(health_pb2.HealthCheckRequest(service=""), timeout=60)
        assert next(watch).status == health_pb2.HealthCheckResponse.SERVING
        futures = [s.planner.Plan.future(tiny_request(seed=i), timeout=60) for i in range(3)]
        errors = []
        for f in futures:
            with pytest.raises(grpc.RpcError) as e:
                f.result()
            errors.append(e.value)
        codes = [e.code() for e in errors]
        # the scene that met the fault: INTERNAL; the rest were queued (or came after): UNAVAILABLE
        assert codes.count(grpc.StatusCode.INTERNAL) == 1, codes
        assert set(codes) <= {grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.INTERNAL}, codes
        internal = errors[codes.index(grpc.StatusCode.INTERNAL)].details()
        assert "device fault: device lost" in internal, internal
        assert next(watch).status == health_pb2.HealthCheckResponse.NOT_SERVING
        assert s.proc.wait(timeout=30) != 0, s.logs()
        log = Path(s.log.name).read_text()
        assert "fatal engine fault" in log and "the engine failed" in log, log[-3000:]
        assert "panicked" not in log, log[-3000:]
    finally:
        if s.proc.poll() is None:
            s.stop()


def test_device_fault_injection_needs_wgpu():
    s = Server("--backend", "cpu", "--inject-device-fault-at-batch", "2", wait_ready=False)
    assert s.proc.wait(timeout=30) != 0
    assert "needs the wgpu backend" in Path(s.log.name).read_text()


def tiny_paper(i):
    g = golden("paper")
    return request(*scene_arrays(g, 0), k=4, seed=i, request_id=f"p{i}")


def test_one_plan_stream_cannot_fill_the_queue():
    """--max-stream-inflight: a stream of many scenes is held back (HTTP/2 flow control) instead
    of filling the queue, so it gets no RESOURCE_EXHAUSTED and other callers still get in."""
    s = Server("--max-batch", "1", "--max-queue", "4", "--max-stream-inflight", "2", model=Server.paper_model())
    try:
        g = golden("paper")
        ego, hist, img = scene_arrays(g, 0)
        reqs = [request(ego, hist, img, k=2, seed=i, request_id=f"s{i}") for i in range(30)]
        got = list(s.planner.PlanStream(iter(reqs), timeout=300))
        kinds = [r.WhichOneof("result") for r in got]
        assert kinds.count("response") == 30, [r.error for r in got if r.WhichOneof("result") == "error"][:3]
        assert sorted(r.response.request_id for r in got) == sorted(q.request_id for q in reqs)
        assert s.metric("evadrive_requests_total", code="RESOURCE_EXHAUSTED") == 0
    finally:
        assert s.stop() == 0, s.logs()


def test_message_limit_follows_the_model():
    """The default --max-message-bytes is a few times the model's largest request, reported by
    ModelInfo; a larger message is refused (tonic answers OUT_OF_RANGE) and the server keeps serving."""
    s = Server()          # the tiny model: scenes of a few KiB, so the 1 MiB floor applies
    try:
        info = s.planner.ModelInfo(planner_pb2.ModelInfoRequest())
        assert info.max_message_bytes == 1 << 20
        req = tiny_request(request_id="big")
        req.scene.image_features.data = b"\0" * (2 << 20)
        with pytest.raises(grpc.RpcError) as e:
            s.planner.Plan(req, timeout=30)
        assert e.value.code() in (grpc.StatusCode.OUT_OF_RANGE, grpc.StatusCode.RESOURCE_EXHAUSTED)
        assert "too large" in e.value.details()
        assert s.planner.Plan(tiny_request(seed=4), timeout=30).trajectory.poses
    finally:
        assert s.stop() == 0, s.logs()


def test_a_stalled_tls_handshake_is_dropped(tmp_path):
    """--tls-handshake-timeout-s: a client that connects and never speaks TLS is disconnected."""
    import subprocess
    key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key),
                    "-out", str(cert), "-days", "1", "-subj", "/CN=localhost"], check=True, capture_output=True)
    s = Server("--tls-cert", str(cert), "--tls-key", str(key), "--tls-handshake-timeout-s", "1", wait_ready=False)
    try:
        host, port = s.addr.rsplit(":", 1)
        end = time.time() + 30
        while True:
            try:
                sock = socket.create_connection((host, int(port)), timeout=10)
                break
            except OSError:
                assert time.time() < end and s.proc.poll() is None, s.logs()
                time.sleep(0.1)
        t0 = time.time()
        assert sock.recv(1) == b""            # the server hangs up on the silent client
        assert 0.5 < time.time() - t0 < 8
        sock.close()
    finally:
        s.stop()


def test_old_connections_are_told_to_go_away():
    """--max-connection-age-s: the server ends an old connection (GOAWAY, then close), so
    clients reconnect (and rebalance across replicas); calls already running finish in the grace."""
    s = Server("--max-connection-age-s", "1", "--max-connection-age-grace-s", "1")
    try:
        host, port = s.addr.rsplit(":", 1)
        sock = socket.create_connection((host, int(port)), timeout=10)
        conn = h2.connection.H2Connection(h2.config.H2Configuration(client_side=True, header_encoding="utf-8"))
        conn.initiate_connection()
        sock.sendall(conn.data_to_send())
        ended, t0 = False, time.time()
        while not ended and time.time() < t0 + 10:
            data = sock.recv(65536)
            ended = not data or any(isinstance(ev, h2.events.ConnectionTerminated) for ev in conn.receive_data(data))
            if not ended:
                sock.sendall(conn.data_to_send())
        sock.close()
        assert ended and 0.5 < time.time() - t0 < 6
        assert s.planner.Plan(tiny_request(seed=5), timeout=30).trajectory.poses   # new connections work
    finally:
        assert s.stop() == 0, s.logs()
