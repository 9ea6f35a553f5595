"""KServe v2 over HTTP (--http-addr) as a served endpoint: the bearer token, TLS with the gRPC
certificate, recording like gRPC requests, and overload (503), deadlines (504) and SIGTERM."""
import concurrent.futures as cf
import glob
import http.client
import json
import signal
import ssl
import subprocess
import time

import numpy as np
import pytest

from harness import Server
from harness.kserve_http import batch, call, http_client, http_inputs, infer_json


def test_bearer_token_guards_everything_but_health():
    import tritonclient.http as th
    from tritonclient.utils import InferenceServerException

    s = Server("--auth-token", "s3cret", http=True)
    try:
        doc = json.dumps(infer_json(batch(scenes=(0,))[:3])).encode()
        for path in ["/v2/health/live", "/v2/health/ready"]:
            assert call(s.http_addr, "GET", path)[0] == 200
        for auth in [None, "Bearer nope", "Bearer s3cret2", "s3cret", "Basic czNjcmV0"]:
            hdrs = {"Authorization": auth} if auth else {}
            for method, path, body in [("GET", "/v2", b""), ("GET", "/v2/models/evadrive", b""),
                                       ("GET", "/v2/models/evadrive/ready", b""),
                                       ("POST", "/v2/models/evadrive/infer", doc)]:
                st, h, answer = call(s.http_addr, method, path, body, hdrs)
                assert st == 401 and h["www-authenticate"] == "Bearer", (auth, path)
                assert "bearer token" in json.loads(answer)["error"]
        ok = {"Authorization": "Bearer s3cret"}
        assert call(s.http_addr, "GET", "/v2/models/evadrive", b"", ok)[0] == 200
        st, _, answer = call(s.http_addr, "POST", "/v2/models/evadrive/infer", doc, ok)
        assert st == 200 and json.loads(answer)["outputs"], answer
        c = http_client(s)
        assert c.is_server_ready()
        with pytest.raises(InferenceServerException) as e:
            c.infer("evadrive", http_inputs(batch(scenes=(0,))[:3], True))
        assert e.value.status() == "401"
        res = c.infer("evadrive", http_inputs(batch(scenes=(0,))[:3], True), headers=ok)
        assert res.as_numpy("trajectory").shape[0] == 1
    finally:
        assert s.stop() == 0, s.logs()


def test_tls_with_the_grpc_certificate(tmp_path):
    key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key),
                    "-out", str(cert), "-days", "1", "-subj", "/CN=localhost",
                    "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"], check=True, capture_output=True)
    s = Server("--tls-cert", str(cert), "--tls-key", str(key), wait_ready=False, http=True)
    try:
        ctx = ssl.create_default_context(cafile=str(cert))
        deadline = time.time() + 60
        while True:
            try:
                if call(s.http_addr, "GET", "/v2/health/ready", tls_context=ctx)[0] == 200:
                    break
            except OSError:
                pass
            assert time.time() < deadline and s.proc.poll() is None, s.logs()
            time.sleep(0.05)
        st, _, answer = call(s.http_addr, "POST", "/v2/models/evadrive/infer",
                             json.dumps(infer_json(batch(scenes=(0,))[:3])).encode(), tls_context=ctx)
        assert st == 200 and json.loads(answer)["outputs"]
        with pytest.raises((OSError, http.client.HTTPException)):   # plaintext gets nothing
            call(s.http_addr, "GET", "/v2/health/ready")
    finally:
        assert s.stop() == 0, s.logs()


