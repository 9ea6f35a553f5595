"""KServe v2 over HTTP/JSON (--http-addr): tritonclient.http unchanged, JSON and binary tensors,
equal bit for bit to the gRPC KServe answer; every bad-input class of the gRPC KServe tests with
the protocol's HTTP codes; framing errors and oversized bodies. The README's lines are
test_kserve_http_readme.py; the token, TLS, recording, overload, deadlines and SIGTERM
test_kserve_http_serving.py."""
import gzip
import http.client
import json
import subprocess
import zlib

import numpy as np
import pytest

from harness import Server
from harness.kserve_http import OUTPUTS, batch, call, grpc_answer, http_client, http_inputs, infer_json, post, same


@pytest.fixture(scope="module")
def hserver():
    s = Server(http=True)
    yield s
    assert s.stop() == 0, s.logs()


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
