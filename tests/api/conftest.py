"""The API tests (native gRPC, KServe gRPC and HTTP, validation, health, metrics, reload,
tracing, third-party callers) drive the real server binary."""
import pytest

from harness import BINARY


@pytest.fixture(scope="session", autouse=True)
def built():
    assert BINARY.exists(), f"{BINARY} missing: build with cargo build --release -p evadrive-server"
