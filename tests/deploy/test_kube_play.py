"""The Kubernetes manifests, run: `podman kube play` (Debian's podman, as test_container.py uses it)
of the Deployment that `kubectl kustomize` renders for deploy/k8s/base and for each overlay, and
of the KServe InferenceService's predictor (its PodSpec and container as a Deployment). Each is
played as one pod from the image the container tests build (conftest.py's `image`), one pod after
another. Each pod must start, become ready through the manifest's own probes, run read-only as the
manifest's user, plan through the port the Service names, and drain on stop with the calls in
flight answered.

Podman plays most of the pod as written: the securityContext (runAsUser/runAsGroup,
readOnlyRootFilesystem, capabilities, allowPrivilegeEscalation, seccompProfile), resources
(the cgroup CPU and memory limits), env (resourceFieldRef included), ConfigMap, PVC and emptyDir
volumes, initContainers. What it cannot play here, and what the test does instead, is listed in
STAND_INS and applied where the code says so; each test prints the ones its pod needed. Fields
with no meaning for one pod on one host (strategy, revisionHistoryLimit,
topologySpreadConstraints, automountServiceAccountToken, enableServiceLinks, the namespace)
podman ignores, and so does the test. The cluster objects beside the Deployment (Namespace,
Service, HPA, PDB, NetworkPolicy) have no podman counterpart: the Service is read for its
ports, the rest is checked by test_k8s.py.

Skips, saying why, only where podman cannot run; EVADRIVE_REQUIRE_CONTAINER=1 (CI) turns that
skip into a failure (conftest.require_podman, through the `image` fixture).
"""
import copy
import json
import math
import os
import re
import shutil
import subprocess
import threading
import time
import urllib.request
from collections import Counter
from datetime import datetime

import grpc
import numpy as np
import pytest
import yaml

from harness import free_port, health_pb2, health_pb2_grpc, planner_pb2, planner_pb2_grpc
from harness.deploy import load_all, tool
from harness.paths import DEPLOY, K8S, ROOT
from harness.scenes import random_request

# As test_container.py: vfs storage, runc and cgroupfs are what this sandbox lets podman use.
PODMAN = ["podman", "--storage-driver", "vfs", "--runtime", "runc", "--cgroup-manager", "cgroupfs"]
BASE = "docker.io/library/debian:bookworm-slim"
BUSYBOX = "docker.io/library/busybox:1.37"
MODEL_IMAGE = "localhost/evadrive-model-paper:test"
CATATONIT = "/usr/libexec/podman/catatonit"
# `kube play` has no --ulimit: the rlimits go through containers.conf. The sandbox refuses
# podman's default ones (raising nofile/nproc needs CAP_SYS_RESOURCE outside it).
CONTAINERS_CONF = '[containers]\ndefault_ulimits = ["nofile=10000:10000", "nproc=1000:1000"]\n'
# Cap on the manifests' startupProbe budget (2 minutes), to keep a broken pod from holding CI.
STARTUP_BUDGET_S = 60

