"""Fixtures of the service tests: one shared server on the tiny model."""
import pytest

from harness import BINARY, Server


@pytest.fixture(scope="session", autouse=True)
def built():
    assert BINARY.exists(), f"{BINARY} missing: build with cargo build --release -p evadrive-server"


@pytest.fixture(scope="module")
def server():
    s = Server()
    yield s
    assert s.stop() == 0, s.logs()
