"""Shared paths and helpers for the deployment checks (tests/deploy)."""
import shutil
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
K8S = DEPLOY / "k8s"
COMPOSE = DEPLOY / "compose"
ALERTS = DEPLOY / "prometheus" / "alerts.yml"
DASHBOARD = COMPOSE / "grafana" / "dashboards" / "evadrive.json"
BINARY = ROOT / "target" / "release" / "evadrive-server"


def tool(name):
    """A command from the venv running the tests (pip-installed tools) or from PATH."""
    here = Path(sys.executable).parent / name
    if here.exists():
        return str(here)
    found = shutil.which(name)
    if not found:
        pytest.fail(f"{name} not found (install tests/deploy/requirements.txt; promtool: apt-get install prometheus)")
    return found


def load_all(path):
    return [d for d in yaml.safe_load_all(Path(path).read_text()) if d is not None]
