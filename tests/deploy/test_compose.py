"""The Compose file parses and is wired together: services, ports, files it mounts, Grafana
provisioning pointing at the dashboard, Prometheus scraping the server. (docker compose itself
cannot run here: no Docker engine.)"""
import json
from pathlib import Path

import yaml

from conftest import COMPOSE, DASHBOARD, ROOT


def compose():
    return yaml.safe_load((COMPOSE / "compose.yaml").read_text())


def test_services_ports_and_build():
    c = compose()
    assert set(c["services"]) >= {"server", "prometheus", "grafana"}
    srv = c["services"]["server"]
    assert (COMPOSE / srv["build"]["context"] / srv["build"]["dockerfile"]).resolve() == ROOT / "deploy" / "Dockerfile"
    assert srv["build"]["target"] == "runtime"
    assert {"50051:50051", "9090:9090"} <= set(srv["ports"])
    assert srv["environment"]["EVADRIVE_ADDR"] == "0.0.0.0:50051"
    assert "3000:3000" in c["services"]["grafana"]["ports"]
    host_ports = [p.split(":")[0] for s in c["services"].values() for p in s.get("ports", [])]
    assert len(host_ports) == len(set(host_ports)), host_ports


def test_mounted_files_exist():
    c = compose()
    named = set(c.get("volumes", {}))
    for name, svc in c["services"].items():
        for v in svc.get("volumes", []):
            if isinstance(v, str):
                src = v.split(":")[0]
            else:
                src = v["source"]
                assert v["type"] in ("bind", "volume")
            if src in named:
                continue
            assert (COMPOSE / src).exists(), f"{name}: {src} missing"


def test_prometheus_scrapes_the_server_and_loads_the_rules():
    c = compose()
    prom = yaml.safe_load((COMPOSE / "prometheus.yml").read_text())
    (job,) = [j for j in prom["scrape_configs"] if j["job_name"] == "evadrive"]
    port = c["services"]["server"]["environment"]["EVADRIVE_METRICS_ADDR"].rsplit(":", 1)[1]
    assert job["static_configs"][0]["targets"] == [f"server:{port}"]
    mounts = {v["target"]: v["source"] for v in c["services"]["prometheus"]["volumes"] if isinstance(v, dict)}
    assert (COMPOSE / mounts["/etc/prometheus/rules/evadrive-alerts.yml"]).resolve() == ROOT / "deploy/prometheus/alerts.yml"
    assert prom["rule_files"] == ["rules/*.yml"]


def test_grafana_provisioning_points_at_the_dashboard():
    c = compose()
    mounts = {v["target"]: Path(v["source"]) for v in c["services"]["grafana"]["volumes"] if isinstance(v, dict)}
    prov = COMPOSE / mounts["/etc/grafana/provisioning"]
    (ds,) = yaml.safe_load((prov / "datasources" / "prometheus.yml").read_text())["datasources"]
    assert ds["type"] == "prometheus" and ds["url"] == "http://prometheus:9090"
    (provider,) = yaml.safe_load((prov / "dashboards" / "evadrive.yml").read_text())["providers"]
    target = provider["options"]["path"]
    assert (COMPOSE / mounts[target] / DASHBOARD.name).resolve() == DASHBOARD
    dash = json.loads(DASHBOARD.read_text())
    assert dash["uid"] == "evadrive"
    # The datasource variable defaults to the provisioned uid.
    (var,) = [v for v in dash["templating"]["list"] if v["type"] == "datasource"]
    assert var["current"]["value"] == ds["uid"]


def test_dashboard_shows_what_the_issue_asks():
    dash = json.loads(DASHBOARD.read_text())
    exprs = [t["expr"] for p in dash["panels"] for t in p.get("targets", [])]
    joined = "\n".join(exprs)
    assert "sum by (le, iterations) (rate(evadrive_request_duration_seconds_bucket" in joined
    for q in ("0.5", "0.9", "0.99"):
        assert f"histogram_quantile({q}, sum by (le, iterations)" in joined
    for name in ("evadrive_batch_size", "evadrive_queue_depth", "evadrive_pareto_front_size"):
        assert name in joined, name
    assert "sum by (code) (rate(evadrive_requests_total" in joined
    ids = [p["id"] for p in dash["panels"]]
    assert len(ids) == len(set(ids))
    for p in dash["panels"]:
        g = p["gridPos"]
        assert 0 <= g["x"] and g["x"] + g["w"] <= 24, p["title"]
