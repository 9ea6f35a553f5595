"""The runtime image, built from deploy/Dockerfile with podman and run for real.

The image is the Dockerfile's `prebuilt` target around the server this test run built
(target/release/evadrive-server), on a debian:bookworm-slim stand-in made from Debian's archive
by deploy/offline-base.sh (no registry is reachable here); the session fixture `image`
(conftest.py) builds it once for this module and test_kube_play.py. Each container runs as the
image's user, read-only, with every capability dropped, on the host network (the sandbox allows
no other). Skips, saying why, only where podman cannot run; EVADRIVE_REQUIRE_CONTAINER=1 (CI)
turns that skip into a failure.
"""
import json
import os
import shutil
import subprocess
import time
import urllib.parse
import urllib.request

import grpc
import pytest
import yaml

from harness.paths import ALERTS, BINARY, COMPOSE, ROOT

from harness import Server, free_port, health_pb2, health_pb2_grpc, planner_pb2, planner_pb2_grpc
from harness.scenes import demo_scenes, request, scene_arrays

# vfs storage, runc, cgroupfs and explicit rlimits: what this sandbox (no overlayfs in a user
# namespace, no CAP_SYS_RESOURCE, a hybrid cgroup layout crun rejects) lets podman use.
PODMAN = ["podman", "--storage-driver", "vfs"]
RUN = ["--runtime", "runc", "--cgroup-manager", "cgroupfs", "run", "--network", "host",
       "--ulimit", "nofile=10000:10000", "--ulimit", "nproc=1000:1000"]
MAX_IMAGE_BYTES = 100 * 10**6


def podman(*args, check=True, timeout=300):
    out = subprocess.run([*PODMAN, *args], capture_output=True, text=True, timeout=timeout)
    if check:
        assert out.returncode == 0, f"podman {' '.join(args)}: {out.stdout}{out.stderr}"
    return out


class Container:
    """One detached container of the image on free host ports; removed on close."""

    def __init__(self, image, *extra, env=None):
        self.port, self.metrics_port = free_port(), free_port()
        self.addr = f"127.0.0.1:{self.port}"
        envs = {"EVADRIVE_ADDR": self.addr, "EVADRIVE_METRICS_ADDR": f"127.0.0.1:{self.metrics_port}",
                **(env or {})}
        flags = [f for k, v in envs.items() for f in ("-e", f"{k}={v}")]
        self.started = time.monotonic()
        self.id = podman(*RUN, "-d", "--read-only", "--cap-drop", "ALL", "--security-opt", "no-new-privileges",
                         *flags, *extra, image).stdout.strip()
        self.channel = grpc.insecure_channel(self.addr)
        self.planner = planner_pb2_grpc.PlannerStub(self.channel)
        self.health = health_pb2_grpc.HealthStub(self.channel)

    def state(self):
        return json.loads(podman("inspect", self.id).stdout)[0]

    def logs(self):
        out = podman("logs", self.id, check=False)
        return out.stdout + out.stderr

    def wait_serving(self, timeout=60):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            assert self.state()["State"]["Running"], f"container exited: {self.logs()[-3000:]}"
            try:
                st = self.health.Check(health_pb2.HealthCheckRequest(service=""), timeout=1).status
                if st == health_pb2.HealthCheckResponse.SERVING:
                    return time.monotonic() - self.started
            except grpc.RpcError:
                pass
            time.sleep(0.05)
        raise TimeoutError(self.logs()[-3000:])

    def wait_exit(self, timeout=60):
        out = podman("wait", self.id, timeout=timeout)
        return int(out.stdout.strip())

    def close(self):
        self.channel.close()
        podman("rm", "-f", "-t", "0", self.id, check=False)


@pytest.fixture(scope="module")
def container(image):
    c = Container(image)
    c.serving_after_s = c.wait_serving()
    print(f"\ncontainer start to SERVING: {c.serving_after_s:.2f} s")
    yield c
    c.close()


