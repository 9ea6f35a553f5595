"""OpenTelemetry (--otlp-endpoint): spans exported with OTLP/gRPC to a real receiver.

The receiver is a small OTLP/gRPC collector: a grpcio server implementing
opentelemetry.proto.collector.trace.v1.TraceService/Export with the `opentelemetry-proto`
messages from PyPI. The server is started with --otlp-endpoint pointing at it.
"""
import secrets
import tempfile
import threading
import time
from concurrent import futures

import grpc
import numpy as np
import pytest
from opentelemetry.proto.collector.trace.v1 import trace_service_pb2, trace_service_pb2_grpc
from opentelemetry.proto.trace.v1 import trace_pb2

from harness import Server, planner_pb2
from harness.scenes import golden, request, scene_arrays

PLAN = "evadrive.v1.Planner/Plan"
INFER = "inference.GRPCInferenceService/ModelInfer"
HTTP_INFER = "POST /v2/models/{name}/infer"


def value(v):
    kind = v.WhichOneof("value")
    return getattr(v, kind) if kind else None


def attrs(kvs):
    return {kv.key: value(kv.value) for kv in kvs}


class Collector(trace_service_pb2_grpc.TraceServiceServicer):
    """Keeps every exported span with its resource's attributes."""

    def __init__(self):
        self.spans = []  # (resource attributes, Span)
        self.cond = threading.Condition()
        self.server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
        trace_service_pb2_grpc.add_TraceServiceServicer_to_server(self, self.server)
        self.port = self.server.add_insecure_port("127.0.0.1:0")
        self.server.start()
        self.endpoint = f"http://127.0.0.1:{self.port}"

    def Export(self, req, context):  # noqa: N802 (the gRPC method's name)
        with self.cond:
            for rs in req.resource_spans:
                res = attrs(rs.resource.attributes)
                for ss in rs.scope_spans:
                    self.spans.extend((res, s) for s in ss.spans)
            self.cond.notify_all()
        return trace_service_pb2.ExportTraceServiceResponse()

    def trace(self, trace_id):
        with self.cond:
            return [s for _, s in self.spans if s.trace_id == trace_id]

    def wait_for(self, trace_id, names, timeout=10):
        """The spans of `trace_id` once every name in `names` is among them."""
        end = time.time() + timeout
        with self.cond:
            while True:
                got = [s for _, s in self.spans if s.trace_id == trace_id]
                if set(names) <= {s.name for s in got}:
                    return got
                left = end - time.time()
                assert left > 0, f"spans of {trace_id.hex()}: {sorted(s.name for s in got)}, want {names}"
                self.cond.wait(left)

    def stop(self):
        self.server.stop(0)


def traceparent():
    """A caller's W3C trace context: (trace id bytes, parent span id bytes, header value)."""
    tid, sid = secrets.token_bytes(16), secrets.token_bytes(8)
    return tid, sid, f"00-{tid.hex()}-{sid.hex()}-01"


def one(spans, name):
    got = [s for s in spans if s.name == name]
    assert len(got) == 1, [s.name for s in spans]
    return got[0]


@pytest.fixture(scope="module")
def collector():
    c = Collector()
    yield c
    c.stop()


@pytest.fixture(scope="module")
def traced(collector):
    # Export every 50 ms (the SDK's default is 5 s) to keep the test quick.
    s = Server("--otlp-endpoint", collector.endpoint, http=True, env={"OTEL_BSP_SCHEDULE_DELAY": "50"})
    yield s
    assert s.stop() == 0, s.logs()


def scene(i=0, **kw):
    return request(*scene_arrays(golden("tiny"), i), **kw)


def check_children(spans, root, k, backend, version, batch_at_least=1, scenes=1):
    by_name = {s.name: s for s in spans}
    for name in ["queue", "compute", "encode"]:
        s = by_name[name]
        assert s.parent_span_id == root.span_id, name
        assert s.kind == trace_pb2.Span.SPAN_KIND_INTERNAL, name
        # Inside the request's span.
        assert root.start_time_unix_nano <= s.start_time_unix_nano <= s.end_time_unix_nano, name
        assert s.end_time_unix_nano <= root.end_time_unix_nano, name
    queue, compute, encode = by_name["queue"], by_name["compute"], by_name["encode"]
    # In order: the queue wait, then the batch, then the answer built.
    assert queue.end_time_unix_nano == compute.start_time_unix_nano
    assert compute.end_time_unix_nano <= encode.start_time_unix_nano
    a = attrs(compute.attributes)
    assert a["evadrive.batch_size"] >= batch_at_least
    assert a["evadrive.iterations"] == k
    assert a["evadrive.backend"] == backend
    assert a["evadrive.model_version"] == version
    assert a["evadrive.scenes"] == scenes
    assert compute.status.code != trace_pb2.Status.STATUS_CODE_ERROR
    return queue, compute, encode


