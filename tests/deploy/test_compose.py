"""The Compose file validates (`docker compose config`, Compose v2 offline) and is wired
together: services, ports (on 127.0.0.1 only), files it mounts, Grafana provisioning pointing at
the dashboard and its login (password from grafana.env, no anonymous access), Prometheus scraping
the server. (docker compose up cannot run here: no Docker engine.)"""
import json
import os
import re
import subprocess
from pathlib import Path

import pytest
import yaml

from harness.paths import COMPOSE, DASHBOARD, ROOT

from harness.deploy import compose_cli

GRAFANA_ENV_EXAMPLE = COMPOSE / "grafana.env.example"


def compose():
    return yaml.safe_load((COMPOSE / "compose.yaml").read_text())


def compose_config(env_file, fmt="json"):
    """`docker compose config` of compose.yaml as it is, with Grafana's env file at env_file (the
    real grafana.env is a local secret, absent in a checkout: GRAFANA_ENV_FILE points elsewhere)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("COMPOSE_", "GRAFANA_", "GF_"))}
    env["GRAFANA_ENV_FILE"] = str(env_file)
    return subprocess.run([compose_cli(), "-f", str(COMPOSE / "compose.yaml"), "config", "--format", fmt],
                          capture_output=True, text=True, env=env)


@pytest.fixture(scope="module")
def normalized():
    """The project as Compose resolves it, with grafana.env made from the committed example."""
    out = compose_config(GRAFANA_ENV_EXAMPLE)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def published(port):
    """(host ip, host port, container port) of a short-syntax port."""
    parts = str(port).split(":")
    return tuple([""] * (3 - len(parts)) + parts)


def env_file_lines(path):
    return dict(line.split("=", 1) for line in Path(path).read_text().splitlines()
                if line.strip() and not line.lstrip().startswith("#"))


def test_compose_config_validates(normalized):
    assert set(normalized["services"]) == {"server", "prometheus", "grafana"}


def test_services_ports_and_build():
    c = compose()
    assert set(c["services"]) >= {"server", "prometheus", "grafana"}
    srv = c["services"]["server"]
    assert (COMPOSE / srv["build"]["context"] / srv["build"]["dockerfile"]).resolve() == ROOT / "deploy" / "Dockerfile"
    assert srv["build"]["target"] == "runtime"
    assert {("127.0.0.1", "50051", "50051"), ("127.0.0.1", "9090", "9090")} <= {published(p) for p in srv["ports"]}
    assert srv["environment"]["EVADRIVE_ADDR"] == "0.0.0.0:50051"
    assert ("127.0.0.1", "3000", "3000") in {published(p) for p in c["services"]["grafana"]["ports"]}
    host_ports = [published(p)[1] for s in c["services"].values() for p in s.get("ports", [])]
    assert len(host_ports) == len(set(host_ports)), host_ports


def test_every_port_is_published_on_loopback_only(normalized):
    ports = [(name, p) for name, s in normalized["services"].items() for p in s.get("ports", [])]
    assert len(ports) == 4, ports
    for name, p in ports:
        assert p.get("host_ip") == "127.0.0.1" and p.get("published"), (name, p)
        assert p.get("mode", "ingress") == "ingress", (name, p)
    # Nothing bypasses the port mapping (host networking publishes every listening port).
    for name, s in normalized["services"].items():
        assert s.get("network_mode") != "host", name


def test_grafana_requires_a_login_with_a_password_from_the_env_file(normalized):
    raw = compose()["services"]["grafana"]
    # The password is only in the env file: `environment` would win over it.
    assert not any("PASSWORD" in k for k in raw.get("environment", {})), raw["environment"]
    assert raw["env_file"] == ["${GRAFANA_ENV_FILE:-./grafana.env}"]
    env = normalized["services"]["grafana"]["environment"]
    example = env_file_lines(GRAFANA_ENV_EXAMPLE)
    assert env["GF_SECURITY_ADMIN_PASSWORD"] == example["GF_SECURITY_ADMIN_PASSWORD"]
    assert example["GF_SECURITY_ADMIN_PASSWORD"] not in ("", "admin")
    assert env["GF_AUTH_ANONYMOUS_ENABLED"] == "false"
    assert not any(k.startswith("GF_AUTH_ANONYMOUS_") and k != "GF_AUTH_ANONYMOUS_ENABLED" for k in env), env
    assert env.get("GF_USERS_ALLOW_SIGN_UP", "false") == "false"
    # No literal admin/admin left anywhere: no default password in an interpolation, no password
    # variable set to admin in any service.
    text = (COMPOSE / "compose.yaml").read_text()
    assert not re.search(r"PASSWORD[^\n]*:-", text), "no default for a password"
    assert "admin/admin" not in text
    for name, s in normalized["services"].items():
        for k, v in (s.get("environment") or {}).items():
            assert not ("PASSWORD" in k and v in ("", "admin")), (name, k)
    # The real env file is a local secret.
    assert "grafana.env" in (COMPOSE / ".gitignore").read_text().split()


def test_grafana_without_its_env_file_does_not_start(tmp_path):
    out = compose_config(tmp_path / "grafana.env", fmt="yaml")
    assert out.returncode != 0
    assert "grafana.env" in out.stderr, out.stderr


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