def test_http_requests_are_recorded_like_grpc_ones(tmp_path):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    s = Server("--record", str(tmp_path), http=True)
    try:
        tensors = batch(scenes=(1,))
        res = http_client(s).infer("evadrive", http_inputs(tensors, True), request_id="http-1")
    finally:
        assert s.stop() == 0, s.logs()
    msgs = []
    for f in sorted(glob.glob(str(tmp_path / "*.mcap"))):
        with open(f, "rb") as fh:
            msgs += [(ch.topic, m.sequence, msg) for _, ch, m, msg in
                     make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages()]
    (seq, req), = [(q, m) for t, q, m in msgs if t == "/evadrive/request" and m.request_id == "http-1"]
    assert req.scene.image_features.data == tensors[2][1][0].astype("<f4").tobytes()
    assert req.iterations == 1 and req.seed == 5
    resp = next(m for t, q, m in msgs if t == "/evadrive/response" and q == seq)
    traj = np.array([[p.x, p.y, p.heading] for p in resp.trajectory.poses], np.float32)
    assert traj.tobytes() == res.as_numpy("trajectory")[0].tobytes()
    scene = next(m for t, q, m in msgs if t == "/evadrive/scene" and q == seq)
    meta = {kv.key: kv.value for e in scene.entities for kv in e.metadata}
    assert meta["api"] == "kserve_http"


PAPER = batch("paper", scenes=(0,))[:3]


def paper_doc(k=4, seed=0, timeout_us=None):
    """(body, headers): a paper scene, its image features as binary tensor data."""
    doc = infer_json(PAPER[:2])
    img = PAPER[2][1]
    doc["inputs"] += [{"name": "image_features", "datatype": "FP32", "shape": list(img.shape),
                       "parameters": {"binary_data_size": img.nbytes}},
                      {"name": "iterations", "datatype": "INT32", "shape": [1], "data": [k]},
                      {"name": "seed", "datatype": "UINT64", "shape": [1], "data": [seed]}]
    doc["outputs"] = [{"name": "trajectory", "parameters": {"binary_data": True}}]
    if timeout_us:
        doc["parameters"] = {"timeout": timeout_us}
    header = json.dumps(doc).encode()
    return header + img.tobytes(), {"Inference-Header-Content-Length": str(len(header))}


def test_overload_deadline_and_sigterm_over_http():
    """Queue full: 503 (Triton answers UNAVAILABLE for it); a deadline passed in the queue:
    504; SIGTERM: the port stops accepting, admitted requests are answered, exit 0."""
    s = Server("--max-queue", "3", "--max-batch", "1", model=Server.paper_model(), http=True)
    infer = lambda doc: call(s.http_addr, "POST", "/v2/models/evadrive/infer", *doc)
    stopped = False
    try:
        with cf.ThreadPoolExecutor(12) as ex:
            results = list(ex.map(infer, [paper_doc(seed=i) for i in range(12)]))
        codes = [r[0] for r in results]
        assert set(codes) == {200, 503}, codes
        assert "queue full" in json.loads(next(r[2] for r in results if r[0] == 503))["error"]
        assert s.metric("evadrive_requests_total", api="kserve_http", code="RESOURCE_EXHAUSTED") == codes.count(503)

        with cf.ThreadPoolExecutor(3) as ex:
            slow = [ex.submit(infer, paper_doc(seed=i)) for i in range(2)]
            time.sleep(0.1)
            st, _, answer = infer(paper_doc(seed=9, timeout_us=1000))
            assert st == 504 and "deadline" in json.loads(answer)["error"], answer
            assert all(f.result()[0] == 200 for f in slow)

        with cf.ThreadPoolExecutor(3) as ex:
            futs = [ex.submit(infer, paper_doc(k=2, seed=i)) for i in range(3)]
            time.sleep(0.3)
            s.proc.send_signal(signal.SIGTERM)
            stopped = True
            results = [f.result() for f in futs]
        assert s.proc.wait(timeout=60) == 0, s.logs()
        codes = [r[0] for r in results]
        assert 200 in codes and set(codes) <= {200, 503}, codes
        with pytest.raises(OSError):                                # the port is closed
            call(s.http_addr, "GET", "/v2/health/live")
    finally:
        if not stopped:
            s.stop()
        s.channel.close()