def test_plan_continues_the_callers_trace(traced, collector):
    info = traced.planner.ModelInfo(planner_pb2.ModelInfoRequest())
    tid, parent, header = traceparent()
    resp = traced.planner.Plan(scene(k=2, seed=3),
                               metadata=[("traceparent", header), ("tracestate", "vendor=abc")])
    spans = collector.wait_for(tid, [PLAN, "queue", "compute", "encode"])
    root = one(spans, PLAN)
    assert root.parent_span_id == parent and root.kind == trace_pb2.Span.SPAN_KIND_SERVER
    assert root.trace_state == "vendor=abc"
    a = attrs(root.attributes)
    assert a["rpc.system"] == "grpc" and a["rpc.service"] == "evadrive.v1.Planner"
    assert a["rpc.method"] == "Plan" and a["rpc.grpc.status_code"] == 0
    _, compute, _ = check_children(spans, root, 2, info.backend, info.model_version)
    # The compute span is the batch the answer reports.
    assert attrs(compute.attributes)["evadrive.batch_size"] == resp.timing.batch_size
    took_ms = (compute.end_time_unix_nano - compute.start_time_unix_nano) / 1e6
    assert abs(took_ms - resp.timing.compute_ms) < 0.01
    res = next(r for r, s in collector.spans if s.span_id == root.span_id)
    assert res["service.name"] == "evadrive-server"


def test_plan_stream_has_a_span_per_scene(traced, collector):
    info = traced.planner.ModelInfo(planner_pb2.ModelInfoRequest())
    tid, parent, header = traceparent()
    reqs = [scene(i, k=1 + i, request_id=f"s{i}") for i in range(2)]
    got = list(traced.planner.PlanStream(iter(reqs), metadata=[("traceparent", header)]))
    assert len(got) == 2
    name = "evadrive.v1.Planner/PlanStream"
    end = time.time() + 10
    while len([s for s in collector.trace(tid) if s.name == name]) < 2 or \
            len([s for s in collector.trace(tid) if s.name == "encode"]) < 2:
        assert time.time() < end, sorted(s.name for s in collector.trace(tid))
        time.sleep(0.05)
    spans = collector.trace(tid)
    roots = [s for s in spans if s.name == name]
    assert all(r.parent_span_id == parent for r in roots)
    ks = set()
    for r in roots:
        children = [s for s in spans if s.parent_span_id == r.span_id]
        k = attrs(one(children, "compute").attributes)["evadrive.iterations"]
        check_children(children, r, k, info.backend, info.model_version)
        ks.add(k)
    assert ks == {1, 2}


def test_model_infer_continues_the_callers_trace(traced, collector):
    import tritonclient.grpc as tc

    info = traced.planner.ModelInfo(planner_pb2.ModelInfoRequest())
    g = golden("tiny")
    arrays = [scene_arrays(g, s) for s in [0, 1]]
    inputs = []
    for i, (name, dt) in enumerate([("ego_status", "FP32"), ("history", "FP32"), ("image_features", "FP32")]):
        arr = np.stack([a[i] for a in arrays]).astype(np.float32)
        t = tc.InferInput(name, list(arr.shape), dt)
        t.set_data_from_numpy(arr)
        inputs.append(t)
    ks = np.array([1, 3], np.int32)
    t = tc.InferInput("iterations", [2], "INT32")
    t.set_data_from_numpy(ks)
    inputs.append(t)
    tid, parent, header = traceparent()
    client = tc.InferenceServerClient(traced.addr)
    client.infer("evadrive", inputs, headers={"traceparent": header})
    spans = collector.wait_for(tid, [INFER, "queue", "compute", "encode"])
    root = one(spans, INFER)
    assert root.parent_span_id == parent and root.kind == trace_pb2.Span.SPAN_KIND_SERVER
    # Both scenes of the request ran in one batch: one queue and one compute span for them.
    check_children(spans, root, 3, info.backend, info.model_version, batch_at_least=2, scenes=2)


