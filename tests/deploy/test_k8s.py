"""Kubernetes manifests: every kustomization renders (kubectl kustomize, offline) and every
built-in object validates against the Kubernetes OpenAPI schemas (kubernetes-validate, strict).

kubernetes-validate has no schemas for CRDs (ServiceMonitor, PrometheusRule, InferenceService):
those are parsed and checked here for apiVersion/kind and the fields their operators require.
"""
import subprocess

import kubernetes_validate
import pytest
import yaml

from conftest import K8S, load_all, tool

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