def _scene_request(i=0, **kw):
    return request(*scene_arrays(demo_scenes(), i), preset=planner_pb2.PRESET_BALANCED, k=2, seed=7 + i, **kw)


def test_image_is_small(image):
    size = int(podman("image", "inspect", "--format", "{{.Size}}", image).stdout.strip())
    print(f"\nimage {image}: {size / 1e6:.1f} MB; server binary {BINARY.stat().st_size / 1e6:.1f} MB")
    assert size <= MAX_IMAGE_BYTES, f"{size / 1e6:.1f} MB"


def test_runs_non_root_read_only_without_capabilities(container):
    st = container.state()
    assert st["Config"]["User"] == "10001:10001"
    assert st["HostConfig"]["ReadonlyRootfs"] is True
    assert not st["HostConfig"].get("CapAdd")
    status = podman("exec", container.id, "cat", "/proc/1/status").stdout
    fields = dict(line.split(":\t", 1) for line in status.splitlines() if ":\t" in line)
    assert fields["Uid"].split()[:2] == ["10001", "10001"], fields["Uid"]
    for cap in ("CapEff", "CapPrm", "CapBnd"):
        assert int(fields[cap], 16) == 0, (cap, fields[cap])
    touch = podman("exec", container.id, "touch", "/usr/local/bin/x", check=False)
    assert touch.returncode != 0 and "Read-only file system" in touch.stderr, touch


def test_healthcheck_reports_healthy(container):
    # The image's own HEALTHCHECK (evadrive-server probe), as the engine runs it.
    out = podman("healthcheck", "run", container.id, check=False)
    assert out.returncode == 0, out.stdout + out.stderr
    probe = podman("exec", container.id, "/usr/local/bin/evadrive-server", "probe")
    assert "200" in probe.stdout and "SERVING" in probe.stdout, probe.stdout


def test_plan_through_the_container_matches_the_host_binary(container):
    host = Server("--backend", "cpu", model=None)
    try:
        for i in range(3):
            req = _scene_request(i, return_candidates=True)
            a, b = container.planner.Plan(req, timeout=30), host.planner.Plan(req, timeout=30)
            a.ClearField("timing"), b.ClearField("timing")
            assert a.SerializeToString(deterministic=True) == b.SerializeToString(deterministic=True)
    finally:
        host.stop()


def test_prometheus_scrapes_the_container(container, tmp_path):
    prometheus = shutil.which("prometheus")
    assert prometheus, "prometheus missing (Debian package prometheus)"
    # The Compose stack's scrape config and alert rules, its evadrive target pointed at the container.
    config = yaml.safe_load((COMPOSE / "prometheus.yml").read_text())
    (job,) = [j for j in config["scrape_configs"] if j["job_name"] == "evadrive"]
    job["static_configs"][0]["targets"] = [f"127.0.0.1:{container.metrics_port}"]
    web = free_port()
    (job_self,) = [j for j in config["scrape_configs"] if j["job_name"] == "prometheus"]
    job_self["static_configs"][0]["targets"] = [f"127.0.0.1:{web}"]
    (tmp_path / "rules").mkdir()
    shutil.copy(ALERTS, tmp_path / "rules" / "evadrive-alerts.yml")
    (tmp_path / "prometheus.yml").write_text(yaml.safe_dump(config))
    log = open(tmp_path / "prometheus.log", "w")
    proc = subprocess.Popen([prometheus, f"--config.file={tmp_path / 'prometheus.yml'}",
                             f"--storage.tsdb.path={tmp_path / 'data'}", f"--web.listen-address=127.0.0.1:{web}"],
                            stdout=log, stderr=subprocess.STDOUT, cwd=tmp_path)

    def query(q):
        url = f"http://127.0.0.1:{web}/api/v1/query?" + urllib.parse.urlencode({"query": q})
        with urllib.request.urlopen(url, timeout=5) as r:
            body = json.load(r)
        assert body["status"] == "success", body
        return [float(s["value"][1]) for s in body["data"]["result"]]

    def wait_for(q, ok, timeout=40):
        end, got = time.monotonic() + timeout, None
        while time.monotonic() < end:
            try:
                got = query(q)
                if ok(got):
                    return got
            except OSError:
                pass
            time.sleep(0.5)
        raise AssertionError(f"{q}: {got}; {(tmp_path / 'prometheus.log').read_text()[-2000:]}")

    try:
        wait_for('up{job="evadrive"}', lambda v: v == [1.0])
        before = wait_for("sum(evadrive_requests_total)", lambda v: len(v) == 1)[0]
        container.planner.Plan(_scene_request(), timeout=30)
        wait_for("sum(evadrive_requests_total)", lambda v: v and v[0] >= before + 1)
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/api/v1/rules", timeout=5) as r:
            groups = json.load(r)["data"]["groups"]
        names = {rule["name"] for g in groups for rule in g["rules"]}
        assert {"EvadriveHighErrorRate", "EvadriveHighLatencyP99", "EvadriveQueueSaturated"} <= names, names
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        log.close()


