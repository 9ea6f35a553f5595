"""Kubernetes manifests: every kustomization renders (kubectl kustomize, offline) and every
built-in object validates against the Kubernetes OpenAPI schemas (kubernetes-validate, strict).

kubernetes-validate has no schemas for CRDs (ServiceMonitor, PrometheusRule, InferenceService):
those are parsed and checked here for apiVersion/kind and the fields their operators require.
"""
import subprocess
from urllib.parse import urlparse

import kubernetes_validate
import pytest
import yaml

from harness.paths import K8S

# Oldest and newest Kubernetes we claim (native gRPC probes are GA since 1.27).

from harness.deploy import load_all, tool

# Oldest and newest Kubernetes we claim (native gRPC probes are GA since 1.27).
K8S_VERSIONS = ["1.29.0", "1.37.0"]
KUSTOMIZATIONS = sorted(p.parent for p in K8S.rglob("kustomization.yaml"))
CRDS = {("monitoring.coreos.com/v1", "ServiceMonitor"), ("monitoring.coreos.com/v1", "PrometheusRule"),
        ("serving.kserve.io/v1beta1", "InferenceService")}


def render(d):
    out = subprocess.run([tool("kubectl"), "kustomize", str(d)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return [x for x in yaml.safe_load_all(out.stdout) if x]


def validate(doc):
    for v in K8S_VERSIONS:
        kubernetes_validate.validate(doc, v, strict=True)


def plain_manifests():
    """Every complete object file under deploy/k8s (not kustomizations, patches, Helm values)."""
    for p in sorted(K8S.rglob("*.yaml")):
        if p.name == "kustomization.yaml" or p.name.endswith("-patch.yaml") or "prometheus-adapter" in p.parts:
            continue
        yield p


def by_kind(docs):
    return {d["kind"]: d for d in docs}


@pytest.mark.parametrize("kdir", KUSTOMIZATIONS, ids=lambda p: str(p.relative_to(K8S)) or ".")
def test_kustomization_renders_and_validates(kdir):
    docs = render(kdir)
    assert docs
    for d in docs:
        if (d["apiVersion"], d["kind"]) in CRDS:
            continue
        validate(d)
        assert d["metadata"].get("namespace") == "evadrive" or d["kind"] == "Namespace", d["metadata"]


@pytest.mark.parametrize("path", list(plain_manifests()), ids=lambda p: str(p.relative_to(K8S)))
def test_every_manifest_file_validates(path):
    for d in load_all(path):
        if (d["apiVersion"], d["kind"]) in CRDS:
            check_crd(d)
        else:
            validate(d)


# Fields of an InferenceService predictor that are KServe's, not the PodSpec's it inlines.
KSERVE_PREDICTOR_FIELDS = {"minReplicas", "maxReplicas", "scaleTarget", "scaleMetric", "scaleMetricType",
                           "containerConcurrency", "timeout", "canaryTrafficPercent", "logger", "batcher",
                           "labels", "annotations", "deploymentStrategy", "autoScaling", "model", "workerSpec"}


def predictor_pod(isvc):
    spec = {k: v for k, v in isvc["spec"]["predictor"].items() if k not in KSERVE_PREDICTOR_FIELDS}
    return {"apiVersion": "v1", "kind": "Pod", "metadata": {"name": isvc["metadata"]["name"]}, "spec": spec}


def check_crd(d):
    kind, spec = d["kind"], d["spec"]
    assert d["metadata"]["name"]
    if kind == "ServiceMonitor":
        assert spec["selector"]["matchLabels"]
        for ep in spec["endpoints"]:
            assert ep["port"] and ep.get("path", "/metrics").startswith("/")
    elif kind == "PrometheusRule":
        for g in spec["groups"]:
            assert g["name"] and g["rules"]
            for r in g["rules"]:
                assert ("alert" in r) != ("record" in r) and r["expr"]
    elif kind == "InferenceService":
        (c,) = spec["predictor"]["containers"]
        assert c["image"] and c["name"] == "kserve-container"
        assert [p["name"] for p in c["ports"]] == ["h2c"], "KServe routes gRPC to a port named h2c"
        assert c["readinessProbe"]["grpc"]["port"] == c["ports"][0]["containerPort"]
        # The predictor inlines a PodSpec: what is not KServe's own must validate as one.
        validate(predictor_pod(d))
    else:
        raise AssertionError(kind)


def test_deployment_probes_drain_and_scaling_fit_together():
    docs = render(K8S)
    k = by_kind(docs)
    dep, svc, hpa, pdb, sm = k["Deployment"], k["Service"], k["HorizontalPodAutoscaler"], \
        k["PodDisruptionBudget"], k["ServiceMonitor"]
    pod = dep["spec"]["template"]
    (c,) = pod["spec"]["containers"]
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    assert ports == {"grpc": 50051, "metrics": 9090}
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        assert c[probe]["grpc"]["port"] == ports["grpc"], probe
    assert c["readinessProbe"]["grpc"]["service"] in ("", "evadrive.v1.Planner", "inference.GRPCInferenceService")
    env = {e["name"]: e for e in c["env"]}
    assert env["EVADRIVE_ADDR"]["value"].endswith(":50051") and env["EVADRIVE_METRICS_ADDR"]["value"].endswith(":9090")
    assert env["EVADRIVE_THREADS"]["valueFrom"]["resourceFieldRef"]["resource"] == "limits.cpu"
    assert c["resources"]["requests"]["cpu"] == c["resources"]["limits"]["cpu"]
    pre_stop = int(c["lifecycle"]["preStop"]["exec"]["command"][-1])
    assert pod["spec"]["terminationGracePeriodSeconds"] >= pre_stop + 20
    assert pod["spec"]["securityContext"]["runAsNonRoot"] and pod["spec"]["securityContext"]["runAsUser"] == 10001
    labels = pod["metadata"]["labels"]
    # The headless Service, the PDB and the ServiceMonitor all select these pods.
    assert svc["spec"]["clusterIP"] == "None"
    assert svc["spec"]["selector"].items() <= labels.items()
    assert pdb["spec"]["selector"]["matchLabels"].items() <= labels.items()
    assert sm["spec"]["selector"]["matchLabels"].items() <= svc["metadata"]["labels"].items()
    assert {p["name"] for p in svc["spec"]["ports"]} >= {sm["spec"]["endpoints"][0]["port"], "grpc"}
    # HPA: autoscaling/v2, CPU and the per-pod queue depth.
    assert hpa["apiVersion"] == "autoscaling/v2"
    assert hpa["spec"]["scaleTargetRef"]["name"] == dep["metadata"]["name"]
    kinds = {m["type"]: m for m in hpa["spec"]["metrics"]}
    assert kinds["Resource"]["resource"]["name"] == "cpu"
    assert kinds["Pods"]["pods"]["metric"]["name"] == "evadrive_queue_depth"
    assert hpa["spec"]["minReplicas"] >= 2, "a PDB of maxUnavailable 1 needs at least 2 replicas"


def test_model_overlays_mount_what_they_name():
    for name in ("model-configmap", "model-pvc", "model-image"):
        dep = by_kind(render(K8S / "overlays" / name))["Deployment"]
        spec = dep["spec"]["template"]["spec"]
        (c,) = spec["containers"]
        model = next(e["value"] for e in c["env"] if e["name"] == "EVADRIVE_MODEL")
        mounts = [m for m in c["volumeMounts"] if model.startswith(m["mountPath"])]
        assert mounts and all(m["readOnly"] for m in mounts), name
        vols = {v["name"]: v for v in spec["volumes"]}
        assert mounts[0]["name"] in vols and len(vols[mounts[0]["name"]]) == 2, vols  # name + one source


def test_prometheus_adapter_rule_serves_the_hpa_metric():
    values = yaml.safe_load((K8S / "prometheus-adapter" / "values.yaml").read_text())
    (rule,) = values["rules"]["custom"]
    assert rule["seriesQuery"].startswith("evadrive_queue_depth")
    assert rule["name"]["as"] == "evadrive_queue_depth"
    assert rule["resources"]["overrides"]["pod"]["resource"] == "pod"
    for token in ("<<.Series>>", "<<.LabelMatchers>>", "<<.GroupBy>>"):
        assert token in rule["metricsQuery"]


def container_ports(dep):
    (c,) = dep["spec"]["template"]["spec"]["containers"]
    return {p["name"]: p["containerPort"] for p in c["ports"]}


@pytest.mark.parametrize("kdir", [K8S / "base", K8S], ids=["base", "."])
def test_network_policy_admits_only_clients_and_monitoring(kdir):
    k = by_kind(render(kdir))
    np, dep = k["NetworkPolicy"], k["Deployment"]
    ports = container_ports(dep)
    assert np["apiVersion"] == "networking.k8s.io/v1"
    assert np["metadata"]["namespace"] == dep["metadata"]["namespace"] == "evadrive"
    spec = np["spec"]
    # It applies to the server pods (and only to them: a non-empty selector the pods match).
    sel = spec["podSelector"]["matchLabels"]
    assert sel and sel.items() <= dep["spec"]["template"]["metadata"]["labels"].items()
    assert sel == dep["spec"]["selector"]["matchLabels"]
    # Ingress and egress are both restricted; no egress rule = all egress denied.
    assert set(spec["policyTypes"]) == {"Ingress", "Egress"}
    assert not spec.get("egress")

    def port_of(p):
        return ports[p["port"]] if isinstance(p["port"], str) else p["port"]

    rules = {}
    for r in spec["ingress"]:
        # A rule without ports opens every port, one without from admits every source.
        assert r.get("ports") and r.get("from"), r
        for p in r["ports"]:
            assert p.get("protocol", "TCP") == "TCP" and "endPort" not in p, p
            rules.setdefault(port_of(p), []).extend(r["from"])
    assert set(rules) == {ports["grpc"], ports["metrics"]}, rules
    for peers in rules.values():
        assert not any("ipBlock" in peer for peer in peers), peers
    # gRPC: any pod of this namespace, and pods of namespaces labelled evadrive.io/clients=true.
    grpc = rules[ports["grpc"]]
    assert {"podSelector": {}} in grpc
    assert {"namespaceSelector": {"matchLabels": {"evadrive.io/clients": "true"}}} in grpc
    assert len(grpc) == 2, grpc
    # Metrics: only the monitoring namespace, the one whose Prometheus prometheus-adapter queries
    # (prometheus-operated.monitoring.svc), selected by its immutable name label.
    values = yaml.safe_load((K8S / "prometheus-adapter" / "values.yaml").read_text())
    monitoring = urlparse(values["prometheus"]["url"]).hostname.split(".")[1]
    assert monitoring == "monitoring"
    assert rules[ports["metrics"]] == [{"namespaceSelector": {"matchLabels": {"kubernetes.io/metadata.name": monitoring}}}]
    # The Service's ports are the ones the policy opens.
    svc = k["Service"]
    assert {ports[p["targetPort"]] if isinstance(p["targetPort"], str) else p["targetPort"]
            for p in svc["spec"]["ports"]} == set(rules)


def effective_security(pod_spec, container):
    """The container's security settings with the pod's defaults under them."""
    out = {k: v for k, v in pod_spec.get("securityContext", {}).items()
           if k in ("runAsNonRoot", "runAsUser", "runAsGroup", "seccompProfile")}
    out.update(container.get("securityContext", {}))
    return out


def test_inferenceservice_is_hardened_like_the_deployment():
    (isvc,) = load_all(K8S / "kserve" / "inferenceservice.yaml")
    pred = isvc["spec"]["predictor"]
    (c,) = pred["containers"]
    dep = by_kind(render(K8S / "base"))["Deployment"]
    dpod = dep["spec"]["template"]["spec"]
    (dc,) = dpod["containers"]
    want = effective_security(dpod, dc)
    assert want["runAsNonRoot"] is True and want["readOnlyRootFilesystem"] is True
    assert want["allowPrivilegeEscalation"] is False and want["capabilities"] == {"drop": ["ALL"]}
    assert want["seccompProfile"] == {"type": "RuntimeDefault"}
    assert effective_security(pred, c) == want
    # On the container itself, whatever KServe does with the pod's securityContext.
    sc = c["securityContext"]
    for key in ("runAsNonRoot", "runAsUser", "allowPrivilegeEscalation", "readOnlyRootFilesystem",
                "capabilities", "seccompProfile"):
        assert sc.get(key) == want[key], key
    # startupProbe: gRPC health on the serving port with the Deployment's budget for model load
    # and warm-up; readiness and liveness only start after it.
    grpc_port = c["ports"][0]["containerPort"]
    sp = c["startupProbe"]
    assert sp["grpc"]["port"] == grpc_port and sp["grpc"].get("service", "") == ""
    assert sp == dc["startupProbe"]
    assert sp["periodSeconds"] * sp["failureThreshold"] >= 120
    for probe in ("readinessProbe", "livenessProbe"):
        assert c[probe]["grpc"]["port"] == grpc_port, probe
    validate(predictor_pod(isvc))
