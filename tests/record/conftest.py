"""Fixtures of the recording, client and load-test tests: the real server binary (tests/server's
harness), the CLI binaries, and reading MCAP files."""
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "server"))
from harness import BINARY, ROOT  # noqa: E402

CLIENT = ROOT / "target" / "release" / "evadrive-client"
LOADTEST = ROOT / "target" / "release" / "evadrive-loadtest"
ARTIFACTS = ROOT / "target" / "test-artifacts"


@pytest.fixture(scope="session", autouse=True)
def built():
    for b in [BINARY, CLIENT, LOADTEST]:
        assert b.exists(), f"{b} missing: cargo build --release --workspace"
