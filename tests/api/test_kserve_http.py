"""KServe v2 over HTTP/JSON (--http-addr): tritonclient.http unchanged, JSON and binary tensors,
equal bit for bit to the gRPC KServe answer; the README's curl lines; every bad-input class of
the gRPC KServe tests with the protocol's HTTP codes; oversized bodies; the token, TLS,
metrics, recording, overload, deadlines and SIGTERM."""
import concurrent.futures as cf
import glob
import gzip
import http.client
import json
import os
import re
import signal
import ssl
import subprocess
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

from harness import ROOT, Server
from harness.scenes import golden, scene_arrays

OUTPUTS = ["trajectory", "final_index", "final_rewards", "candidates", "rewards", "pareto_rank",
           "crowding_distance"]


@pytest.fixture(scope="module")
def hserver():
    s = Server(http=True)
    yield s
    assert s.stop() == 0, s.logs()


def batch(config="tiny", scenes=(0, 1, 2)):
    """[(name, array, datatype)] of a batch of golden scenes with every optional input."""
    g = golden(config)
    arrays = [scene_arrays(g, s) for s in scenes]
    ego, hist, img = [np.stack([a[i] for a in arrays]).astype(np.float32) for i in range(3)]
    n = len(scenes)
    prefs = np.array([[0.4, 0.2, 0.1, 0.2, 0.1], [0.2] * 5, [0.1, 0.2, 0.4, 0.1, 0.2]] * n, np.float32)[:n]
    return [("ego_status", ego, "FP32"), ("history", hist, "FP32"), ("image_features", img, "FP32"),
            ("preference", prefs, "FP32"), ("iterations", np.array([1, 2, 4] * n, np.int32)[:n], "INT32"),
            ("guidance", np.array([2, 0, 3] * n, np.int32)[:n], "INT32"),
            ("seed", np.array([5, 6, 2**63 + 7] * n, np.uint64)[:n], "UINT64")]


def grpc_answer(s, tensors):
    import tritonclient.grpc as tg
    inputs = []
    for name, arr, dt in tensors:
        t = tg.InferInput(name, list(arr.shape), dt)
        t.set_data_from_numpy(arr)
        inputs.append(t)
    res = tg.InferenceServerClient(s.addr).infer("evadrive", inputs)
    return {n: res.as_numpy(n) for n in OUTPUTS}


def http_client(s, **kw):
    import tritonclient.http as th
    return th.InferenceServerClient(s.http_addr, **kw)


def http_inputs(tensors, binary):
    import tritonclient.http as th
    out = []
    for i, (name, arr, dt) in enumerate(tensors):
        t = th.InferInput(name, list(arr.shape), dt)
        t.set_data_from_numpy(arr, binary_data=binary if isinstance(binary, bool) else binary(i))
        out.append(t)
    return out


