"""What the KServe-over-HTTP tests (test_kserve_http*.py) send and compare: golden batches as
KServe tensors, the same request over gRPC (tritonclient.grpc) and HTTP (tritonclient.http, or
raw http.client requests), and bit-for-bit equality of arrays."""
import http.client
import json

import numpy as np

from .scenes import golden, scene_arrays

OUTPUTS = ["trajectory", "final_index", "final_rewards", "candidates", "rewards", "pareto_rank",
           "crowding_distance"]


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
