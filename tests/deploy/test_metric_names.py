"""Every metric the dashboard, the alert rules, the HPA and the prometheus-adapter rule name is
one the server really exports: start target/release/evadrive-server on loopback, make a few
Plan calls (iterations 1..4, plus one invalid request) so the labelled histograms and counters
have samples, scrape /metrics and compare metric names (histogram _bucket/_sum/_count and
counter _total are matched against the exported series as they are)."""
import json
import os
import re
import socket
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

import pytest
import yaml

from harness.paths import ALERTS, BINARY, DASHBOARD, K8S, ROOT

NAME = re.compile(r"(?<![A-Za-z0-9_:])(evadrive_[A-Za-z0-9_]+)")
# Series Prometheus itself makes, not the server.
PROMETHEUS_OWN = {"up"}
HISTOGRAM_SUFFIXES = ("_bucket", "_sum", "_count")


def referenced():
    """{metric name: [where]} over the dashboard, rules, PrometheusRule, HPA and adapter rule."""
    found = {}

    def add(text, where):
        for n in NAME.findall(text):
            found.setdefault(n, set()).add(where)

    dash = json.loads(DASHBOARD.read_text())
    for p in dash["panels"]:
        for t in p.get("targets", []):
            add(t["expr"], f"dashboard: {p['title']}")
    for v in dash["templating"]["list"]:
        if v["type"] == "query":
            add(v["definition"], f"dashboard variable {v['name']}")
    for g in yaml.safe_load(ALERTS.read_text())["groups"]:
        for r in g["rules"]:
            add(r["expr"], f"alert {r['alert']}")
            # Any other selector must be one Prometheus makes itself (up).
            assert set(re.findall(r"\b([a-z_:]+)\{", r["expr"])) <= set(NAME.findall(r["expr"])) | PROMETHEUS_OWN
    hpa = yaml.safe_load((K8S / "base" / "hpa.yaml").read_text())
    for m in hpa["spec"]["metrics"]:
        if m["type"] == "Pods":
            add(m["pods"]["metric"]["name"], "HPA")
    values = yaml.safe_load((K8S / "prometheus-adapter" / "values.yaml").read_text())
    for r in values["rules"]["custom"]:
        add(r["seriesQuery"], "adapter seriesQuery")
        add(r["name"]["as"], "adapter name")
    return found


def test_names_are_collected_from_every_source():
    where = {w.split(":")[0].split(" ")[0] for ws in referenced().values() for w in ws}
    assert {"dashboard", "alert", "HPA", "adapter"} <= where, where


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def scrape(port):
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
        return r.read().decode()


def exported(text):
    """Series names in the exposition (samples), and the family names of # TYPE lines."""
    names = set()
    for line in text.splitlines():
        if line.startswith("# TYPE "):
            names.add(line.split()[2])
        elif line and not line.startswith("#"):
            names.add(re.match(r"[A-Za-z_:][A-Za-z0-9_:]*", line).group(0))
    return names


def stub_modules():
    """Python stubs of proto/evadrive/v1/planner.proto (the harness's), or None without grpcio-tools."""
    try:
        import grpc  # noqa: F401
        import grpc_tools  # noqa: F401
    except ImportError:
        return None
    from harness import planner_pb2, planner_pb2_grpc
    return planner_pb2, planner_pb2_grpc


def make_calls(addr, model_dir):
    mods = stub_modules()
    if mods is None:
        return "grpcio/grpcio-tools not installed: only the warm-up's samples"
    import grpc
    pb, pb_grpc = mods
    m = json.loads((model_dir / "manifest.json").read_text())
    ego = [0.0] * m["d_ego"]
    ego[0], ego[4] = 1.0, 5.0
    history = [0.0] * (m["n_history"] * 3)
    img = pb.ImageFeatures(tokens=m["n_image_tokens"], channels=m["d_image"], dtype=pb.DTYPE_F32,
                           data=bytes(4 * m["n_image_tokens"] * m["d_image"]))
    scene = pb.Scene(ego_status=ego, history=history, image_features=img)
    with grpc.insecure_channel(addr, options=[("grpc.max_send_message_length", 64 << 20)]) as ch:
        grpc.channel_ready_future(ch).result(timeout=30)
        stub = pb_grpc.PlannerStub(ch)
        for k in range(1, m["max_iterations"] + 1):
            stub.Plan(pb.PlanRequest(scene=scene, iterations=k, seed=k), timeout=60)
        with pytest.raises(grpc.RpcError):  # an error code for evadrive_requests_total
            stub.Plan(pb.PlanRequest(scene=pb.Scene()), timeout=60)
    return "Plan at every iteration count and one INVALID_ARGUMENT"


@pytest.fixture(scope="module")
def metrics_text():
    if not BINARY.exists():
        pytest.skip(f"{BINARY.relative_to(ROOT)} not built (cargo build --release -p evadrive-server); "
                    "CI builds it before these tests")
    port, mport = free_port(), free_port()
    model = ROOT / "models" / "tiny"
    log = tempfile.NamedTemporaryFile(prefix="evadrive-deploy-", suffix=".log", delete=False)
    proc = subprocess.Popen([str(BINARY), "--addr", f"127.0.0.1:{port}", "--metrics-addr", f"127.0.0.1:{mport}",
                             "--model", str(model)], stdout=log, stderr=subprocess.STDOUT,
                            env={**os.environ, "RUST_LOG": "info"})
    try:
        # Ready once the warm-up batch ran (it is what makes health SERVING): batches observed.
        deadline, text = time.time() + 60, ""
        while time.time() < deadline:
            assert proc.poll() is None, Path(log.name).read_text()[-3000:]
            try:
                text = scrape(mport)
                if re.search(r"^evadrive_batch_size_count(\{[^}]*\})? [1-9]", text, re.M):
                    break
            except OSError:
                pass
            time.sleep(0.1)
        how = make_calls(f"127.0.0.1:{port}", model)
        text = scrape(mport)
        yield text, how
    finally:
        proc.terminate()
        assert proc.wait(timeout=60) == 0, Path(log.name).read_text()[-3000:]


def test_every_named_metric_is_exported(metrics_text):
    text, how = metrics_text
    have = exported(text)
    missing = {}
    for name, where in referenced().items():
        if name in have:
            continue
        base = name
        for suffix in HISTOGRAM_SUFFIXES:
            if name.endswith(suffix):
                base = name[: -len(suffix)]
        if base != name and base in have:  # a histogram family declared by # TYPE
            continue
        missing[name] = sorted(where)
    assert not missing, f"named but not exported ({how}): {missing}\nexported: {sorted(have)}"
