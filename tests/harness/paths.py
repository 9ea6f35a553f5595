"""Where the tests find the repository, its binaries and its deployment files."""
import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
RELEASE = ROOT / "target" / "release"
BINARY = Path(os.environ.get("EVADRIVE_SERVER_BIN", RELEASE / "evadrive-server"))
CLIENT = RELEASE / "evadrive-client"
LOADTEST = RELEASE / "evadrive-loadtest"
ARTIFACTS = ROOT / "target" / "test-artifacts"

DEPLOY = ROOT / "deploy"
K8S = DEPLOY / "k8s"
COMPOSE = DEPLOY / "compose"
ALERTS = DEPLOY / "prometheus" / "alerts.yml"
DASHBOARD = COMPOSE / "grafana" / "dashboards" / "evadrive.json"
