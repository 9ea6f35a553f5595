"""promtool: the Compose Prometheus config (with the rules it loads), the rules, their unit tests."""
import shutil
import subprocess

import yaml

from harness.paths import ALERTS, COMPOSE, K8S

from harness.deploy import tool


def promtool(*args, cwd=None):
    out = subprocess.run([tool("promtool"), *args], capture_output=True, text=True, cwd=cwd)
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout + out.stderr


def test_check_config_with_the_mounted_rules(tmp_path):
    # The layout inside the Prometheus container: prometheus.yml beside rules/evadrive-alerts.yml,
    # so check config also loads and checks the rule file it will find there.
    shutil.copy(COMPOSE / "prometheus.yml", tmp_path / "prometheus.yml")
    (tmp_path / "rules").mkdir()
    shutil.copy(ALERTS, tmp_path / "rules" / "evadrive-alerts.yml")
    out = promtool("check", "config", "prometheus.yml", cwd=tmp_path)
    assert "evadrive-alerts.yml" in out and "SUCCESS" in out, out
    promtool("check", "config", str(COMPOSE / "prometheus.yml"))


def test_check_rules():
    out = promtool("check", "rules", str(ALERTS))
    assert "SUCCESS" in out


def test_rule_unit_tests():
    promtool("test", "rules", str(ALERTS.parent / "alerts_test.yml"))


def test_alerts_cover_error_rate_latency_and_queue():
    groups = yaml.safe_load(ALERTS.read_text())["groups"]
    rules = {r["alert"]: r for g in groups for r in g["rules"]}
    assert "evadrive_requests_total" in rules["EvadriveHighErrorRate"]["expr"]
    assert "histogram_quantile(0.99" in rules["EvadriveHighLatencyP99"]["expr"]
    assert "evadrive_queue_depth" in rules["EvadriveQueueSaturated"]["expr"]
    for r in rules.values():
        assert r["labels"]["severity"] in ("warning", "critical")
        assert r["annotations"]["summary"] and r["annotations"]["description"]


def test_prometheusrule_carries_the_same_rules():
    (doc,) = [d for d in yaml.safe_load_all((K8S / "monitoring" / "prometheusrule.yaml").read_text()) if d]
    assert doc["spec"]["groups"] == yaml.safe_load(ALERTS.read_text())["groups"], \
        "out of date: python3 deploy/k8s/monitoring/sync_rules.py"
