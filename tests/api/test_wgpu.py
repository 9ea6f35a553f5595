"""The server on the wgpu backend (lavapipe where there is no GPU): golden-scene parity, the
backend reported by ModelInfo, the adapter in the log and the model_info metric."""
import glob
import os
import re
from pathlib import Path

import pytest

from harness import Server, planner_pb2
from test_native import test_golden_scenes_through_the_server as golden_scenes_parity


@pytest.fixture(scope="module")
def wgpu_server():
    if not glob.glob("/usr/share/vulkan/icd.d/*.json"):
        assert os.environ.get("EVADRIVE_REQUIRE_WGPU") != "1", "EVADRIVE_REQUIRE_WGPU=1 but no Vulkan driver"
        pytest.skip("*** no Vulkan driver (install mesa-vulkan-drivers): wgpu server test SKIPPED ***")
    s = Server("--backend", "wgpu", "--allow-software")
    yield s
    assert s.stop() == 0, s.logs()


def test_model_info_names_wgpu(wgpu_server):
    assert wgpu_server.planner.ModelInfo(planner_pb2.ModelInfoRequest()).backend == "wgpu"


def test_adapter_logged_and_exported(wgpu_server):
    text = wgpu_server.metrics()
    line = next(l for l in text.splitlines() if l.startswith("evadrive_model_info{"))
    adapter = re.search(r'adapter="([^"]*)"', line).group(1)
    assert 'backend="wgpu"' in line and adapter not in ("", "cpu"), line
    log = re.sub(r"\x1b\[[0-9;]*m", "", Path(wgpu_server.log.name).read_text())
    assert "model loaded" in log and f"adapter={adapter}" in log, log[-2000:]


def test_golden_scenes_through_the_wgpu_server(wgpu_server):
    golden_scenes_parity(wgpu_server)