def same(a, b):
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def test_tritonclient_http_json_and_binary_equal_grpc_bit_for_bit(hserver):
    import tritonclient.http as th
    c = http_client(hserver)
    assert c.is_server_live() and c.is_server_ready() and c.is_model_ready("evadrive")

    meta = c.get_model_metadata("evadrive")
    import tritonclient.grpc as tg
    gmeta = tg.InferenceServerClient(hserver.addr).get_model_metadata("evadrive", as_json=True)
    assert [(i["name"], i["datatype"], [int(d) for d in i["shape"]]) for i in meta["inputs"]] == \
        [(i["name"], i["datatype"], [int(d) for d in i["shape"]]) for i in gmeta["inputs"]]
    assert [o["name"] for o in meta["outputs"]] == OUTPUTS and meta["versions"] == gmeta["versions"]
    version = meta["versions"][0]
    assert c.is_model_ready("evadrive", model_version=version)
    assert "binary_tensor_data" in c.get_server_metadata()["extensions"]

    tensors = batch()
    want = grpc_answer(hserver, tensors)
    assert np.isinf(want["crowding_distance"]).any()          # +inf travels in JSON too
    # Binary in and out (tritonclient's defaults: no outputs named -> binary_data_output).
    res = c.infer("evadrive", http_inputs(tensors, True), request_id="b1")
    assert res.get_response()["id"] == "b1"
    for n in OUTPUTS:
        assert same(res.as_numpy(n), want[n]), n
    # JSON in and out.
    res = c.infer("evadrive", http_inputs(tensors, False),
                  outputs=[th.InferRequestedOutput(n, binary_data=False) for n in OUTPUTS])
    assert all("data" in o for o in res.get_response()["outputs"])
    for n in OUTPUTS:
        assert same(res.as_numpy(n), want[n]), n
    # Mixed, a subset in the order asked, gzip and deflate request bodies.
    for algo in ["gzip", "deflate"]:
        res = c.infer("evadrive", http_inputs(tensors, lambda i: i % 2 == 0),
                      outputs=[th.InferRequestedOutput("rewards", binary_data=False),
                               th.InferRequestedOutput("trajectory", binary_data=True)],
                      request_compression_algorithm=algo)
        assert [o["name"] for o in res.get_response()["outputs"]] == ["rewards", "trajectory"]
        assert same(res.as_numpy("rewards"), want["rewards"])
        assert same(res.as_numpy("trajectory"), want["trajectory"])
    # The versioned path; the answer names the version that planned it.
    res = c.infer("evadrive", http_inputs(tensors, True), model_version=version)
    assert same(res.as_numpy("candidates"), want["candidates"])
    assert res.get_response()["model_version"] == version
    # Metrics: one series per API.
    assert hserver.metric("evadrive_requests_total", api="kserve_http", code="OK") >= 3 * 5
    assert hserver.metric("evadrive_request_duration_seconds_count", api="kserve_http", iterations="4") >= 5


def call(addr, method, path, body=b"", headers=None, tls_context=None):
    """(status, headers with lower-case names, body) of one request on a fresh connection."""
    host, port = addr.rsplit(":", 1)
    conn = (http.client.HTTPSConnection(host, int(port), context=tls_context, timeout=30) if tls_context
            else http.client.HTTPConnection(host, int(port), timeout=30))
    try:
        conn.request(method, path, body=body, headers=headers or {})
        r = conn.getresponse()
        return r.status, {k.lower(): v for k, v in r.getheaders()}, r.read()
    finally:
        conn.close()


def infer_json(tensors, **extra):
    return {"inputs": [{"name": n, "datatype": dt, "shape": list(a.shape), "data": a.ravel().tolist()}
                       for n, a, dt in tensors], **extra}


def post(s, doc, path="/v2/models/evadrive/infer", headers=None, raw=None):
    body = raw if raw is not None else json.dumps(doc).encode()
    return call(s.http_addr, "POST", path, body, {"Content-Type": "application/json", **(headers or {})})


def readme_section():
    text = (ROOT / "README.md").read_text()
    m = re.search(r"^## From any language\n(.*?)(?=^## )", text, re.S | re.M)
    assert m, "README.md has no '## From any language' section"
    return m.group(1)


def readme_blocks():
    """The section's indented shell blocks, each a list of lines."""
    blocks, cur = [], None
    for line in readme_section().splitlines():
        if line.startswith("    "):
            cur = cur if cur is not None else []
            cur.append(line[4:])
        elif line.strip() and cur is not None:
            blocks.append(cur)
            cur = None
    return blocks + ([cur] if cur else [])