def test_a_mounted_model_is_served(image):
    paper = ROOT / "models" / "paper"
    c = Container(image, "-v", f"{paper}:/models/paper:ro", env={"EVADRIVE_MODEL": "/models/paper"})
    try:
        c.wait_serving()
        info = c.planner.ModelInfo(planner_pb2.ModelInfoRequest(), timeout=10)
        want = json.loads((paper / "manifest.json").read_text())
        assert info.name == want["name"] == "paper", info.name
    finally:
        c.close()


def test_a_corrupt_model_exits_non_zero_with_the_loader_message_in_json(image, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(ROOT / "models" / "tiny", bad)
    (bad / "actor.safetensors").write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{broken}")
    os.chmod(bad, 0o755)
    for f in bad.iterdir():
        os.chmod(f, 0o644)
    c = Container(image, "-v", f"{bad}:/models/bad:ro", env={"EVADRIVE_MODEL": "/models/bad"})
    try:
        assert c.wait_exit() != 0
        lines = [json.loads(line) for line in c.logs().splitlines() if line.startswith("{")]
        failed = [r for r in lines if r.get("level") == "ERROR"]
        assert failed, c.logs()
        message = json.dumps(failed[-1])
        assert "actor.safetensors" in message, message
    finally:
        c.close()


def test_podman_stop_drains_in_flight_requests(image):
    c = Container(image, env={"EVADRIVE_MAX_QUEUE": "4096"})
    try:
        c.wait_serving()
        # Fewer calls than the server's 256 streams per connection, so all are sent at once.
        n = 240
        reqs = [request(*scene_arrays(demo_scenes(), i % 8), preset=planner_pb2.PRESET_BALANCED, k=4, seed=i, request_id=str(i))
                for i in range(n)]
        calls = [c.planner.Plan.future(r, timeout=120) for r in reqs]
        time.sleep(0.05)
        in_flight = sum(not f.done() for f in calls)
        assert in_flight > 0, "everything was answered before the stop: the test proves nothing"
        podman("stop", "-t", "60", c.id, timeout=120)
        answered, refused = [], []
        for f in calls:
            try:
                answered.append(f.result().request_id)
            except grpc.RpcError as e:
                refused.append((e.code(), e.details()))
        code = c.wait_exit()
        logs = c.logs()
        assert code == 0, logs[-3000:]
        assert '"stopped"' in logs, logs[-3000:]
        # Every call was admitted before SIGTERM, so every one is answered: none cut off or lost.
        assert not refused, refused[:5]
        assert sorted(answered, key=int) == [str(i) for i in range(n)]
        print(f"\ndrain: {in_flight} of {n} calls in flight at SIGTERM, all answered, exit 0")
    finally:
        c.close()