def test_http_infer_continues_the_callers_trace(traced, collector):
    import json
    import urllib.request

    info = traced.planner.ModelInfo(planner_pb2.ModelInfoRequest())
    ego, hist, img = scene_arrays(golden("tiny"), 0)
    body = {"inputs": [
        {"name": "ego_status", "datatype": "FP32", "shape": [1, *ego.shape], "data": ego.ravel().tolist()},
        {"name": "history", "datatype": "FP32", "shape": [1, *hist.shape], "data": hist.ravel().tolist()},
        {"name": "image_features", "datatype": "FP32", "shape": [1, *img.shape], "data": img.ravel().tolist()},
        {"name": "iterations", "datatype": "INT32", "shape": [1], "data": [2]}]}
    tid, parent, header = traceparent()
    req = urllib.request.Request(f"http://{traced.http_addr}/v2/models/evadrive/infer",
                                 data=json.dumps(body).encode(), headers={"traceparent": header})
    with urllib.request.urlopen(req, timeout=30) as r:
        assert r.status == 200
    spans = collector.wait_for(tid, [HTTP_INFER, "queue", "compute", "encode"])
    root = one(spans, HTTP_INFER)
    assert root.parent_span_id == parent and root.kind == trace_pb2.Span.SPAN_KIND_SERVER
    assert attrs(root.attributes)["http.response.status_code"] == 200
    check_children(spans, root, 2, info.backend, info.model_version)


def test_without_traceparent_a_new_trace_starts(traced, collector):
    with collector.cond:
        before = {s.trace_id for _, s in collector.spans}
    traced.planner.Plan(scene(1, k=1))
    end = time.time() + 10
    while True:
        with collector.cond:
            new = [s for _, s in collector.spans if s.name == PLAN and s.trace_id not in before]
        if new or time.time() > end:
            break
        time.sleep(0.05)
    assert len(new) == 1, "no new trace for a request without traceparent"
    root = new[0]
    assert root.parent_span_id == b"" and len(root.trace_id) == 16
    assert {"queue", "compute", "encode"} <= {s.name for s in collector.wait_for(root.trace_id, ["encode"])}


def test_a_refused_request_is_an_error_span(traced, collector):
    tid, _, header = traceparent()
    bad = scene(k=9)  # K above the model's maximum: INVALID_ARGUMENT
    with pytest.raises(grpc.RpcError) as e:
        traced.planner.Plan(bad, metadata=[("traceparent", header)])
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    root = one(collector.wait_for(tid, [PLAN]), PLAN)
    assert root.status.code == trace_pb2.Status.STATUS_CODE_ERROR
    assert attrs(root.attributes)["rpc.grpc.status_code"] == grpc.StatusCode.INVALID_ARGUMENT.value[0]
    assert {s.name for s in collector.trace(tid)} == {PLAN}  # never queued


def test_recording_holds_the_trace_id_and_shutdown_flushes(collector):
    """With the SDK's default export delay (5 s), the spans of the last requests go out at
    SIGTERM; the recording ties each scene to its trace (/evadrive/trace, by sequence)."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    rec = tempfile.mkdtemp(prefix="evadrive-trace-rec-")
    s = Server("--otlp-endpoint", collector.endpoint, "--record", rec)
    tid, parent, header = traceparent()
    try:
        s.planner.Plan(scene(0, k=1, request_id="traced-1"), metadata=[("traceparent", header)])
        s.planner.Plan(scene(1, k=1, request_id="no-traceparent"))
    finally:
        assert s.stop() == 0, s.logs()
    spans = collector.wait_for(tid, [PLAN, "queue", "compute", "encode"], timeout=2)
    root = one(spans, PLAN)

    traces, requests = {}, {}
    import glob
    for f in sorted(glob.glob(f"{rec}/*.mcap")):
        with open(f, "rb") as fh:
            for sch, ch, m, msg in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
                if ch.topic == "/evadrive/trace":
                    assert sch.name == "evadrive.v1.TraceContext" and msg.sequence == m.sequence
                    traces[m.sequence] = msg
                elif ch.topic == "/evadrive/request":
                    requests[msg.request_id] = m.sequence
    t = traces[requests["traced-1"]]
    assert t.trace_id == tid.hex() and t.span_id == root.span_id.hex()
    # Without a traceparent the scene still has its own (new) trace in the recording.
    other = traces[requests["no-traceparent"]]
    assert len(other.trace_id) == 32 and other.trace_id != tid.hex()
    assert any(sp.trace_id.hex() == other.trace_id for sp in collector.trace(bytes.fromhex(other.trace_id)))


def test_off_by_default_records_no_trace():
    """No --otlp-endpoint: no /evadrive/trace channel in recordings."""
    import glob

    from mcap.reader import make_reader

    rec = tempfile.mkdtemp(prefix="evadrive-untraced-rec-")
    s = Server("--record", rec)
    try:
        _, _, header = traceparent()
        s.planner.Plan(scene(k=1), metadata=[("traceparent", header)])
    finally:
        assert s.stop() == 0, s.logs()
    topics = set()
    for f in glob.glob(f"{rec}/*.mcap"):
        with open(f, "rb") as fh:
            topics |= {ch.topic for ch in make_reader(fh).get_summary().channels.values()}
    assert "/evadrive/request" in topics and "/evadrive/trace" not in topics