def test_the_readme_curl_lines_work_as_written():
    """The README's shell lines, run by bash as written, against the embedded demo model (what
    the README's server serves), with only the address swapped; the answer is the gRPC one."""
    (block,) = [b for b in readme_blocks() if any(l.startswith("curl ") for l in b)]
    script = "\n".join(l for l in block if not l.startswith("cargo "))
    assert "curl" in script and "/infer" in script, script
    s = Server(model=None, http=True)
    try:
        out = subprocess.run(["bash", "-euo", "pipefail", "-c", script.replace("127.0.0.1:8000", s.http_addr)],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        docs, text, at = [], out.stdout, 0
        while text[at:].strip():                         # curl's answers follow one another
            doc, at = json.JSONDecoder().raw_decode(text, at + len(text[at:]) - len(text[at:].lstrip()))
            docs.append(doc)
        meta, answer = docs[0], docs[-1]
        assert meta["name"] == "evadrive" and meta["inputs"][0]["name"] == "ego_status"
        # The same request over gRPC.
        sent = json.loads(re.search(r"<<EOF\n(.*?)\nEOF", script, re.S).group(1)
                          .replace("$(printf '0,%.0s' {1..1023})0", ",".join(["0"] * 1024)))
        tensors = [(i["name"], np.array(i["data"], {"FP32": np.float32, "INT32": np.int32}[i["datatype"]])
                    .reshape(i["shape"]), i["datatype"]) for i in sent["inputs"]]
        want = grpc_answer(s, tensors)
        got = {o["name"]: np.array(o["data"], np.float32).reshape(o["shape"]) for o in answer["outputs"]}
        assert set(got) == {o["name"] for o in sent["outputs"]}
        for n, a in got.items():
            assert same(a, want[n]), n
    finally:
        assert s.stop() == 0, s.logs()


def test_the_readme_python_and_grpcurl_lines_work_as_written():
    """The section's Python line (the client package, installed editable in .venv; the fresh
    `pip install` is tested in tests/tools/test_python_package.py) and grpcurl line, run as
    written with only the address swapped, against the embedded demo model."""
    import sys
    (block,) = [b for b in readme_blocks() if any(l.startswith("grpcurl ") for l in b)]
    assert block[0] == "pip install ./client/python"
    s = Server(model=None)
    try:
        venv = Path(sys.executable).parent
        script = "\n".join(block[1:]).replace("127.0.0.1:50051", s.addr)
        env = {**os.environ, "PATH": f"{venv}:{os.environ['PATH']}"}
        out = subprocess.run(["bash", "-euo", "pipefail", "-c", script], capture_output=True, text=True,
                             timeout=60, env=env)
        assert out.returncode == 0, out.stderr
        traj_text, info_text = out.stdout.split("{", 1)
        traj = np.array([float(x) for x in re.findall(r"-?\d+\.\d*(?:e[-+]?\d+)?", traj_text)])
        info = json.loads("{" + info_text)
        assert info["name"] == "demo" and info["modelVersion"].startswith("sha256-")
        assert traj.size == 3 * info["nPoses"] and np.isfinite(traj).all() and np.abs(traj).max() > 0.1
    finally:
        assert s.stop() == 0, s.logs()


# Every bad-input class of the gRPC KServe tests (test_clients, test_hostile), and those only
# HTTP has: (how to break a good JSON request, HTTP status, text the error names).
def _set_input(name, **kv):
    def f(doc):
        next(i for i in doc["inputs"] if i["name"] == name).update(kv)
    return f


def _drop_input(name):
    return lambda doc: doc.__setitem__("inputs", [i for i in doc["inputs"] if i["name"] != name])


BAD = {
    "wrong shape": (_set_input("ego_status", shape=[1, 3], data=[0, 0, 0]), 400, "ego_status"),
    "unknown input": (lambda d: d["inputs"].append({"name": "speed", "datatype": "FP32", "shape": [1], "data": [1]}),
                      400, "unknown input"),
    "input given twice": (lambda d: d["inputs"].append(dict(d["inputs"][0])), 400, "given twice"),
    "missing input": (_drop_input("history"), 400, "history is missing"),
    "wrong datatype": (_set_input("ego_status", datatype="FP64"), 400, "datatype FP64"),
    "FP16 as JSON": (_set_input("image_features", datatype="FP16"), 400, "FP16"),
    "too few values": (_set_input("history", data=[0.0]), 400, "history"),
    "a string in the data": (_set_input("history", data=["x"] * 9), 400, "inputs[history].data"),
    "a fraction for an integer": (lambda d: d["inputs"].append(
        {"name": "iterations", "datatype": "INT32", "shape": [1], "data": [1.5]}), 400, "INT32"),
    "iterations out of range": (lambda d: d["inputs"].append(
        {"name": "iterations", "datatype": "INT32", "shape": [1], "data": [9]}), 400, "iterations"),
    "negative preference": (lambda d: d["inputs"].append(
        {"name": "preference", "datatype": "FP32", "shape": [1, 5], "data": [-1, 1, 1, 1, 1]}), 400, "negative"),
    "batch over the limit": (_set_input("ego_status", shape=[1000, 8]), 400, "batch"),
    "unknown output": (lambda d: d.__setitem__("outputs", [{"name": "plan"}]), 400, "unknown output"),
    "output asked twice": (lambda d: d.__setitem__("outputs", [{"name": "candidates"}] * 400), 400, "more than once"),
    "id past the cap": (lambda d: d.__setitem__("id", "x" * 100_000), 400, "at most 256"),
    "no inputs field": (lambda d: d.pop("inputs"), 400, "inputs"),
    "neither data nor binary": (_set_input("history", data=None), 400, "neither data"),
    "binary size past the body": (_set_input("history", data=None, parameters={"binary_data_size": 36}), 400,
                                  "binary_data_size"),
    "shared memory": (_set_input("history", parameters={"shared_memory_region": "r"}), 400, "shared memory"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_inputs_get_the_protocols_status_and_name_the_field(hserver, case):
    edit, status, text = BAD[case]
    doc = infer_json(batch(scenes=(0,))[:3])
    edit(doc)
    before = hserver.metric("evadrive_requests_total", api="kserve_http", code="INVALID_ARGUMENT")
    st, hdrs, body = post(hserver, doc)
    assert st == status, body[:300]
    assert hdrs["content-type"] == "application/json"
    err = json.loads(body)["error"]
    assert text in err and len(err) < 1000, err
    assert hserver.metric("evadrive_requests_total", api="kserve_http", code="INVALID_ARGUMENT") == before + 1


def test_http_framing_errors(hserver):
    good = json.dumps(infer_json(batch(scenes=(0,))[:3])).encode()
    cases = [
        (good[:-5], {}, 400, "not a KServe v2 inference request"),                # not JSON
        (b"\xff\xfe" + good, {}, 400, "request"),                                # not UTF-8
        (good, {"Inference-Header-Content-Length": str(len(good) + 1)}, 400, "Inference-Header-Content-Length"),
        (good, {"Inference-Header-Content-Length": "-3"}, 400, "Inference-Header-Content-Length"),
        (good + b"\0" * 8, {"Inference-Header-Content-Length": str(len(good))}, 400, "8 bytes past"),
        (good, {"Content-Encoding": "br"}, 400, "Content-Encoding"),
        (b"\x1f\x8bnot gzip", {"Content-Encoding": "gzip"}, 400, "does not decode"),
    ]
    for body, headers, status, text in cases:
        st, _, answer = post(hserver, None, raw=body, headers=headers)
        assert st == status and text in json.loads(answer)["error"], (headers, answer)
    # A non-finite value in binary data.
    tensors = batch(scenes=(0,))[:3]
    doc = infer_json(tensors)
    hist = tensors[1][1].copy()
    hist.flat[4] = np.nan
    doc["inputs"][1].pop("data")
    doc["inputs"][1]["parameters"] = {"binary_data_size": hist.nbytes}
    header = json.dumps(doc).encode()
    st, _, answer = post(hserver, None, raw=header + hist.tobytes(),
                         headers={"Inference-Header-Content-Length": str(len(header))})
    assert st == 400 and "element 4 is NaN" in json.loads(answer)["error"], answer
    # Paths and methods.
    st, _, answer = call(hserver.http_addr, "GET", "/v2/models/evadrive/plan")
    assert st == 404 and "error" in json.loads(answer)
    st, _, _ = call(hserver.http_addr, "GET", "/v2/models/evadrive/infer")
    assert st == 405
    st, _, answer = call(hserver.http_addr, "GET", "/v2/models/nope")
    assert st == 404 and "nope" in json.loads(answer)["error"]
    st, _, _ = call(hserver.http_addr, "GET", "/v2/models/nope/ready")
    assert st == 404


def test_tritonclient_http_errors_mirror_the_grpc_ones(hserver):
    """test_clients' and test_hostile's KServe refusals, through tritonclient.http."""
    import tritonclient.http as th
    from tritonclient.utils import InferenceServerException

    c = http_client(hserver)
    t = th.InferInput("ego_status", [1, 3], "FP32")
    t.set_data_from_numpy(np.zeros((1, 3), np.float32))
    with pytest.raises(InferenceServerException) as e:
        c.infer("evadrive", [t])
    assert e.value.status() == "400" and "ego_status" in e.value.message()
    with pytest.raises(InferenceServerException) as e:
        c.infer("nope", [t])
    assert e.value.status() == "404"
    t = th.InferInput("ego_status", [1, 8], "FP32")
    t.set_data_from_numpy(np.zeros((1, 8), np.float32))
    with pytest.raises(InferenceServerException) as e:             # inside the limit, past the id cap
        c.infer("evadrive", [t], request_id="x" * 100_000)
    assert e.value.status() == "400" and "at most 256" in e.value.message() and len(e.value.message()) < 1000
    with pytest.raises(InferenceServerException) as e:             # in the path: hyper's 414 URI Too Long
        c.infer("m" * 100_000, [t])
    assert e.value.status() == "414" and len(e.value.message()) < 1000
    with pytest.raises(InferenceServerException) as e:             # a URI hyper takes, past the name cap
        c.infer("m" * 1000, [t])
    assert e.value.status() == "400" and "at most 256" in e.value.message() and len(e.value.message()) < 1000
    with pytest.raises(InferenceServerException) as e:             # an unknown name is echoed shortened
        c.infer("m" * 250, [t])
    assert e.value.status() == "404" and "(250 bytes)" in e.value.message() and len(e.value.message()) < 400
    inputs = http_inputs(batch(scenes=(0,))[:3], True)
    with pytest.raises(InferenceServerException) as e:
        c.infer("evadrive", inputs, outputs=[th.InferRequestedOutput("candidates") for _ in range(400)])
    assert e.value.status() == "400" and "more than once" in e.value.message()
    one = c.infer("evadrive", inputs, outputs=[th.InferRequestedOutput("candidates"),
                                               th.InferRequestedOutput("trajectory")])
    assert one.as_numpy("candidates").shape[0] == 1 and one.as_numpy("trajectory").shape[0] == 1


def test_an_oversized_body_is_413_and_the_server_keeps_serving(hserver, tmp_path):
    import tritonclient.http as th
    from tritonclient.utils import InferenceServerException

    c = http_client(hserver)
    inputs = http_inputs(batch(scenes=(0,))[:3], True)
    with pytest.raises(InferenceServerException) as e:             # past the message limit (1 MiB here)
        c.infer("evadrive", inputs, request_id="x" * (4 << 20))
    assert e.value.status() == "413" and "exceeds the limit" in e.value.message() and len(e.value.message()) < 1000
    assert c.infer("evadrive", inputs).as_numpy("trajectory").shape[0] == 1  # the same client goes on
    # curl waits on Expect: 100-continue for a large body: answered at once.
    big = tmp_path / "big.json"
    big.write_bytes(b" " * (3 << 20))
    out = subprocess.run(["curl", "-s", "-o", "/dev/null", "-w", "%{http_code}", "--data-binary", f"@{big}",
                          f"http://{hserver.http_addr}/v2/models/evadrive/infer"],
                         capture_output=True, text=True, timeout=30)
    assert out.stdout == "413", out
    # Chunked, with no length up front.
    host, port = hserver.http_addr.split(":")
    conn = http.client.HTTPConnection(host, int(port), timeout=30)
    conn.request("POST", "/v2/models/evadrive/infer", body=iter([b" " * (1 << 20)] * 3), encode_chunked=True)
    assert conn.getresponse().status == 413
    conn.close()
    # A small gzip body that inflates past the limit.
    st, _, answer = post(hserver, None, raw=gzip.compress(b" " * (8 << 20)), headers={"Content-Encoding": "gzip"})
    assert st == 413, answer
    st, _, answer = post(hserver, None, raw=zlib.compress(b" " * (8 << 20)), headers={"Content-Encoding": "deflate"})
    assert st == 413, answer
    assert hserver.metric("evadrive_requests_total", api="kserve_http", code="OUT_OF_RANGE") >= 5
    assert c.is_server_ready() and c.infer("evadrive", inputs).as_numpy("trajectory").shape[0] == 1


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