STAND_INS = {
    "hostNetwork": "hostNetwork: true: the sandbox gives podman no bridge or slirp4netns network, "
                   "so the pod shares the host's",
    "ports": "containers' `ports` removed and every port renumbered to a free one (containerPort, "
             "env *_ADDR, probes alike): podman refuses port mappings on the host network, where the "
             "server binds host ports directly, and the manifest's 50051/9090 may be taken there",
    "replicas": "replicas: 1: podman 4.3 plays each replica as its own pod, which on the host network "
                "would bind the same ports",
    "restartPolicy": "restartPolicy: Never: under a Deployment's Always podman 4.3 reruns an init "
                     "container that exited 0 and never starts the pod; and a crash must fail the "
                     "test, not be restarted",
    "image": "images set to the ones this run built (what `kustomize edit set image` does for a "
             "cluster); imagePullPolicy IfNotPresent then pulls nothing",
    "grpc-probes": "podman 4.3 ignores `grpc:` probes (an exec livenessProbe becomes a healthcheck, a "
                   "grpc one nothing, and an exec readinessProbe nothing either): the test runs the "
                   "startupProbe, then the readinessProbe, as the kubelet does (grpc.health.v1 Check "
                   "of the probe's service on its port, from the node, within timeoutSeconds), "
                   f"polled faster than periodSeconds, the startup budget capped at {STARTUP_BUDGET_S} s",
    "preStop": "podman runs no lifecycle hooks: the test runs the preStop exec command in the "
               "container (podman exec) and checks the pod serves meanwhile, then stops it",
    "stop": "podman 4.3's `kube down` kills the containers at once (no SIGTERM handler runs: podman "
            "issue #22397, fixed by PR #22398 in 2024) and plays no terminationGracePeriodSeconds "
            "(stop timeout 10 s; PR #19914 added it later): the test stops the pod as the kubelet "
            "does, SIGTERM and the grace left after the preStop (`podman pod stop -t`), then "
            "`kube down` removes it",
    "emptyDir": "an emptyDir is renamed evadrive-test-<name> (mounts alike): podman 4.3 makes it a "
                "named volume of that name, which outlives the pod, and the test removes it after; "
                "renamed, that cannot be a volume of the host's",
    "configmap": "ConfigMap evadrive-model made from models/tiny with the overlay's own command "
                 "(kubectl create configmap --from-file, offline with --dry-run=client) and played "
                 "in the same file",
    "pvc": "the PVC is played (podman makes a volume of the claim's name); the model is copied onto "
           "the volume first, as the overlay says (podman volume import of models/paper)",
    "model-image": "the model image is the Dockerfile's `model` target, built here on a busybox:1.37 "
                   "stand-in (the offline debian base tagged as it: no registry; the initContainer "
                   "needs only sh and cp)",
    "kserve": "the InferenceService's predictor as a Deployment: its PodSpec fields and container "
              "(KServe's own fields dropped), the port KServe routes to (h2c) as the Service's",
}
# Fields of an InferenceService predictor that are KServe's, not the PodSpec's it inlines (as in
# test_k8s.py).
KSERVE_PREDICTOR_FIELDS = {"minReplicas", "maxReplicas", "scaleTarget", "scaleMetric", "scaleMetricType",
                           "containerConcurrency", "timeout", "canaryTrafficPercent", "logger", "batcher",
                           "labels", "annotations", "deploymentStrategy", "autoScaling", "model", "workerSpec"}
# The pods, one after another; the model each serves.
CASES = {"base": "demo", "overlays/model-configmap": "tiny", "overlays/model-image": "paper",
         "overlays/model-pvc": "paper", "kserve": "demo"}


class Podman:
    def __init__(self, conf):
        self.env = {**os.environ, "CONTAINERS_CONF": str(conf)}

    def __call__(self, *args, check=True, timeout=180):
        out = subprocess.run([*PODMAN, *args], env=self.env, capture_output=True, text=True, timeout=timeout)
        if check:
            assert out.returncode == 0, f"podman {' '.join(args)}: {out.stdout}{out.stderr}"
        return out

    def popen(self, *args):
        return subprocess.Popen([*PODMAN, *args], env=self.env, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)


@pytest.fixture(scope="module")
def podman(image, tmp_path_factory):
    # Podman runs (the `image` fixture skips or fails where it does not, conftest.py); a pod also
    # needs its pause process, podman's catatonit (Debian package catatonit).
    if not os.path.exists(CATATONIT):
        why = f"podman runs but cannot play a pod: no {CATATONIT} (tests/setup-system.sh installs catatonit)"
        if os.environ.get("EVADRIVE_REQUIRE_CONTAINER") == "1":
            pytest.fail(f"EVADRIVE_REQUIRE_CONTAINER=1 but {why}")
        pytest.skip(why)
    conf = tmp_path_factory.mktemp("podman") / "containers.conf"
    conf.write_text(CONTAINERS_CONF)
    return Podman(conf)


