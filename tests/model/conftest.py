"""The model-quality tests (K pays, the evaluation script) run the real server binary."""
import pytest

from harness import BINARY


@pytest.fixture(scope="session", autouse=True)
def built():
    assert BINARY.exists(), f"{BINARY} missing: build with cargo build --release -p evadrive-server"
