#!/usr/bin/env python3
"""Writes prometheusrule.yaml from deploy/prometheus/alerts.yml (needs PyYAML)."""
from pathlib import Path

import yaml

HERE = Path(__file__).resolve().parent
RULES = HERE.parents[1] / "prometheus" / "alerts.yml"
OUT = HERE / "prometheusrule.yaml"
HEADER = """\
# GENERATED from deploy/prometheus/alerts.yml, the one source of the rules (tests/deploy checks
# that spec.groups equals it). Regenerate: python3 deploy/k8s/monitoring/sync_rules.py
# kube-prometheus-stack only loads PrometheusRules matching its ruleSelector (by default the
# label release: <helm release name>); add that label if yours needs it.
"""


def _str(dumper, s):
    style = "|" if "\n" in s else None
    return dumper.represent_scalar("tag:yaml.org,2002:str", s, style=style)


def render():
    rules = yaml.safe_load(RULES.read_text())
    doc = {"apiVersion": "monitoring.coreos.com/v1", "kind": "PrometheusRule",
           "metadata": {"name": "evadrive", "labels": {"app.kubernetes.io/name": "evadrive"}},
           "spec": {"groups": rules["groups"]}}
    yaml.SafeDumper.add_representer(str, _str)
    return HEADER + yaml.safe_dump(doc, sort_keys=False, width=100)


if __name__ == "__main__":
    OUT.write_text(render())