@pytest.fixture(scope="module")
def model_image(podman, tmp_path_factory):
    """The Dockerfile's `model` target with models/paper (context: just that folder)."""
    ctx = tmp_path_factory.mktemp("model-context")
    shutil.copytree(ROOT / "models" / "paper", ctx / "models" / "paper")
    def image_id(ref):
        out = podman("image", "inspect", "--format", "{{.Id}}", ref, check=False)
        return out.stdout.strip() if out.returncode == 0 else None

    busybox = image_id(BUSYBOX)
    standin = busybox is None or busybox == image_id(BASE)  # or one an interrupted run left
    if busybox is None:
        podman("tag", BASE, BUSYBOX)
    try:
        podman("build", "--isolation", "chroot", "--network", "host", "--pull=never", "--format", "docker",
               "--target", "model", "--build-arg", "MODEL_DIR=models/paper", "-f", str(DEPLOY / "Dockerfile"),
               "-t", MODEL_IMAGE, str(ctx))
    finally:
        if standin:
            podman("untag", BASE, BUSYBOX, check=False)
    yield MODEL_IMAGE
    podman("rmi", "-f", MODEL_IMAGE, check=False)


def kustomize(kdir):
    out = subprocess.run([tool("kubectl"), "kustomize", str(kdir)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return [d for d in yaml.safe_load_all(out.stdout) if d]


def manifest(case):
    """(Deployment, {Service port name: containerPort}, other objects podman plays) as the repo
    has them, before any stand-in."""
    if case == "kserve":
        (isvc,) = load_all(K8S / "kserve" / "inferenceservice.yaml")
        spec = {k: v for k, v in isvc["spec"]["predictor"].items() if k not in KSERVE_PREDICTOR_FIELDS}
        labels = {"app.kubernetes.io/name": "evadrive-kserve"}
        dep = {"apiVersion": "apps/v1", "kind": "Deployment",
               "metadata": {"name": f"{isvc['metadata']['name']}-kserve", "namespace": isvc["metadata"]["namespace"]},
               "spec": {"replicas": isvc["spec"]["predictor"].get("minReplicas", 1),
                        "selector": {"matchLabels": labels},
                        "template": {"metadata": {"labels": labels}, "spec": spec}}}
        (c,) = spec["containers"]
        # KServe's Service routes gRPC to the container port named h2c.
        (h2c,) = [p for p in c["ports"] if p["name"] == "h2c"]
        return dep, {"grpc": h2c["containerPort"]}, []
    docs = kustomize(K8S / case)
    (dep,) = [d for d in docs if d["kind"] == "Deployment"]
    (svc,) = [d for d in docs if d["kind"] == "Service"]
    (c,) = dep["spec"]["template"]["spec"]["containers"]
    by_name = {p["name"]: p["containerPort"] for p in c["ports"]}
    ports = {p["name"]: by_name[p["targetPort"]] if isinstance(p["targetPort"], str) else p["targetPort"]
             for p in svc["spec"]["ports"]}
    others = [d for d in docs if d["kind"] == "PersistentVolumeClaim"]
    return dep, ports, others


ADDR = re.compile(r"^(.*):(\d+)$")


def renumber(obj, ports):
    """Every port of `ports` ({old: new}) in obj: ints equal to one, and host:port strings."""
    if isinstance(obj, dict):
        return {k: renumber(v, ports) for k, v in obj.items()}
    if isinstance(obj, list):
        return [renumber(v, ports) for v in obj]
    if isinstance(obj, int) and not isinstance(obj, bool):
        return ports.get(obj, obj)
    if isinstance(obj, str) and (m := ADDR.match(obj)) and int(m.group(2)) in ports:
        return f"{m.group(1)}:{ports[int(m.group(2))]}"
    return obj


def container_ports(c):
    """The ports a container declares or listens on (containerPort, EVADRIVE_*_ADDR)."""
    found = {p["containerPort"] for p in c.get("ports", [])}
    for e in c.get("env", []):
        if e["name"].endswith("_ADDR") and (m := ADDR.match(e.get("value", ""))):
            found.add(int(m.group(2)))
    return found


def configmap_from(folder, name, namespace):
    out = subprocess.run([tool("kubectl"), "create", "configmap", name, f"--from-file={folder}/", "-n", namespace,
                          "--dry-run=client", "-o", "yaml"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return yaml.safe_load(out.stdout)


QUANTITY = re.compile(r"([0-9.]+)(m|k|M|G|T|Ki|Mi|Gi|Ti)?")
UNITS = {None: 1, "m": 1e-3, "k": 1e3, "M": 1e6, "G": 1e9, "T": 1e12, "Ki": 2**10, "Mi": 2**20, "Gi": 2**30,
         "Ti": 2**40}


def quantity(q):
    """A Kubernetes resource quantity ("2", "500m", "1Gi") as a number."""
    m = QUANTITY.fullmatch(str(q))
    assert m, q
    return float(m.group(1)) * UNITS[m.group(2)]


def effective_security(pod_spec, c):
    out = {k: v for k, v in pod_spec.get("securityContext", {}).items()
           if k in ("runAsNonRoot", "runAsUser", "runAsGroup", "seccompProfile")}
    out.update(c.get("securityContext", {}))
    return out


class Pod:
    """One played pod: the manifest's Deployment with the stand-ins, and what the tests need."""

    def __init__(self, case, podman, images, tmp):
        self.case, self.podman, self.stand_ins = case, podman, ["hostNetwork", "ports", "replicas", "restartPolicy",
                                                                "image", "grpc-probes"]
        dep, service_ports, others = manifest(case)
        self.manifest = dep
        self.pod_spec = dep["spec"]["template"]["spec"]
        (self.container,) = [c for c in self.pod_spec["containers"]]
        if case == "kserve":
            self.stand_ins.append("kserve")
        # The stand-ins (STAND_INS says why).
        play = copy.deepcopy(dep)
        play["spec"]["replicas"] = 1
        spec = play["spec"]["template"]["spec"]
        spec["hostNetwork"] = True
        spec["restartPolicy"] = "Never"
        every = spec.get("initContainers", []) + spec["containers"]
        self.port_map = {old: free_port() for c in every for old in sorted(container_ports(c))}
        for c in every:
            c.pop("ports", None)
            c["image"] = images[c["image"]]
            for key in ("env", "startupProbe", "readinessProbe", "livenessProbe"):
                if key in c:
                    c[key] = renumber(c[key], self.port_map)
        (self.played,) = [c for c in spec["containers"]]
        self.ports = {name: self.port_map[p] for name, p in service_ports.items()}
        self.name = dep["metadata"]["name"]
        self.pod = f"{self.name}-pod-0"
        self.ctr = f"{self.pod}-{self.container['name']}"
        self.volumes = []
        docs = [play]
        for v in spec.get("volumes", []):
            if "configMap" in v:
                self.stand_ins.append("configmap")
                docs.insert(0, configmap_from(ROOT / "models" / "tiny", v["configMap"]["name"],
                                              dep["metadata"]["namespace"]))
                self.volumes.append(v["configMap"]["name"])
            elif "persistentVolumeClaim" in v:
                self.stand_ins.append("pvc")
                self.volumes.append(v["persistentVolumeClaim"]["claimName"])
            elif "emptyDir" in v:
                self.stand_ins.append("emptyDir")
                old_name, v["name"] = v["name"], f"evadrive-test-{v['name']}"
                for c in every:
                    for m in c.get("volumeMounts", []):
                        if m["name"] == old_name:
                            m["name"] = v["name"]
                self.volumes.append(v["name"])
        if "initContainers" in spec:
            self.stand_ins.append("model-image")
        if "lifecycle" in self.container:
            self.stand_ins.append("preStop")
        self.stand_ins.append("stop")
        self.file = tmp / "play.yaml"
        self.file.write_text(yaml.safe_dump_all(docs, sort_keys=False))
        # The PVC is played first, on its own: its volume must exist before the model is copied
        # onto it, and podman refuses to play a claim whose volume exists.
        self.claims_file = tmp / "claims.yaml"
        self.claims_file.write_text(yaml.safe_dump_all(others, sort_keys=False))
        self.claims = [v["persistentVolumeClaim"]["claimName"] for v in spec.get("volumes", [])
                       if "persistentVolumeClaim" in v]
        self.tmp, self.channel = tmp, None

    def start(self):
        podman, tmp = self.podman, self.tmp
        self.cleanup()  # what an interrupted run may have left
        if self.claims:
            podman("kube", "play", str(self.claims_file))
            tar = tmp / "models.tar"
            subprocess.run(["tar", "-C", str(ROOT / "models"), "--owner=0", "--group=0", "-cf", str(tar), "paper"],
                           check=True)
            for claim in self.claims:
                # "Copy the model folder onto the volume once" (overlays/model-pvc).
                podman("volume", "import", claim, str(tar))
        self.started = time.monotonic()
        out = podman("kube", "play", str(self.file), check=False)
        assert out.returncode == 0, f"kube play: {out.stdout}{out.stderr}\n{self.logs()[-3000:]}"
        self.channel = grpc.insecure_channel(f"127.0.0.1:{self.ports['grpc']}")
        self.planner = planner_pb2_grpc.PlannerStub(self.channel)

    def state(self):
        return json.loads(self.podman("inspect", self.ctr).stdout)[0]

    def logs(self):
        out = self.podman("logs", self.ctr, check=False)
        return out.stdout + out.stderr

    def exec(self, *cmd, check=True):
        return self.podman("exec", self.ctr, *cmd, check=check)

    def assert_running(self):
        st = self.state()["State"]
        assert st["Running"], f"{self.ctr} exited ({st.get('ExitCode')}): {self.logs()[-3000:]}"

    def probe(self, which):
        """The kubelet's gRPC probe of the played container: SERVING within timeoutSeconds."""
        p = self.played[which]
        with grpc.insecure_channel(f"127.0.0.1:{p['grpc']['port']}") as ch:
            try:
                return health_pb2_grpc.HealthStub(ch).Check(
                    health_pb2.HealthCheckRequest(service=p["grpc"].get("service", "")),
                    timeout=p.get("timeoutSeconds", 1)).status == health_pb2.HealthCheckResponse.SERVING
            except grpc.RpcError:
                return False

    def wait_probe(self, which, budget_s):
        end, checked = time.monotonic() + budget_s, 0.0
        while time.monotonic() < end:
            if self.probe(which):
                return time.monotonic() - self.started
            if time.monotonic() - checked > 1:
                self.assert_running()
                checked = time.monotonic()
            time.sleep(0.1)
        raise AssertionError(f"{which} never passed in {budget_s} s: {self.logs()[-3000:]}")

    def cleanup(self):
        if self.channel:
            self.channel.close()
        self.podman("kube", "down", str(self.file), check=False)
        self.podman("pod", "rm", "-f", "-t", "0", self.pod, check=False)
        for v in self.volumes:
            self.podman("volume", "rm", "-f", v, check=False)


@pytest.fixture(scope="module", params=list(CASES), ids=lambda c: c.split("/")[-1])
def pod(request, podman, image, tmp_path_factory):
    images = {"evadrive-server:0.1.0": image}
    if request.param == "overlays/model-image":
        images["evadrive-model-paper:0.1.0"] = request.getfixturevalue("model_image")
    p = Pod(request.param, podman, images, tmp_path_factory.mktemp(request.param.split("/")[-1]))
    print(f"\n{request.param}: stand-ins: {', '.join(p.stand_ins)}")
    try:
        p.start()
        sp = p.container["startupProbe"]
        p.startup_s = p.wait_probe("startupProbe", min(sp["periodSeconds"] * sp["failureThreshold"],
                                                       STARTUP_BUDGET_S))
        yield p
    finally:
        p.cleanup()  # the pod, its volumes: on failure too


def test_starts_and_becomes_ready_through_its_probes(pod):
    ready_s = pod.wait_probe("readinessProbe", 10)
    assert pod.probe("livenessProbe")
    print(f"\n{pod.case}: kube play to startupProbe {pod.startup_s:.2f} s, to readinessProbe {ready_s:.2f} s")
    st = pod.state()
    assert st["State"]["Running"] and st["HostConfig"]["NetworkMode"] == "host"
    # The manifest's resources are the container's cgroup limits; EVADRIVE_THREADS follows limits.cpu.
    limits = pod.container["resources"]["limits"]
    assert st["HostConfig"]["NanoCpus"] == round(quantity(limits["cpu"]) * 1e9), st["HostConfig"]["NanoCpus"]
    assert st["HostConfig"]["Memory"] == quantity(limits["memory"]), st["HostConfig"]["Memory"]
    env = dict(e.split("=", 1) for e in st["Config"]["Env"])
    assert env["EVADRIVE_THREADS"] == str(math.ceil(quantity(limits["cpu"]))), env["EVADRIVE_THREADS"]
    if "initContainers" in pod.pod_spec:
        # The initContainer ran to completion first: the model folder is in the emptyDir.
        model = next(e["value"] for e in pod.container["env"] if e["name"] == "EVADRIVE_MODEL")
        want = sorted(p.name for p in (ROOT / "models" / CASES[pod.case]).iterdir())
        assert pod.exec("ls", model).stdout.split() == want


def test_runs_read_only_as_the_manifests_user(pod):
    want = effective_security(pod.pod_spec, pod.container)
    assert want["runAsNonRoot"] and want["readOnlyRootFilesystem"] and want["capabilities"] == {"drop": ["ALL"]}
    st = pod.state()
    assert st["HostConfig"]["ReadonlyRootfs"] is True
    status = pod.exec("cat", "/proc/1/status").stdout
    fields = dict(line.split(":\t", 1) for line in status.splitlines() if ":\t" in line)
    assert fields["Uid"].split() == [str(want["runAsUser"])] * 4, fields["Uid"]
    assert fields["Gid"].split() == [str(want["runAsGroup"])] * 4, fields["Gid"]
    if "fsGroup" in pod.pod_spec.get("securityContext", {}):
        assert str(pod.pod_spec["securityContext"]["fsGroup"]) in fields["Groups"].split(), fields["Groups"]
    for cap in ("CapInh", "CapEff", "CapPrm", "CapBnd", "CapAmb"):
        assert int(fields[cap], 16) == 0, (cap, fields[cap])
    # allowPrivilegeEscalation: false is no_new_privs; seccompProfile RuntimeDefault a filter.
    assert fields["NoNewPrivs"].strip() == "1"
    assert want["seccompProfile"] == {"type": "RuntimeDefault"} and fields["Seccomp"].strip() == "2"
    for path in ["/usr/local/bin/x", *(m["mountPath"] + "/x" for m in pod.container.get("volumeMounts", [])
                                       if m.get("readOnly"))]:
        touch = pod.exec("touch", path, check=False)
        assert touch.returncode != 0 and "Read-only file system" in touch.stderr, (path, touch)


def _requests(pod, n, k=None):
    """n requests for the pod's model, at k iterations (default: the model's most)."""
    info = pod.planner.ModelInfo(planner_pb2.ModelInfoRequest(), timeout=10)
    k = k or info.max_iterations
    dims = {"d_ego": info.d_ego, "n_history": info.n_history, "n_image_tokens": info.n_image_tokens,
            "d_image": info.d_image}
    rng = np.random.default_rng(7)
    return info, [random_request(rng, dims, k=k, seed=i, request_id=str(i)) for i in range(n)]


def test_plans_through_the_port_the_service_names(pod):
    info, reqs = _requests(pod, 3, 2)
    assert info.name == CASES[pod.case], info.name
    for r in reqs:
        resp = pod.planner.Plan(r, timeout=30)
        assert resp.request_id == r.request_id and len(resp.trajectory.poses) == info.n_poses
    if "metrics" in pod.ports:
        with urllib.request.urlopen(f"http://127.0.0.1:{pod.ports['metrics']}/metrics", timeout=5) as r:
            text = r.read().decode()
        assert re.search(r'^evadrive_requests_total\{[^}]*api="native",code="OK"\} [1-9]', text, re.M), text[-2000:]
    if pod.case == "kserve":
        import tritonclient.grpc as tc

        client = tc.InferenceServerClient(f"127.0.0.1:{pod.ports['grpc']}")
        assert client.is_server_ready() and client.is_model_ready("evadrive")


def _scrape(pod):
    port = ADDR.match(next(e["value"] for e in pod.played["env"] if e["name"] == "EVADRIVE_METRICS_ADDR")).group(2)
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
        return r.read().decode()


def _sum(metrics, name):
    """The sum of a metric's series (over its labels)."""
    return sum(float(line.rsplit(" ", 1)[1]) for line in metrics.splitlines()
               if line.startswith(name) and line[len(name)] in " {")


class Load:
    """Plan calls sent back to back, at most `window` in flight, until one is refused (the
    server stopped admitting) or `stop` is set; each call's send and answer times and code."""

    def __init__(self, planner, reqs, window):
        self.planner, self.reqs, self.window = planner, reqs, threading.Semaphore(window)
        self.calls, self.stop = [], threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        for i in range(20000):
            while not self.window.acquire(timeout=0.2):
                if self.stop.is_set():
                    return
            if self.stop.is_set():
                self.window.release()
                return
            call = {"sent": time.time()}
            self.calls.append(call)
            self.planner.Plan.future(self.reqs[i % len(self.reqs)], timeout=60).add_done_callback(
                lambda f, call=call: self._done(f, call))

    def _done(self, f, call):
        call["done"] = time.time()
        try:
            f.result()
            call["code"] = grpc.StatusCode.OK
        except grpc.RpcError as e:
            call["code"], call["details"] = e.code(), e.details()
            self.stop.set()
        self.window.release()

    def finish(self, timeout=60):
        self.stop.set()
        self.thread.join(timeout)
        end = time.monotonic() + timeout
        while any("done" not in c for c in self.calls) and time.monotonic() < end:
            time.sleep(0.05)
        return self.calls


# How a call that was never admitted ends once the server drains: its refusal, or no listener.
REFUSED = re.compile(r"the server is shutting down|failed to connect|connection refused", re.I)


def _log_time(logs, message):
    for line in logs.splitlines():
        if line.startswith("{") and message in line:
            ts = json.loads(line)["timestamp"]
            return datetime.fromisoformat(ts.replace("Z", "+00:00")).timestamp()
    raise AssertionError(f"no {message!r} in the log: {logs[-3000:]}")


def test_drains_on_stop_with_calls_in_flight_answered(pod):
    grace = pod.pod_spec.get("terminationGracePeriodSeconds", 30)
    info, reqs = _requests(pod, 64)
    # Calls back to back, half a batch (EVADRIVE_MAX_BATCH 32) in flight at any time, from before
    # the preStop to the exit: the pod serves while its preStop runs (endpoints and clients
    # forget it meanwhile), then SIGTERM comes with calls in flight.
    load = Load(pod.planner, reqs, 16)
    t0 = time.monotonic()
    pre_stop = pod.container.get("lifecycle", {}).get("preStop", {}).get("exec", {}).get("command")
    if pre_stop:
        hook = pod.podman.popen("exec", pod.ctr, *pre_stop)
        assert hook.wait(timeout=grace) == 0, hook.stdout.read()
        assert pod.probe("readinessProbe"), "not ready after its preStop"
    else:
        time.sleep(0.5)
    assert not load.stop.is_set(), [c for c in load.calls if c.get("code") not in (None, grpc.StatusCode.OK)][:3]
    # The grace period covers the drain of a full queue at this pod's speed (deploy/README.md:
    # grace >= preStop + (max-queue / max-batch) x batch time at the highest iteration count):
    # compute seconds per scene from the pod's own metrics (batches at the model's most
    # iterations, all but the few K=2 calls before), times the queue.
    metrics = _scrape(pod)
    per_scene = _sum(metrics, "evadrive_compute_duration_seconds_sum") / _sum(metrics, "evadrive_batch_size_sum")
    env = {e["name"]: e.get("value") for e in pod.container["env"]}
    max_queue = int(env.get("EVADRIVE_MAX_QUEUE") or 256)
    pre_stop_s = int(pre_stop[-1]) if pre_stop and pre_stop[0] == "sleep" else 0
    full_drain = max_queue * per_scene
    print(f"\n{pod.case}: {per_scene * 1e3:.1f} ms of compute per K={info.max_iterations} scene: a full queue "
          f"({max_queue}) drains in {full_drain:.1f} s; preStop {pre_stop_s} s; terminationGracePeriodSeconds {grace}")
    assert grace >= pre_stop_s + full_drain, \
        f"terminationGracePeriodSeconds {grace} < preStop {pre_stop_s} s + a full queue's drain {full_drain:.1f} s"
    # The kubelet's stop: SIGTERM, the grace period left after the preStop, then SIGKILL.
    left = max(1, grace - round(time.monotonic() - t0))
    stop_s = time.monotonic()
    stop = pod.podman("pod", "stop", "-t", str(left), pod.pod, check=False, timeout=grace + 30)
    stop_s = time.monotonic() - stop_s
    calls = load.finish()
    st = pod.state()["State"]
    logs = pod.logs()
    assert stop.returncode == 0, stop.stdout + stop.stderr
    assert st["ExitCode"] == 0, (st, logs[-3000:])
    assert '"stopped"' in logs, logs[-3000:]
    down = pod.podman("kube", "down", str(pod.file), check=False)
    assert down.returncode == 0 and pod.podman("pod", "exists", pod.pod, check=False).returncode == 1, \
        down.stdout + down.stderr
    # The server's own time of SIGTERM (same clock as the host's: one kernel).
    began = _log_time(logs, "shutdown requested")
    # In flight when SIGTERM came: sent before it, answered after it.
    in_flight = [c for c in calls if c["sent"] < began < c.get("done", 0) and c.get("code") == grpc.StatusCode.OK]
    assert in_flight, f"no call in flight at SIGTERM ({len(calls)} sent): the test proves nothing"
    # Every other call is answered too, or refused as never admitted, once the drain began: the
    # server's UNAVAILABLE "shutting down" (a call whose body was still arriving: paper's scenes
    # are 512 KB), or no listener any more. None is cut off (reset stream, closed socket) or lost.
    not_ok = [c for c in calls if c.get("code") != grpc.StatusCode.OK]
    cut = [c for c in not_ok if c.get("code") != grpc.StatusCode.UNAVAILABLE
           or not REFUSED.search(c.get("details", "")) or c.get("done", 0) < began]
    assert not cut, cut[:5]
    refused = Counter(c["details"] for c in not_ok)
    print(f"\n{pod.case}: {len(calls)} calls; {len(in_flight)} in flight at SIGTERM answered; "
          f"refused after it: {dict(refused)}; exit 0 in {stop_s:.1f} s of `podman pod stop -t {left}`")
